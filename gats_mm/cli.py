"""The ``gats-mm`` command line.

Exit codes: 0 when the command did its work (an output the model is unsure of is still produced,
with a one-line warning on stderr); 2 when it refused to start: a bad flag or value, or a path that
is not what its flag needs (nothing was read or written); 1 when it started and failed, or, for a
batch (``caption a.png b.png``), when some of its inputs failed (each named on stderr, the others
done); 130 when interrupted. Every error is one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
from pathlib import Path

from gats_mm import __version__
from gats_mm.agent import commands as agent_commands
from gats_mm.flags import COUNT, FRACTION, NON_NEGATIVE, POSITIVE, ranged, with_example
from gats_mm.models.presets import sized
from gats_mm.paths import DEFAULT_BIMODAL, DEFAULT_LM, DEFAULT_VIT, DEFAULT_VQ

# The parsers import neither torch, gradio nor mujoco, so `--help` is fast; these copies of
# choice lists defined beside torch code are kept equal to them by tests.
DEFAULT_GUIDANCE = 1.0  # gats_mm.inference.text_to_image.DEFAULT_GUIDANCE, picked by the sweep in docs/text_to_image.md
SCHEDULE_CHOICES = ("cosine", "constant")  # gats_mm.train.optim.SCHEDULES
DEFAULT_TRAITS = 0.5  # gats_mm.train.lm.DEFAULT_TRAITS
MAX_ITERATIONS = 32  # gats_mm.inference.text_to_image.MAX_ITERATIONS
MAX_GUIDANCE = 20.0  # gats_mm.inference.text_to_image.MAX_GUIDANCE
MAX_CAPTION_TOKENS = 1024  # gats_mm.inference.captioning.MAX_CAPTION_TOKENS
EXIT_FAILED, EXIT_REFUSED, EXIT_INTERRUPTED = 1, 2, 130
RUNS = Path("runs")  # training's default outputs, never the shipped checkpoints


class Refused(ValueError):
    """The command line asks for what cannot be done; nothing was read or written (exit 2)."""


def _json_path(text: str) -> Path | str:
    """``-`` (standard output) or a file path."""
    return text if text == "-" else Path(text)


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors on one line (and a pointer to ``--help``), exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


MERGE_HELP = (
    "codes whose vectors lie this close are one code to the encoder (gats_mm.models.vq.merge_codes; "
    "0: none; default gats_mm.train.vq.MERGE_RADIUS, the shipped tokenizer's 0.03)"
)


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="gats-mm", description="GATS: Gather-Attend-Scatter (Zolna et al., 2024).")
    parser.add_argument("--version", action="version", version=f"gats-mm {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    example = commands.add_parser(
        "example",
        help="compose three components through GATS and print what it did",
        **with_example("gats-mm example"),
    )
    example.add_argument("--seed", type=COUNT, default=0, help="random seed (default 0)")
    example.add_argument("--train-steps", type=COUNT, default=30, help="training steps of the toy task (default 30)")

    data = commands.add_parser("data", help="build the tabletop world's datasets")
    data = data.add_subparsers(dest="action", metavar="ACTION", required=True)
    build = data.add_parser(
        "build",
        help="render scenes into a sharded, resumable dataset folder",
        **with_example("gats-mm data build --out data/train --images 20000 --seed 0"),
    )
    build.add_argument("--out", type=Path, required=True, help="dataset folder (created; rerun to resume)")
    build.add_argument("--images", type=POSITIVE, required=True, help="number of images")
    build.add_argument("--seed", type=COUNT, default=0, help="seed of the split's scene stream (default 0)")
    build.add_argument("--split", choices=("train", "val", "test"), default="train", help="default train")
    build.add_argument(
        "--size", type=ranged(int, 1, 256), default=64, help="image size in pixels (default 64, at most 256)"
    )
    build.add_argument(
        "--max-blocks", type=ranged(int, 1, 8), default=4, help="blocks per scene, 1 to this (default 4, at most 8)"
    )
    build.add_argument("--workers", type=POSITIVE, default=None, help="processes (default: one per core)")
    build.add_argument("--shard-size", type=POSITIVE, default=1000, help="images per shard file (default 1000)")

    imported = data.add_parser(
        "import",
        help="your own images and captions as a dataset folder for every stage",
        **with_example("gats-mm data import --images photos/ --captions captions.jsonl --out data/mine"),
    )
    imported.add_argument("--images", type=Path, required=True, help="folder the captions' files are relative to")
    imported.add_argument(
        "--captions",
        type=Path,
        required=True,
        help='JSON lines of {"file": ..., "caption": ...}, or a HuggingFace imagefolder metadata.jsonl '
        '({"file_name": ..., and the --caption-column})',
    )
    imported.add_argument(
        "--caption-column", default=None, help="the caption's key in each row (default: caption, else text)"
    )
    imported.add_argument("--out", type=Path, required=True, help="dataset folder (created)")
    imported.add_argument("--size", type=ranged(int, 16, 256), default=64, help="image size in pixels (default 64)")
    imported.add_argument(
        "--heldout", type=ranged(float, 0.0, 0.9), default=0.1, help="fraction held out (default 0.1)"
    )
    imported.add_argument("--seed", type=COUNT, default=0, help="seed of the shuffle (default 0)")

    corpus = data.add_parser(
        "corpus",
        help="write the language model's text corpus (grammar only, no images)",
        **with_example("gats-mm data corpus --out data/corpus.txt --n 50000 --seed 0"),
    )
    corpus.add_argument("--out", type=Path, required=True, help="text file, one caption or instruction per line")
    corpus.add_argument("--n", type=POSITIVE, default=50_000, help="number of texts (default 50000)")
    corpus.add_argument("--seed", type=COUNT, default=0, help="seed of the text split's scenes (default 0)")
    corpus.add_argument(
        "--max-blocks", type=ranged(int, 1, 8), default=4, help="blocks per scene, 1 to this (default 4)"
    )
    corpus.add_argument(
        "--traits", type=FRACTION, default=DEFAULT_TRAITS, help=f"as `train lm --traits` (default {DEFAULT_TRAITS})"
    )

    train = commands.add_parser("train", help="train a stage")
    train = train.add_subparsers(dest="action", metavar="STAGE", required=True)
    text = train.add_parser(
        "tokenizer",
        help="the text tokenizer (HuggingFace tokenizers, BPE)",
        **with_example("gats-mm train tokenizer --out runs/tokenizer/tokenizer.json"),
    )
    text.add_argument(
        "--out",
        type=Path,
        default=RUNS / "tokenizer" / "tokenizer.json",
        help="tokenizer.json path (default %(default)s)",
    )
    text.add_argument(
        "--n", type=POSITIVE, default=None, help="corpus texts to train on (default: the shipped recipe's)"
    )
    text.add_argument("--seed", type=COUNT, default=0, help="seed of the corpus (default 0)")
    lm = train.add_parser(
        "lm",
        help="the language model, on the world's text alone",
        **with_example("gats-mm train lm --steps 600 --out runs/lm/model"),
    )
    lm.add_argument("--out", type=Path, default=RUNS / "lm" / "model", help="checkpoint folder (default %(default)s)")
    lm.add_argument("--steps", type=POSITIVE, default=2000, help="optimiser steps (default 2000)")
    lm.add_argument("--seed", type=COUNT, default=0, help="random seed of the corpus and training (default 0)")
    lm.add_argument("--texts", type=POSITIVE, default=50_000, help="training texts (default 50000)")
    lm.add_argument("--data", type=Path, default=None, help="train on an import's captions (`gats-mm data import`)")
    lm.add_argument(
        "--traits",
        type=FRACTION,
        default=DEFAULT_TRAITS,
        help="probability that a corpus caption says a block's shape trait, and apart its colour trait "
        f"(gats_mm.world.language; default {DEFAULT_TRAITS})",
    )
    lm.add_argument("--json", type=Path, default=None, help="also write the held-out perplexities to this file")
    _run_arguments(lm)
    vq = train.add_parser(
        "vq",
        help="the VQ image tokenizer",
        **with_example("gats-mm train vq --data data/train --steps 2400 --grid 16 --out runs/vq/model"),
    )
    vq.add_argument("--data", type=Path, required=True, help="a dataset folder (`gats-mm data build` or `data import`)")
    vq.add_argument("--out", type=Path, default=RUNS / "vq" / "model", help="checkpoint folder (default %(default)s)")
    vq.add_argument("--steps", type=POSITIVE, default=2400, help="optimiser steps (default 2400, the shipped run)")
    vq.add_argument("--seed", type=COUNT, default=0, help="random seed (default 0)")
    vq.add_argument("--batch-size", type=POSITIVE, default=32, help="images per step (default 32)")
    vq.add_argument("--grid", type=int, choices=(8, 16), default=16, help="codes per side of a 64px image (default 16)")
    vq.add_argument("--merge-radius", type=NON_NEGATIVE, default=None, help=MERGE_HELP)
    _run_arguments(vq)
    merge = train.add_parser(
        "vq-merge",
        help="merge a trained tokenizer's near-identical codes (no optimiser step)",
        **with_example("gats-mm train vq-merge --vq tokenizers/vq --data data/train --out runs/vq-merged/model"),
    )
    merge.add_argument("--vq", type=Path, default=DEFAULT_VQ, help=f"the tokenizer to merge (default {DEFAULT_VQ})")
    merge.add_argument("--data", type=Path, required=True, help="the dataset folder it was trained on")
    merge.add_argument("--out", type=Path, required=True, help="a new folder for the merged tokenizer")
    merge.add_argument("--merge-radius", type=NON_NEGATIVE, default=None, help=MERGE_HELP)
    vit = train.add_parser(
        "vit",
        help="the vision model and a small GATS, against the frozen LM (MaskGIT loss)",
        **with_example("gats-mm train vit --data data/train --val-data data/val --lm runs/lm/model"),
    )
    _text_image_training_arguments(vit, "vit", None)
    vit.add_argument("--lm", type=Path, default=DEFAULT_LM, help=f"the frozen language model (default {DEFAULT_LM})")
    vit.add_argument(
        "--language",
        choices=agent_commands.LANGUAGE_CHOICES,
        default="lm",
        help="who reads the caption: the LM at --lm, or MiniLM from its wheel (needs gats-mm[hf]; default lm)",
    )
    vit.add_argument(
        "--steer-text", action="store_true", help="the GATS writes into the caption stream too (default: image only)"
    )
    vit.add_argument(
        "--init", type=Path, default=None, help="start the vision model and GATS from this ViT (default: from scratch)"
    )
    vit.add_argument("--width", type=POSITIVE, default=None, help="vision model width (default: the preset's)")
    vit.add_argument("--depth", type=POSITIVE, default=None, help="vision model blocks (default: the preset's)")
    bimodal = train.add_parser(
        "bimodal",
        help="the GATS swap: a new GATS over the frozen LM and vision model, two passes",
        **with_example(
            "gats-mm train bimodal --data data/train --val-data data/val --vision checkpoints/tiny/vit "
            "--steps 1200 --caption-weight 3 --gats-width 256 --gats-heads 16"
        ),
    )
    _text_image_training_arguments(bimodal, "bimodal", 400)
    bimodal.add_argument("--vision", type=Path, default=None, help=f"the pretrained ViT (default {DEFAULT_VIT})")
    bimodal.add_argument("--lm", type=Path, default=None, help="the frozen LM (default: the one the ViT names)")
    bimodal.add_argument(
        "--maskgit-weight", type=ranged(float, 0.0), default=1.0, help="weight of the text->image loss (default 1)"
    )
    bimodal.add_argument(
        "--caption-weight", type=ranged(float, 0.0), default=1.0, help="weight of the image->text loss (default 1)"
    )
    bimodal.add_argument(
        "--block-weight",
        type=ranged(float, 1.0, 100.0),
        default=1.0,
        help="weight of the text->image loss at the codes of blocks, against 1 at the table's (default 1)",
    )
    bimodal.add_argument(
        "--gats-heads", type=POSITIVE, default=None, help="GATS attention heads (default: the preset's)"
    )
    bimodal.add_argument(
        "--init",
        type=Path,
        default=None,
        help="go on training this bimodal checkpoint: its LM, vision model and GATS (default: the swap, a new GATS)",
    )
    agent_commands.add_train_parser(train)
    agent_commands.add_goal_parser(train)

    generate = commands.add_parser(
        "generate",
        help="text to image: MaskGIT decoding through GATS, saved as a PNG",
        **with_example('gats-mm generate "An image of a red star in the top left corner." -o star.png'),
    )
    generate.add_argument("prompt", help='e.g. "An image of a red star in the top left corner."')
    generate.add_argument("-o", "--out", type=Path, required=True, help="output image file (PNG)")
    _generation_arguments(generate)
    generate.add_argument("--seed", type=COUNT, default=0, help="random seed (default 0): same seed, same image")
    generate.add_argument(
        "--grid", type=ranged(int, 1, 64), default=1, help="N samples of the prompt tiled in one picture (default 1)"
    )
    generate.add_argument(
        "--scale", type=ranged(int, 1, 16), default=4, help="enlarge each 64px image this many times (default 4)"
    )

    describe = commands.add_parser(
        "caption",
        help="image to text: caption image files with the bimodal model",
        **with_example("gats-mm caption img.png"),
    )
    describe.add_argument("images", type=Path, nargs="+", help="PNG or JPEG files, any size and mode")
    _caption_arguments(describe)
    describe.add_argument(
        "--max-tokens",
        type=ranged(int, 1, MAX_CAPTION_TOKENS),
        default=64,
        help=f"most caption tokens, at most {MAX_CAPTION_TOKENS} (default 64)",
    )
    describe.add_argument("--temperature", type=ranged(float, 0.0), default=0.0, help="0 is greedy (default 0)")
    describe.add_argument("--top-k", type=POSITIVE, default=None, help="sample from the k likeliest tokens only")
    describe.add_argument("--seed", type=COUNT, default=0, help="random seed of sampling (default 0)")
    describe.add_argument(
        "--json",
        type=_json_path,
        nargs="?",
        const="-",
        default=None,
        metavar="PATH",
        help="also write JSON lines (each caption's tokens, their log-probabilities, whether it parses) to PATH; "
        "--json alone or --json - prints them instead of the captions",
    )

    demo = commands.add_parser(
        "demo",
        help="the web demo: text -> image -> caption, and caption an upload",
        **with_example("gats-mm demo --host 127.0.0.1 --port 7860"),
    )
    _caption_arguments(demo)
    demo.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    demo.add_argument(
        "--port",
        type=ranged(int, 1, 65535),
        default=os.environ.get("GRADIO_SERVER_PORT", "7860"),
        help="port (default 7860, or $GRADIO_SERVER_PORT, Gradio's variable, where set)",
    )
    demo.add_argument("--concurrency", type=POSITIVE, default=1, help="requests on the model at once (default 1)")

    curves = commands.add_parser(
        "plot",
        help="plot learning curves from training logs (JSON lines)",
        **with_example("gats-mm plot --log ViT=docs/results/vit_curve.jsonl --key val_loss -o curve.png"),
    )
    curves.add_argument(
        "--log", action="append", required=True, metavar="LABEL=PATH", help="a run's log; repeat for several runs"
    )
    curves.add_argument("--key", action="append", required=True, help="a logged value to plot, e.g. val_loss; repeat")
    curves.add_argument("-o", "--out", type=Path, required=True, help="output image file (PNG)")
    curves.add_argument("--title", default="", help="plot title")

    swap = commands.add_parser(
        "swap",
        help="the GATS swap, measured: bimodal vs ViT MaskGIT validation loss",
        **with_example(
            "gats-mm swap --vit-log docs/results/vit_five_stages_curve.jsonl "
            "--bimodal-log docs/results/bimodal_w256_2800_curve.jsonl -o swap.png"
        ),
    )
    swap.add_argument("--vit-log", type=Path, required=True, help="the ViT pretraining run's log (JSON lines)")
    swap.add_argument("--bimodal-log", type=Path, required=True, help="the bimodal run's log (JSON lines)")
    swap.add_argument("-o", "--out", type=Path, required=True, help="output image file (PNG)")
    swap.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")

    agent_commands.add_agent_parser(commands)

    evaluate = commands.add_parser("eval", help="evaluate on held-out data")
    evaluate = evaluate.add_subparsers(dest="action", metavar="WHAT", required=True)
    vq_eval = evaluate.add_parser(
        "vq",
        help="VQ reconstructions: PSNR, codebook use, detector agreement",
        **with_example("gats-mm eval vq --n 2000 --json vq.json"),
    )
    vq_eval.add_argument("--checkpoint", type=Path, default=DEFAULT_VQ, help=f"tokenizer folder (default {DEFAULT_VQ})")
    detector = evaluate.add_parser(
        "detector",
        help="the scene detector on ground-truth renders",
        **with_example("gats-mm eval detector --n 1000 --json detector.json"),
    )
    lm_eval = evaluate.add_parser(
        "lm",
        help="the language model: held-out perplexity, and how its states carry a caption's shape and colour",
        **with_example("gats-mm eval lm --seed 0"),
    )
    lm_eval.add_argument("--checkpoint", type=Path, default=DEFAULT_LM, help=f"LM folder (default {DEFAULT_LM})")
    t2i = evaluate.add_parser(
        "t2i",
        help="text to image: held-out prompts, images read back by the scene detector",
        **with_example("gats-mm eval t2i --n 500 --seed 0 --json t2i.json"),
    )
    _generation_arguments(t2i)
    caption_eval = evaluate.add_parser(
        "caption",
        help="captions of held-out renders, parsed and compared",
        **with_example("gats-mm eval caption --n 500 --seed 0 --json caption.json"),
    )
    _caption_arguments(caption_eval)
    caption_eval.add_argument(
        "--data", type=Path, default=None, help="score exact captions of an import's held-out part instead"
    )
    cycle = evaluate.add_parser(
        "cycle",
        help="text -> image -> caption: does the caption give back the prompt?",
        **with_example("gats-mm eval cycle --n 200 --seed 0 --json cycle.json"),
    )
    _generation_arguments(cycle, DEFAULT_BIMODAL)
    _device_argument(vq_eval)
    _device_argument(lm_eval)
    agent_commands.add_eval_arguments(
        evaluate.add_parser(
            "agent",
            help="the agent: success per task family on held-out episodes, with the expert's",
            **with_example("gats-mm eval agent --episodes-per-family 100 --json agent.json"),
        )
    )
    for sub in (vq_eval, detector, lm_eval, t2i, caption_eval, cycle):
        n = {t2i: 500, caption_eval: 500, cycle: 200, lm_eval: 2000}.get(sub, 1000)
        what = {lm_eval: "texts of each held-out split"}.get(sub, "held-out scenes")
        if sub in (t2i, caption_eval, cycle):
            what = "scenes of each evaluation set, test and compositional"
        sub.add_argument("--n", type=POSITIVE, default=n, help=f"{what} (default {n})")
        sub.add_argument(
            "--seed", type=COUNT, default=0, help="seed of the held-out scenes (default 0; choose settings on another)"
        )
        sub.add_argument("--json", type=Path, default=None, help="also write the result to this JSON file")
    return parser


def _text_image_training_arguments(parser: argparse.ArgumentParser, stage: str, steps: int | None) -> None:
    """The flags ``train vit`` and ``train bimodal`` share."""
    parser.add_argument(
        "--data", type=Path, required=True, help="training dataset folder (`gats-mm data build` or `data import`)"
    )
    parser.add_argument(
        "--val-data", type=Path, required=True, help="validation: a `--split val` build, or an import (held-out part)"
    )
    out = RUNS / stage / "model"
    parser.add_argument("--out", type=Path, default=out, help=f"checkpoint folder (default {out})")
    parser.add_argument("--vq", type=Path, default=DEFAULT_VQ, help=f"the VQ tokenizer (default {DEFAULT_VQ})")
    if steps is None:  # train vit: the whole schedule unless one stage is asked for
        parser.add_argument(
            "--steps",
            type=POSITIVE,
            default=None,
            help="train one stage of this many optimiser steps, with the flags below (default: the shipped "
            "five-stage schedule, gats_mm.train.vit.SCHEDULE, in one run that --resume continues anywhere)",
        )
    else:
        parser.add_argument("--steps", type=POSITIVE, default=steps, help=f"optimiser steps (default {steps})")
    parser.add_argument("--seed", type=COUNT, default=0, help="random seed (default 0)")
    parser.add_argument("--batch-size", type=POSITIVE, default=32, help="images per step (default 32)")
    parser.add_argument("--lr", type=ranged(float, 1e-12), default=1e-3, help="peak learning rate (default 1e-3)")
    parser.add_argument("--warmup", type=COUNT, default=None, help="warm-up steps (default: the stage's)")
    parser.add_argument("--caption-drop", type=FRACTION, default=0.1, help="caption drop probability (default 0.1)")
    parser.add_argument(
        "--schedule",
        choices=SCHEDULE_CHOICES,
        default="cosine",
        help="learning rate after warm-up (default cosine decay)",
    )
    parser.add_argument("--gats-width", type=POSITIVE, default=None, help="GATS width (default: the preset's)")
    parser.add_argument("--gats-depth", type=POSITIVE, default=None, help="GATS layers (default: the preset's)")
    _run_arguments(parser)


def _run_arguments(parser: argparse.ArgumentParser) -> None:
    """``--log``, ``--preset``, ``--resume``, ``--overwrite`` and ``--device``, the flags every stage takes."""
    parser.add_argument(
        "--log",
        type=Path,
        default=None,
        help="JSON-lines log; its resumable states go in LOG.states/ (default: log.jsonl beside --out)",
    )
    parser.add_argument(
        "--preset", choices=("tiny", "paper"), default="tiny", help="model sizes (gats_mm.models.presets; default tiny)"
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue the run logged at --log from its last saved state (LOG.states/)"
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="start afresh even where --out or --log holds another run (lost)"
    )
    _device_argument(parser, "a single-process run (under torchrun, each rank's own GPU or the CPU)")


def _device_argument(parser: argparse.ArgumentParser, what: str = "the models") -> None:
    parser.add_argument(
        "--device",
        default=None,
        help=f"where {what} run, e.g. cpu, cuda, cuda:1 (default: CUDA when present, else cpu)",
    )


def _caption_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint", type=Path, default=DEFAULT_BIMODAL, help=f"bimodal model folder (default {DEFAULT_BIMODAL})"
    )
    parser.add_argument("--vq", type=Path, default=DEFAULT_VQ, help=f"VQ tokenizer folder (default {DEFAULT_VQ})")
    _device_argument(parser)


def _generation_arguments(parser: argparse.ArgumentParser, default: Path = DEFAULT_VIT) -> None:
    parser.add_argument("--checkpoint", type=Path, default=default, help=f"model folder (default {default})")
    parser.add_argument("--vq", type=Path, default=DEFAULT_VQ, help=f"VQ tokenizer folder (default {DEFAULT_VQ})")
    parser.add_argument(
        "--iterations",
        type=ranged(int, 1, MAX_ITERATIONS),
        default=8,
        help=f"MaskGIT iterations, at most {MAX_ITERATIONS} (default 8)",
    )
    # The flag's first name, kept working; "steps" means optimiser steps everywhere else.
    parser.add_argument("--steps", type=ranged(int, 1, MAX_ITERATIONS), default=None, help=argparse.SUPPRESS)
    parser.add_argument(
        "--guidance",
        type=ranged(float, 0.0, MAX_GUIDANCE),
        default=DEFAULT_GUIDANCE,
        help=f"classifier-free guidance λ, 0 to {MAX_GUIDANCE:g} (default {DEFAULT_GUIDANCE})",
    )
    _device_argument(parser)


def _device(args: argparse.Namespace):
    """The ``torch.device`` ``--device`` names (default: CUDA when present, else the CPU)."""
    from gats_mm.inference.pipelines import resolve_device

    try:
        return resolve_device(args.device)
    except ValueError as error:
        raise Refused(f"--device: {error}") from None


def _load(args: argparse.Namespace, captions: bool = False):
    """(model, VQ tokenizer) named by ``--checkpoint`` and ``--vq``, on ``--device``; ``captions``:
    it must caption."""
    from gats_mm.core.checkpoint import CheckpointError
    from gats_mm.models.bimodal import Bimodal, load_model
    from gats_mm.models.vq import VQTokenizer

    device = _device(args)
    try:
        model = load_model(args.checkpoint)
        if (captions or getattr(args, "action", None) == "cycle") and not isinstance(model, Bimodal):
            raise Refused(f"{args.checkpoint} is a {model.kind} checkpoint; captioning needs a bimodal one")
        vq = VQTokenizer.from_pretrained(args.vq)
    except CheckpointError as error:
        raise Refused(str(error)) from None
    return model.to(device).eval(), vq.to(device).eval()


def _check_outputs(args: argparse.Namespace) -> None:
    """Before any work: a run's log must not lie inside its checkpoint folder, which each save
    replaces whole; an output image must be a file Pillow writes, in a folder that can exist; a
    ``--json`` path must not be a folder."""
    if args.command == "train" and hasattr(args, "overwrite") and args.log is None:
        args.log = args.out.parent / "log.jsonl"  # the run's folder holds its model, log and states
    out, log = getattr(args, "out", None), getattr(args, "log", None)
    if isinstance(out, Path) and isinstance(log, Path) and log.resolve().is_relative_to(out.resolve()):
        raise Refused(f"--log {log} lies inside --out {out}, a checkpoint folder each save replaces; log elsewhere")
    if args.command in ("generate", "plot", "swap"):
        if out.suffix.lower() not in (".png", ".jpg", ".jpeg", ".webp"):
            raise Refused(f"-o {out}: give an image file name ending in .png (or .jpg, .webp)")
        _writable(out, "-o")
    if isinstance(getattr(args, "json", None), Path):
        _writable(args.json, "--json")
    if args.command == "train" and hasattr(args, "overwrite") and not (args.resume or args.overwrite):
        _check_fresh(out, log)


def _check_fresh(out: Path, log: Path | None) -> None:
    """A fresh run must not replace another run's checkpoint, log or resumable states."""
    taken = [out] if (out / "model.safetensors").is_file() else []
    if log is not None:
        states = log.with_name(log.name + ".states")
        stages = sorted(log.parent.glob(f"{log.stem}.stage*.jsonl")) if log.parent.is_dir() else []
        taken += [p for p in (log, *stages) if p.is_file() and p.stat().st_size] + [states] * states.is_dir()
    if taken:
        held = ", ".join(str(p) for p in taken)
        raise Refused(f"{held} hold{'s' if len(taken) == 1 else ''} another run: --resume it, give another --out "
                      "and --log, or --overwrite it")  # fmt: skip


def _writable(path: Path, flag: str) -> None:
    """Refuse, before any work, an output path that is a folder or whose folder cannot be made."""
    if path.is_dir():
        raise Refused(f"{flag} {path} is a folder; give a file name")
    parent = next((p for p in (path.parent, *path.parent.parents) if p.exists()), Path("."))
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise Refused(f"{flag} {path}: {parent} is not a folder this user can write in")


def _caption(args: argparse.Namespace) -> int:
    """``gats-mm caption``: each file captioned or named with its problem; the others go on."""
    from dataclasses import asdict

    import numpy as np

    from gats_mm.images import ImageError
    from gats_mm.inference.pipelines import Captioner

    captioner = Captioner(*_load(args, captions=True))
    read, failed = [], 0
    for path in args.images:
        try:
            read.append((path, captioner.read(path)))
        except ImageError as error:
            print(f"gats-mm caption: error: {error}", file=sys.stderr)
            failed += 1
    options = dict(max_tokens=args.max_tokens, temperature=args.temperature, top_k=args.top_k, seed=args.seed)
    results = captioner(np.stack([pixels for _, pixels in read]), details=True, **options) if read else []
    rows = []
    for (path, _), result in zip(read, results, strict=True):
        rows.append(json.dumps({"image": str(path), **asdict(result)}))
        if args.json == "-":
            print(rows[-1])
        else:
            print(f"{path}: {result.text}" if len(args.images) > 1 else result.text)
        if not result.parses:
            _warn("caption", f"{path}: the caption does not parse in the world's grammar: the model is unsure of it")
    if isinstance(args.json, Path):
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text("".join(row + "\n" for row in rows))
    return EXIT_FAILED if failed else 0


def _warn(command: str, message: str) -> None:
    print(f"gats-mm {command}: warning: {message}", file=sys.stderr)


def _run(args: argparse.Namespace) -> dict | int | None:
    """Check the command line, then run the command (:func:`_dispatch`)."""
    _check_outputs(args)
    if getattr(args, "steps", None) is not None and hasattr(args, "iterations"):
        _warn(args.command, "--steps is the old name of --iterations (MaskGIT iterations); use --iterations")
        args.iterations = args.steps
    if args.command == "train" and hasattr(args, "device"):
        from gats_mm.train import distributed

        if args.device is not None or "WORLD_SIZE" not in os.environ:
            distributed.use_device(_device(args))
        from gats_mm.train.run import RunFinished

        try:
            return _dispatch(args)
        except RunFinished as done:
            print(f"gats-mm train {args.action}: {done}; nothing left to do")
            return 0
    return _dispatch(args)


def _dispatch(args: argparse.Namespace) -> dict | int | None:
    if args.command == "agent" or (args.command == "train" and args.action in ("agent", "goal")):
        return agent_commands.run(args)
    if args.command == "eval" and args.action == "agent":
        return agent_commands.run(argparse.Namespace(**{**vars(args), "command": "agent", "action": "eval"}))
    if args.command == "example":
        from gats_mm.core.example import run

        if args.train_steps < 0:
            raise ValueError("--train-steps must be >= 0")
        run(seed=args.seed, train_steps=args.train_steps)
    elif args.command == "data" and args.action == "corpus":
        from gats_mm.world.language import corpus

        if args.n < 1:
            raise ValueError("--n must be >= 1")
        if not 0 <= args.traits <= 1:
            raise ValueError("--traits must lie in [0, 1]")
        texts = corpus(args.n, args.seed, args.max_blocks, split="text", traits=args.traits)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("\n".join(texts) + "\n")
        print(f"{len(texts)} texts written to {args.out}")
    elif args.command == "data" and args.action == "import":
        from gats_mm.data import import_captions

        report = import_captions(
            args.images, args.captions, args.out, args.size, args.heldout, args.seed, caption_column=args.caption_column
        )
        skipped = sum(report["skipped"].values())
        reasons = ", ".join(f"{count} {reason}" for reason, count in report["skipped"].items())
        print(f"imported {report['imported']} of {report['rows']} rows into {args.out} ({report['heldout']} held out)")
        if skipped:
            print(f"skipped {skipped} broken rows: {reasons} (each in {args.out / 'skipped.jsonl'})", file=sys.stderr)
    elif args.command == "data":
        from gats_mm.world.dataset import build

        if not 1 <= args.size <= 256:
            raise ValueError("--size must lie in 1..256")
        build(args.out, args.images, args.seed, args.split, args.size, args.max_blocks, args.shard_size, args.workers)
        print(f"dataset ready in {args.out}")
    elif args.command == "train" and args.action == "tokenizer":
        from gats_mm.models import text

        out = text.build_default_tokenizer(args.out, args.n or text.DEFAULT_CORPUS_SIZE, args.seed)
        print(f"tokenizer saved at {out}")
    elif args.command == "train" and args.action == "lm":
        from gats_mm.train.lm import train_lm

        sizes = sized(args.preset, "lm")
        return train_lm(
            args.out,
            args.steps,
            args.seed,
            args.texts,
            log=args.log,
            resume=args.resume,
            data=args.data,
            traits=args.traits,
            **sizes,
        )[1]
    elif args.command == "train" and args.action == "vit":
        from gats_mm.train.vit import train_vit

        sizes = (args.width, args.depth, args.gats_width, args.gats_depth)
        if args.init is not None and (any(v is not None for v in sizes) or args.preset != "tiny"):
            raise ValueError("--init takes the vision model's and the GATS's sizes from its checkpoint; give no sizes")
        if args.init is not None and args.language != "lm":
            raise ValueError("--init takes the language model from its checkpoint; give no --language")
        fresh = args.init is None
        vision = sized(args.preset, "vision", width=args.width, depth=args.depth) if fresh else None
        gats = sized(args.preset, "vit_gats", width=args.gats_width, depth=args.gats_depth) if fresh else None
        if args.steps is None:
            from gats_mm.train.vit import train_vit_schedule

            one_stage = {"--init": args.init, "--steer-text": args.steer_text or None, "--warmup": args.warmup}
            one_stage |= {"--lr": args.lr != 1e-3 or None, "--schedule": args.schedule != "cosine" or None}
            given = [flag for flag, value in one_stage.items() if value is not None]
            if given:
                raise ValueError(f"{', '.join(given)} shape one stage: give --steps too (the schedule sets its own)")
            train_vit_schedule(
                args.data, args.val_data, args.out, args.lm, args.vq, log=args.log, resume=args.resume,
                vision=vision, gats=gats, seed=args.seed, batch_size=args.batch_size,
                caption_drop=args.caption_drop, language=args.language,
            )  # fmt: skip
            print(f"ViT saved in {args.out}; each stage's log beside {args.log}")
            return None
        train_vit(
            args.data,
            args.val_data,
            args.out,
            args.lm,
            args.vq,
            args.steps,
            args.seed,
            args.batch_size,
            args.lr,
            caption_drop=args.caption_drop,
            vision=vision,
            gats=gats,
            log=args.log,
            resume=args.resume,
            schedule=args.schedule,
            language=args.language,
            init=args.init,
            steer_text=args.steer_text,
            **({} if args.warmup is None else {"warmup": args.warmup}),
        )
        print(f"ViT saved in {args.out}; log in {args.log}")
    elif args.command == "train" and args.action == "vq":
        from gats_mm.models.vq import GRIDS
        from gats_mm.train.vq import train_vq

        if args.preset != "tiny":
            raise ValueError("the paper gives no sizes of its VQ tokenizer (it adapts Parti's); --preset paper "
                             "sizes lm, vit, bimodal and agent")  # fmt: skip
        config = GRIDS[args.grid]
        train_vq(
            args.data, args.out, args.steps, args.seed, args.batch_size, config=config, log=args.log,
            resume=args.resume, **({} if args.merge_radius is None else {"merge_radius": args.merge_radius}),
        )  # fmt: skip
        print(f"tokenizer saved in {args.out}; log in {args.log}")
    elif args.command == "train" and args.action == "vq-merge":
        from gats_mm.train.vq import merge_trained

        if args.out.exists() and (not args.out.is_dir() or any(args.out.iterdir())):
            raise Refused(f"--out {args.out} is not empty; give a new folder (the tokenizer in --vq is kept as is)")
        merged, moved = merge_trained(
            args.vq, args.data, args.out, **({} if args.merge_radius is None else {"merge_radius": args.merge_radius})
        )
        groups = len(merged.canonical.unique())
        print(f"merged tokenizer saved in {args.out}: {groups} code groups of {merged.config.codebook_size}; "
              f"{moved:.1%} of the training renders' codes change")  # fmt: skip
    elif args.command == "generate":
        from PIL import Image

        from gats_mm.inference.text_to_image import encode_prompts, generate_images, tile
        from gats_mm.world.language import read

        model, vq = _load(args)
        try:
            encode_prompts(model, [args.prompt])
        except ValueError as error:
            raise Refused(str(error)) from None
        if read(args.prompt) is None:
            _warn("generate", "the prompt is outside the world's grammar (e.g. 'An image of a red cube in the "
                  "center.'); the image may show nothing it says")  # fmt: skip
        progress = "drawing" if args.grid > 1 else None
        images = generate_images(model, vq, [args.prompt] * args.grid, args.iterations, args.guidance, args.seed,
                                 progress=progress)  # fmt: skip
        args.out.parent.mkdir(parents=True, exist_ok=True)
        partial = args.out.with_name(f".{args.out.stem}.partial{args.out.suffix}")  # never a half-written image
        Image.fromarray(tile(images, args.scale)).save(partial)
        partial.replace(args.out)
        print(f"{args.grid} image{'s' if args.grid > 1 else ''} of {args.prompt!r} saved to {args.out}")
    elif args.command == "demo":
        try:
            from gats_mm.demo import serve
        except ModuleNotFoundError as error:
            if error.name != "gradio":
                raise
            raise ImportError('the demo needs Gradio: pip install "gats-mm[demo]"') from None
        from gats_mm.inference.loop import Loop

        model, vq = _load(args, captions=True)
        serve(Loop(model, vq), args.host, args.port, args.concurrency)
    elif args.command == "plot":
        from gats_mm.train.curves import plot, read_log

        runs = []
        for spec in args.log:
            label, _, path = spec.rpartition("=")
            runs.append((label or Path(path).parent.name, read_log(path)))
        print(f"curves saved to {plot(runs, args.key, args.out, args.title)}")
    elif args.command == "swap":
        from gats_mm.train.curves import read_log, swap_figure, swap_ratio

        vit, bimodal = read_log(args.vit_log), read_log(args.bimodal_log)
        swap_figure(vit, bimodal, args.out)
        return {**swap_ratio(vit, bimodal), "figure": str(args.out)}
    elif args.command == "caption":
        return _caption(args)
    elif args.command == "eval" and args.action == "caption":
        from gats_mm.evaluate.caption import evaluate_caption, evaluate_imported_captions

        model, vq = _load(args, captions=True)
        if args.data is not None:
            return evaluate_imported_captions(model, vq, args.data, args.n)
        return evaluate_caption(model, vq, args.n, args.seed, progress=True)
    elif args.command == "eval" and args.action == "cycle":
        from gats_mm.evaluate.caption import evaluate_cycle

        model, vq = _load(args)
        return evaluate_cycle(model, vq, args.n, args.seed, args.guidance, args.iterations, progress=True)
    elif args.command == "train" and args.action == "bimodal":
        from gats_mm.train.bimodal import train_bimodal

        resized = any(v is not None for v in (args.gats_width, args.gats_depth, args.gats_heads))
        gats = None  # with --init, the checkpoint's; sizes given anyway reach train_bimodal, which refuses them
        if args.init is None or resized or args.preset != "tiny":
            gats = sized(
                args.preset, "bimodal_gats", width=args.gats_width, depth=args.gats_depth, heads=args.gats_heads
            )
        train_bimodal(
            args.data,
            args.val_data,
            args.out,
            args.vision,
            args.lm,
            args.vq,
            args.steps,
            args.seed,
            args.batch_size,
            args.lr,
            caption_drop=args.caption_drop,
            maskgit_weight=args.maskgit_weight,
            caption_weight=args.caption_weight,
            block_weight=args.block_weight,
            gats=gats,
            log=args.log,
            resume=args.resume,
            schedule=args.schedule,
            init=args.init,
            **({} if args.warmup is None else {"warmup": args.warmup}),
        )
        print(f"bimodal model saved in {args.out}; log in {args.log}")
    elif args.command == "eval" and args.action == "t2i":
        from gats_mm.evaluate.t2i import evaluate_t2i

        model, vq = _load(args)
        return evaluate_t2i(model, vq, args.n, args.seed, args.guidance, args.iterations, progress=True)
    elif args.command == "eval" and args.action == "lm":
        from gats_mm.core.transformer import Transformer
        from gats_mm.evaluate.lm import evaluate_lm

        return evaluate_lm(Transformer.from_pretrained(args.checkpoint).to(_device(args)), args.n, args.seed)
    elif args.command == "eval" and args.action == "vq":
        from gats_mm.evaluate.vq import evaluate_vq
        from gats_mm.models.vq import VQTokenizer

        return evaluate_vq(VQTokenizer.from_pretrained(args.checkpoint).to(_device(args)), args.n, args.seed)
    elif args.command == "eval":
        from gats_mm.world.detector import evaluate_detector

        if args.n < 1:
            raise ValueError("--n must be >= 1")
        return evaluate_detector(args.n, args.seed)
    return None


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        quiet = os.environ.get("RANK", "0") != "0"  # under torchrun only rank 0 prints and writes the result
        with contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext():
            result = _run(args)
        if isinstance(result, int):
            return result
        if result is not None and not quiet:
            text = json.dumps(result, indent=2)
            print(text)
            if args.json is not None:
                args.json.parent.mkdir(parents=True, exist_ok=True)
                args.json.write_text(text + "\n")
    except KeyboardInterrupt:
        print(f"gats-mm {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    # Refused: asked for what cannot be done. A ValueError from deeper down is a value or a file
    # of the user's the work found wrong before writing anything; ImportError: an extra missing.
    except (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError, ImportError) as error:
        print(f"gats-mm {args.command}: error: {error}", file=sys.stderr)
        return EXIT_REFUSED
    except (OSError, RuntimeError, ArithmeticError) as error:
        print(f"gats-mm {args.command}: error: {error}", file=sys.stderr)
        return EXIT_FAILED
    return 0


if __name__ == "__main__":
    sys.exit(main())
