"""``gats-mm eval WHAT``: the evaluations on held-out data, each printing its result as JSON
(``--json PATH`` also writes it)."""

from __future__ import annotations

import argparse
from pathlib import Path

from gats_mm.cli import agent
from gats_mm.cli.common import caption_arguments, device, device_argument, generation_arguments, load
from gats_mm.flags import COUNT, POSITIVE, with_example
from gats_mm.paths import DEFAULT_BIMODAL, DEFAULT_LM, DEFAULT_VQ


def add(commands) -> None:
    evaluate = commands.add_parser("eval", help="evaluate on held-out data")
    evaluate = evaluate.add_subparsers(dest="action", metavar="WHAT", required=True)
    vq = evaluate.add_parser(
        "vq",
        help="VQ reconstructions: PSNR, codebook use, detector agreement",
        **with_example("gats-mm eval vq --n 2000 --json vq.json"),
    )
    vq.add_argument("--checkpoint", type=Path, default=DEFAULT_VQ, help=f"tokenizer folder (default {DEFAULT_VQ})")
    device_argument(vq)
    vq.set_defaults(handler=_vq)
    detector = evaluate.add_parser(
        "detector",
        help="the scene detector on ground-truth renders",
        **with_example("gats-mm eval detector --n 1000 --json detector.json"),
    )
    detector.set_defaults(handler=_detector)
    lm = evaluate.add_parser(
        "lm",
        help="the language model: held-out perplexity, and how its states carry a caption's shape and colour",
        **with_example("gats-mm eval lm --seed 0"),
    )
    lm.add_argument("--checkpoint", type=Path, default=DEFAULT_LM, help=f"LM folder (default {DEFAULT_LM})")
    device_argument(lm)
    lm.set_defaults(handler=_lm)
    t2i = evaluate.add_parser(
        "t2i",
        help="text to image: held-out prompts, images read back by the scene detector",
        **with_example("gats-mm eval t2i --n 500 --seed 0 --json t2i.json"),
    )
    generation_arguments(t2i, evaluation=True)
    t2i.set_defaults(handler=_t2i)
    caption = evaluate.add_parser(
        "caption",
        help="captions of held-out renders, parsed and compared",
        **with_example("gats-mm eval caption --n 500 --seed 0 --json caption.json"),
    )
    caption_arguments(caption)
    caption.add_argument(
        "--data", type=Path, default=None, help="score exact captions of an import's held-out part instead"
    )
    caption.set_defaults(handler=_caption)
    cycle = evaluate.add_parser(
        "cycle",
        help="text -> image -> caption: does the caption give back the prompt?",
        **with_example("gats-mm eval cycle --n 200 --seed 0 --json cycle.json"),
    )
    generation_arguments(cycle, DEFAULT_BIMODAL, evaluation=True)
    cycle.set_defaults(handler=_cycle)
    agent.add_eval_parser(evaluate)
    for sub in (vq, detector, lm, t2i, caption, cycle):
        n = {t2i: 500, caption: 500, cycle: 200, lm: 2000}.get(sub, 1000)
        what = {lm: "texts of each held-out split"}.get(sub, "held-out scenes")
        if sub in (t2i, caption, cycle):
            what = "scenes of each evaluation set, test and compositional"
        sub.add_argument("--n", type=POSITIVE, default=n, help=f"{what} (default {n})")
        sub.add_argument(
            "--seed", type=COUNT, default=0, help="seed of the held-out scenes (default 0; choose settings on another)"
        )
        sub.add_argument("--json", type=Path, default=None, help="also write the result to this JSON file")


def _vq(args: argparse.Namespace) -> dict:
    from gats_mm.evaluate.vq import evaluate_vq
    from gats_mm.models.vq import VQTokenizer

    return evaluate_vq(VQTokenizer.from_pretrained(args.checkpoint).to(device(args)), args.n, args.seed)


def _detector(args: argparse.Namespace) -> dict:
    from gats_mm.world.detector import evaluate_detector

    return evaluate_detector(args.n, args.seed)


def _lm(args: argparse.Namespace) -> dict:
    from gats_mm.core.transformer import Transformer
    from gats_mm.evaluate.lm import evaluate_lm

    return evaluate_lm(Transformer.from_pretrained(args.checkpoint).to(device(args)), args.n, args.seed)


def _t2i(args: argparse.Namespace) -> dict:
    from gats_mm.evaluate.t2i import evaluate_t2i

    model, vq = load(args)
    return evaluate_t2i(model, vq, args.n, args.seed, args.guidance, args.iterations, progress=True,
                        candidates=args.candidates, reader=args.reader, temperature=args.temperature)  # fmt: skip


def _caption(args: argparse.Namespace) -> dict:
    from gats_mm.evaluate.caption import evaluate_caption, evaluate_imported_captions

    model, vq = load(args, captions=True)
    if args.data is not None:
        return evaluate_imported_captions(model, vq, args.data, args.n)
    return evaluate_caption(model, vq, args.n, args.seed, progress=True)


def _cycle(args: argparse.Namespace) -> dict:
    from gats_mm.evaluate.caption import evaluate_cycle

    model, vq = load(args, captions=True)
    return evaluate_cycle(model, vq, args.n, args.seed, args.guidance, args.iterations, progress=True,
                          candidates=args.candidates, reader=args.reader, temperature=args.temperature)  # fmt: skip
