import subprocess
import sys

import pytest


def gats_mm(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gats_mm.cli", *args], capture_output=True, text=True)


def test_help_lists_every_command():
    result = gats_mm("--help")
    assert result.returncode == 0
    for command in ("example", "data", "train", "eval"):
        assert command in result.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "vq", "--data", "no/such/folder"], "not a dataset folder"),
        (["eval", "vq", "--checkpoint", "no/such/folder"], "not a checkpoint folder"),
        (["train", "vit", "--data", "no/such/folder", "--val-data", "no/such/folder"], "not a dataset folder"),
        (["train", "bimodal", "--data", "no/such/folder", "--val-data", "no/such/folder"], "not a dataset folder"),
        (["generate", "a red cube", "-o", "x.png", "--checkpoint", "no/such/folder"], "not a checkpoint folder"),
        (["eval", "detector", "--n", "0"], "--n"),
        (["data", "corpus", "--out", "x.txt", "--n", "0"], "--n"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, message, tmp_path):
    result = subprocess.run([sys.executable, "-m", "gats_mm.cli", *args], capture_output=True, text=True, cwd=tmp_path)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and message in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_missing_subcommand_exits_2():
    assert gats_mm("train").returncode == 2
    assert gats_mm().returncode == 2
