import json
import shlex
import subprocess
import sys

import pytest
from helpers import USER_FILES
from test_bimodal import tiny_bimodal

from gats_mm.cli import main, parser
from gats_mm.demo import EXAMPLE_IMAGES
from gats_mm.paths import DEFAULT_LM, DEFAULT_VIT

EXAMPLE = next(path for path in EXAMPLE_IMAGES if path.endswith("blue_triangle_center.png"))


def gats_mm(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gats_mm.cli", *args], capture_output=True, text=True)


def _commands(parser, path=()):
    """Every (sub)command path of the CLI and its argparse parser."""
    for action in parser._subparsers._group_actions if parser._subparsers else ():
        for name, sub in action.choices.items():
            yield (*path, name), sub
            yield from _commands(sub, (*path, name))


def test_help_lists_every_command_with_one_line():
    result = gats_mm("--help")
    assert result.returncode == 0
    lines = result.stdout.splitlines()
    top = [path[0] for path, _ in _commands(parser()) if len(path) == 1]
    assert {"example", "data", "train", "generate", "caption", "demo", "eval", "plot", "swap"} <= set(top)
    for command in top:
        described = [line for line in lines if line.split()[:1] == [command]]
        assert len(described) == 1 and len(described[0].split()) > 2, command


@pytest.mark.parametrize("path", [path for path, _ in _commands(parser())], ids=" ".join)
def test_every_command_has_help(path, capsys):
    with pytest.raises(SystemExit) as done:
        main([*path, "--help"])
    assert done.value.code == 0 and f"usage: gats-mm {' '.join(path)}" in capsys.readouterr().out


def test_every_leaf_command_s_help_ends_with_an_example_that_parses():
    """Each command a user runs shows one invocation of itself, and argparse accepts it as written."""
    leaves = [(path, sub) for path, sub in _commands(parser()) if not sub._subparsers]
    assert len(leaves) > 30
    for path, sub in leaves:
        words = " ".join(path)
        text = sub.format_help()
        assert f"Example: gats-mm {words}" in text, words
        example = shlex.split(text.split("Example: gats-mm ", 1)[1].splitlines()[0])
        assert example[: len(path)] == list(path), words  # its own command, not one it is a prefix of
        try:
            parser().parse_args(example)
        except SystemExit:
            pytest.fail(f"the example of {words} does not parse: gats-mm {shlex.join(example)}")


@pytest.fixture(scope="module")
def bimodal_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bimodal")
    tiny_bimodal().save_pretrained(folder)
    return folder


@pytest.mark.parametrize("case", list(USER_FILES))
def test_caption_captions_a_file_or_names_its_problem(case, bimodal_folder, tmp_path, capsys):
    make, message = USER_FILES[case]
    path = make(tmp_path)
    code = main(["caption", str(path), "--checkpoint", str(bimodal_folder), "--max-tokens", "3"])
    out, err = capsys.readouterr()
    if message is None:  # three tokens make no sentence of the grammar: flagged, still exit 0
        assert code == 0 and out.startswith("An image of") and err.count("\n") == 1
        assert "warning" in err and "does not parse" in err
    else:
        assert code == 1 and not out  # the work ran and this input failed
        assert err.count("\n") == 1 and message in err and str(path) in err and "Traceback" not in err


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "vq", "--data", "no/such/folder"], "not a dataset folder"),
        (["train", "vq", "--data", "no/such/folder", "--preset", "paper"], "gives no sizes of its VQ tokenizer"),
        (["eval", "vq", "--checkpoint", "no/such/folder"], "not a checkpoint folder"),
        (["train", "vit", "--data", "no/such/folder", "--val-data", "no/such/folder"], "not a dataset folder"),
        (["train", "bimodal", "--data", "no/such/folder", "--val-data", "no/such/folder"], "not a dataset folder"),
        (["generate", "a red cube", "-o", "x.png", "--checkpoint", "no/such/folder"], "not a checkpoint folder"),
        (["eval", "detector", "--n", "0"], "argument --n: must be >= 1"),
        (["demo", "--checkpoint", "no/such/folder"], "not a checkpoint folder"),
        (["demo", "--checkpoint", str(DEFAULT_VIT)], "captioning needs a bimodal one"),
        (["data", "corpus", "--out", "x.txt", "--n", "0"], "--n"),
        (["caption", EXAMPLE, "--max-tokens", "100000"], "argument --max-tokens: must lie in 1..1024"),
        (["caption", EXAMPLE, "--vq", str(DEFAULT_LM)], "not a vq checkpoint (kind 'transformer')"),
        (["caption", EXAMPLE, "--checkpoint", str(DEFAULT_LM)], "not a text-image model checkpoint"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, message, tmp_path):
    result = subprocess.run([sys.executable, "-m", "gats_mm.cli", *args], capture_output=True, text=True, cwd=tmp_path)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and message in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize(
    "args",
    [
        ["train"],
        ["generate"],
        ["generate", "a", "-o", "x.png", "--iterations", "many"],
        ["generate", "a", "-o", "x.png", "--guidance", "-5"],
        ["caption", "x.png", "--temperature", "-1"],
        ["train", "lm", "--steps", "0"],
        ["no-such-command"],
    ],
)
def test_usage_errors_are_one_line_and_exit_2(args):
    result = gats_mm(*args)
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and "--help" in result.stderr, result.stderr


def test_a_flag_out_of_range_is_named():
    result = gats_mm("generate", "a", "-o", "x.png", "--guidance", "-5")
    assert "argument --guidance: must lie in 0..20, got -5" in result.stderr


def test_a_batch_captions_every_good_file_and_names_each_bad_one(bimodal_folder, tmp_path, capsys):
    code = main(["caption", EXAMPLE, str(tmp_path / "missing.png"), EXAMPLE, "--checkpoint", str(bimodal_folder),
                 "--max-tokens", "3", "--json"])  # fmt: skip
    out, err = capsys.readouterr()
    rows = [json.loads(line) for line in out.splitlines()]
    assert code == 1 and [row["image"] for row in rows] == [EXAMPLE, EXAMPLE]
    assert all(row["parses"] is False for row in rows)
    assert "missing.png: no such file" in err and err.count("warning") == 2
    written = tmp_path / "out" / "captions.jsonl"
    assert (
        main(["caption", EXAMPLE, "--checkpoint", str(bimodal_folder), "--max-tokens", "3", "--json", str(written)])
        == 0
    )
    text = capsys.readouterr().out
    assert text.startswith("An image of") and json.loads(written.read_text())["text"] == text.strip()


def test_eval_agent_is_agent_eval_by_its_new_name():
    spelled = {path: sub for path, sub in _commands(parser())}
    flags = [sorted(a.dest for a in spelled[path]._actions) for path in (("eval", "agent"), ("agent", "eval"))]
    assert flags[0] == flags[1]


def test_missing_subcommand_exits_2():
    assert gats_mm("train").returncode == 2
    assert gats_mm().returncode == 2


def test_the_parsers_choice_lists_are_the_code_s():
    """The CLI keeps copies of choice lists defined beside torch code, so that --help needs no torch."""
    from gats_mm.cli import agent as commands
    from gats_mm.cli import common as cli
    from gats_mm.inference import captioning, text_to_image
    from gats_mm.models.languages import LANGUAGES
    from gats_mm.train.lm import DEFAULT_TRAITS
    from gats_mm.train.optim import SCHEDULES

    assert cli.SCHEDULE_CHOICES == SCHEDULES and commands.LANGUAGE_CHOICES == LANGUAGES
    assert cli.DEFAULT_TRAITS == DEFAULT_TRAITS
    assert (cli.MAX_ITERATIONS, cli.MAX_GUIDANCE) == (text_to_image.MAX_ITERATIONS, text_to_image.MAX_GUIDANCE)
    shipped = (text_to_image.MAX_CANDIDATES, text_to_image.DEFAULT_CANDIDATES)
    assert shipped == (cli.MAX_CANDIDATES, cli.DEFAULT_CANDIDATES)
    assert (cli.MAX_TEMPERATURE, cli.DEFAULT_TEMPERATURE) == (
        text_to_image.MAX_TEMPERATURE,
        text_to_image.DEFAULT_TEMPERATURE,
    )
    assert cli.MAX_CAPTION_TOKENS == captioning.MAX_CAPTION_TOKENS


def test_a_checkpoint_folder_holding_a_run_s_log_is_never_emptied(tmp_path, capsys):
    """Each save replaces the checkpoint folder whole: one holding anything else is refused."""
    from gats_mm import Transformer
    from gats_mm.core.checkpoint import CheckpointError

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "log.jsonl").write_text('{"step": 1}\n')
    with pytest.raises(CheckpointError, match=r"holds log\.jsonl besides a checkpoint"):
        Transformer(vocab_size=8, width=8, depth=1, heads=2).save_pretrained(tmp_path / "run")
    assert (tmp_path / "run" / "log.jsonl").read_text() == '{"step": 1}\n'
    args = ["train", "lm", "--out", str(tmp_path / "run"), "--log", str(tmp_path / "run" / "log.jsonl")]
    assert main([*args, "--steps", "1"]) == 2
    assert "lies inside --out" in capsys.readouterr().err


def test_vq_merge_writes_a_merged_tokenizer_and_refuses_a_used_folder(tmp_path, capsys):
    from gats_mm.models.vq import VQTokenizer
    from gats_mm.world.dataset import build

    build(tmp_path / "train", 8, seed=0, workers=1, progress=False)
    out = tmp_path / "merged"
    assert main(["train", "vq-merge", "--data", str(tmp_path / "train"), "--out", str(out)]) == 0
    assert "code groups of 512" in capsys.readouterr().out
    assert VQTokenizer.from_pretrained(out).config.merge_radius == 0.03
    assert main(["train", "vq-merge", "--data", str(tmp_path / "train"), "--out", str(out)]) == 2
    assert "is not empty" in capsys.readouterr().err
