"""The docs and their result files stay in step: every result a doc cites is in the repository,
and every file of ``docs/results/`` is cited by a doc, a model card or the script that writes it
(so no log of an abandoned run lingers)."""

import itertools
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
# a file name as the docs write it, possibly with {a,b} alternatives or a * wildcard
NAME = re.compile(r"[\w{},*.-]+\.(?:jsonl|json|txt|png)\b")
CITED_PATH = re.compile(r"docs/results/([\w{},*/.-]+\.(?:jsonl|json|txt|png))\b")


def _citing_texts() -> str:
    files = [ROOT / "README.md", *ROOT.glob("docs/*.md"), *ROOT.glob("checkpoints/**/README.md")]
    files += [*ROOT.glob("experiments/*.py"), *ROOT.glob("benchmarks/*.py")]
    return "\n".join(f.read_text() for f in files)


def _expand(name: str) -> list[str]:
    """``a_{x,y}.json`` -> ``[a_x.json, a_y.json]``, nested braces included."""
    brace = re.search(r"\{([^{}]*)\}", name)
    if brace is None:
        return [name]
    head, tail = name[: brace.start()], name[brace.end() :]
    return list(itertools.chain.from_iterable(_expand(head + alt + tail) for alt in brace.group(1).split(",")))


def _matches(pattern: str, path: str) -> bool:
    return re.fullmatch(re.escape(pattern).replace(r"\*", "[^/]*"), path) is not None


def test_every_result_file_a_doc_cites_exists():
    on_disk = [p.relative_to(RESULTS).as_posix() for p in RESULTS.rglob("*") if p.is_file()]
    missing = sorted(
        name
        for cited in CITED_PATH.findall(_citing_texts())
        for name in _expand(cited)
        if not any(_matches(name, path) for path in on_disk)
    )
    assert not missing, f"cited but not in docs/results/: {missing}"


def test_every_result_file_is_cited():
    names = {n for cited in NAME.findall(_citing_texts()) for n in _expand(cited.split("/")[-1])}
    cited_folders = set(re.findall(r"docs/results/([\w-]+)/", _citing_texts()))
    orphans = sorted(
        p.relative_to(RESULTS).as_posix()
        for p in RESULTS.rglob("*")
        if p.is_file() and p.parent.name not in cited_folders and not any(_matches(n, p.name) for n in names)
    )
    assert not orphans, f"in docs/results/ but cited nowhere: {orphans}"
