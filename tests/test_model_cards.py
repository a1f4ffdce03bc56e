"""Every shipped checkpoint has a model card (README.md) whose figures are its result files' own."""

import json
import re
from pathlib import Path

import pytest

from gats_mm.paths import CHECKPOINTS, DEFAULT_VQ

ROOT = Path(__file__).resolve().parents[1]
SECTIONS = ("## What it is", "## How it was trained", "## Data", "## Figures", "## Known failures", "## Licence")
# | figure | value | `docs/results/FILE.json` `key.path` |
ROW = re.compile(
    r"^\| (?P<figure>[^|]+?) \| (?P<value>-?[\d.]+)(?P<percent>%?) \| `(?P<file>[^`]+\.json)` `(?P<key>[^`]+)` \|$"
)
FOLDERS = [*sorted(path.parent for path in CHECKPOINTS.rglob("config.json")), DEFAULT_VQ]


def figures(card: str) -> list[re.Match]:
    return [m for line in card.splitlines() if (m := ROW.match(line))]


def lookup(data, key: str):
    for part in key.split("."):
        data = data[int(part)] if isinstance(data, list) else data[part]
    return data


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: "/".join(p.parts[-2:]))
def test_every_shipped_checkpoint_has_a_card_with_every_section(folder):
    card = (folder / "README.md").read_text()
    missing = [s for s in SECTIONS if f"\n{s}\n" not in card]
    assert not missing, f"{folder / 'README.md'} lacks {missing}"
    assert figures(card), f"{folder / 'README.md'}: no figure row"


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: "/".join(p.parts[-2:]))
def test_each_card_s_figures_are_the_result_files_own(folder):
    for row in figures((folder / "README.md").read_text()):
        value = lookup(json.loads((ROOT / row["file"]).read_text()), row["key"])
        shown = row["value"]
        decimals = len(shown.partition(".")[2])
        expected = round(100 * value if row["percent"] else value, decimals)
        assert float(shown) == pytest.approx(expected, abs=1e-9), f"{row['figure']}: {shown} against {expected}"


def test_the_card_rows_are_read():
    row = ROW.match("| one block exact | 95.2% | `docs/results/x.json` `test.one_block_exact` |")
    assert row and row["value"] == "95.2" and row["percent"] == "%" and row["key"] == "test.one_block_exact"
    assert lookup({"a": [0, {"b": 3}]}, "a.1.b") == 3
