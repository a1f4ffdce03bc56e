"""Fixtures shared by the agent's test modules."""

import pytest

from gats_mm.agent.demos import record


@pytest.fixture(scope="session")
def demos(tmp_path_factory):
    """Four expert episodes, two shards, recorded in this process; read only (a test that changes
    a folder copies it first)."""
    return record(tmp_path_factory.mktemp("demos"), 4, seed=0, workers=1, shard_size=2, progress=False)
