"""What every command group of the command line shares: the refusal, flags that mean one thing
everywhere, loading a model from ``--checkpoint`` and ``--vq``, and the checks made before any
work. Nothing here imports torch at import time."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from gats_mm.flags import ranged
from gats_mm.paths import DEFAULT_BIMODAL, DEFAULT_VIT, DEFAULT_VQ

# The parsers import neither torch, gradio nor mujoco, so `--help` is fast; these copies of
# choice lists defined beside torch code are kept equal to them by tests.
DEFAULT_GUIDANCE = 1.0  # gats_mm.inference.text_to_image.DEFAULT_GUIDANCE, picked by the sweep in docs/text_to_image.md
SCHEDULE_CHOICES = ("cosine", "constant")  # gats_mm.train.optim.SCHEDULES
DEFAULT_TRAITS = 0.5  # gats_mm.train.lm.DEFAULT_TRAITS
MAX_ITERATIONS = 32  # gats_mm.inference.text_to_image.MAX_ITERATIONS
MAX_GUIDANCE = 20.0  # gats_mm.inference.text_to_image.MAX_GUIDANCE
MAX_CANDIDATES = 16  # gats_mm.inference.text_to_image.MAX_CANDIDATES
DEFAULT_CANDIDATES = 4  # gats_mm.inference.text_to_image.DEFAULT_CANDIDATES
MAX_TEMPERATURE = 10.0  # gats_mm.inference.text_to_image.MAX_TEMPERATURE
DEFAULT_TEMPERATURE = 0.3  # gats_mm.inference.text_to_image.DEFAULT_TEMPERATURE
MAX_CAPTION_TOKENS = 1024  # gats_mm.inference.captioning.MAX_CAPTION_TOKENS
EXIT_FAILED, EXIT_REFUSED, EXIT_INTERRUPTED = 1, 2, 130
RUNS = Path("runs")  # training's default outputs, never the shipped checkpoints


class Refused(ValueError):
    """The command line asks for what cannot be done; nothing was read or written (exit 2)."""


class Parser(argparse.ArgumentParser):
    """argparse with usage errors on one line (and a pointer to ``--help``), exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def json_path(text: str) -> Path | str:
    """``-`` (standard output) or a file path."""
    return text if text == "-" else Path(text)


def warn(command: str, message: str) -> None:
    print(f"gats-mm {command}: warning: {message}", file=sys.stderr)


def run_arguments(parser: argparse.ArgumentParser) -> None:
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
    device_argument(parser, "a single-process run (under torchrun, each rank's own GPU or the CPU)")


def device_argument(parser: argparse.ArgumentParser, what: str = "the models") -> None:
    parser.add_argument(
        "--device",
        default=None,
        help=f"where {what} run, e.g. cpu, cuda, cuda:1 (default: CUDA when present, else cpu)",
    )


def caption_arguments(parser: argparse.ArgumentParser) -> None:
    """``--checkpoint`` (a bimodal model), ``--vq`` and ``--device``."""
    parser.add_argument(
        "--checkpoint", type=Path, default=DEFAULT_BIMODAL, help=f"bimodal model folder (default {DEFAULT_BIMODAL})"
    )
    parser.add_argument("--vq", type=Path, default=DEFAULT_VQ, help=f"VQ tokenizer folder (default {DEFAULT_VQ})")
    device_argument(parser)


def generation_arguments(
    parser: argparse.ArgumentParser, default: Path = DEFAULT_VIT, evaluation: bool = False
) -> None:
    """``--checkpoint`` (a ViT or bimodal model), ``--vq``, MaskGIT's ``--iterations``,
    ``--guidance`` and ``--temperature``, ``--candidates`` and ``--reader``, and ``--device``. An
    ``evaluation`` draws once, at temperature 1, unless ``--candidates`` and ``--temperature`` say
    otherwise, so that its figures never change with the defaults a user gets."""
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
    temperature = 1.0 if evaluation else DEFAULT_TEMPERATURE
    parser.add_argument(
        "--temperature",
        type=ranged(float, 0.0, MAX_TEMPERATURE),
        default=temperature,
        help=f"sampling temperature of the image codes, 0 (the likeliest) to {MAX_TEMPERATURE:g} "
        f"(default {temperature:g})",
    )
    choosing = "1" if evaluation else f"{DEFAULT_CANDIDATES} when a bimodal model draws or --reader is given, else 1"
    parser.add_argument(
        "--candidates",
        type=ranged(int, 1, MAX_CANDIDATES),
        default=1 if evaluation else None,
        help=f"draw each image this many times and keep the drawing in which the bimodal model reads its "
        f"prompt best, at most {MAX_CANDIDATES} (default {choosing})",
    )
    parser.add_argument(
        "--reader", type=Path, default=None, help="the bimodal model that chooses among candidates (default: the model)"
    )
    device_argument(parser)


def device(args: argparse.Namespace):
    """The ``torch.device`` ``--device`` names (default: CUDA when present, else the CPU)."""
    from gats_mm.inference.pipelines import resolve_device

    try:
        return resolve_device(args.device)
    except ValueError as error:
        raise Refused(f"--device: {error}") from None


def load(args: argparse.Namespace, captions: bool = False):
    """(model, VQ tokenizer) named by ``--checkpoint`` and ``--vq``, on ``--device``; ``captions``:
    it must caption. For a command that draws, ``args.reader`` becomes the bimodal model that
    chooses among candidates (``--reader``, else the model itself when it is one; None for a
    ViT alone) and ``args.candidates`` its number."""
    from gats_mm.core.checkpoint import CheckpointError
    from gats_mm.models.bimodal import Bimodal, load_model
    from gats_mm.models.vq import VQTokenizer

    on = device(args)
    try:
        model = load_model(args.checkpoint)
        if captions and not isinstance(model, Bimodal):
            raise Refused(f"{args.checkpoint} is a {model.kind} checkpoint; captioning needs a bimodal one")
        vq = VQTokenizer.from_pretrained(args.vq)
        if hasattr(args, "reader"):
            reader = model if args.reader is None else load_model(args.reader)
            if not isinstance(reader, Bimodal):
                if args.reader is not None or (args.candidates or 1) > 1:
                    raise Refused(f"{args.reader or args.checkpoint} is a {reader.kind} checkpoint; choosing "
                                  "among candidates needs a bimodal one: give --reader, or --candidates 1")  # fmt: skip
                reader = None
            if args.candidates is None:
                args.candidates = 1 if reader is None else DEFAULT_CANDIDATES
            args.reader = reader.to(on).eval() if reader is not None else None
    except CheckpointError as error:
        raise Refused(str(error)) from None
    return model.to(on).eval(), vq.to(on).eval()


def check_outputs(args: argparse.Namespace) -> None:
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
        writable(out, "-o")
    if isinstance(getattr(args, "json", None), Path):
        writable(args.json, "--json")
    if args.command == "train" and hasattr(args, "overwrite") and not (args.resume or args.overwrite):
        check_fresh(out, log)


def check_fresh(out: Path, log: Path | None) -> None:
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


def writable(path: Path, flag: str) -> None:
    """Refuse, before any work, an output path that is a folder or whose folder cannot be made."""
    if path.is_dir():
        raise Refused(f"{flag} {path} is a folder; give a file name")
    parent = next((p for p in (path.parent, *path.parent.parents) if p.exists()), Path("."))
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise Refused(f"{flag} {path}: {parent} is not a folder this user can write in")
