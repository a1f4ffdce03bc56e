"""``gats-mm train STAGE``: one command per stage of the chain (tokenizer, LM, VQ, ViT, the
bimodal swap; the agent's stages are in :mod:`gats_mm.cli.agent`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from gats_mm.cli import agent
from gats_mm.cli.common import DEFAULT_TRAITS, RUNS, SCHEDULE_CHOICES, Refused, run_arguments
from gats_mm.flags import COUNT, FRACTION, NON_NEGATIVE, POSITIVE, ranged, with_example
from gats_mm.models.presets import sized
from gats_mm.paths import DEFAULT_LM, DEFAULT_VIT, DEFAULT_VQ

MERGE_HELP = (
    "codes whose vectors lie this close are one code to the encoder (gats_mm.models.vq.merge_codes; "
    "0: none; default gats_mm.train.vq.MERGE_RADIUS, the shipped tokenizer's 0.03)"
)


def add(commands) -> None:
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
    text.set_defaults(handler=_tokenizer)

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
    run_arguments(lm)
    lm.set_defaults(handler=_lm)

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
    run_arguments(vq)
    vq.set_defaults(handler=_vq)

    merge = train.add_parser(
        "vq-merge",
        help="merge a trained tokenizer's near-identical codes (no optimiser step)",
        **with_example("gats-mm train vq-merge --vq tokenizers/vq --data data/train --out runs/vq-merged/model"),
    )
    merge.add_argument("--vq", type=Path, default=DEFAULT_VQ, help=f"the tokenizer to merge (default {DEFAULT_VQ})")
    merge.add_argument("--data", type=Path, required=True, help="the dataset folder it was trained on")
    merge.add_argument("--out", type=Path, required=True, help="a new folder for the merged tokenizer")
    merge.add_argument("--merge-radius", type=NON_NEGATIVE, default=None, help=MERGE_HELP)
    merge.set_defaults(handler=_vq_merge)

    vit = train.add_parser(
        "vit",
        help="the vision model and a small GATS, against the frozen LM (MaskGIT loss)",
        **with_example("gats-mm train vit --data data/train --val-data data/val --lm runs/lm/model"),
    )
    _text_image_arguments(vit, "vit", None)
    vit.add_argument("--lm", type=Path, default=DEFAULT_LM, help=f"the frozen language model (default {DEFAULT_LM})")
    vit.add_argument(
        "--language",
        choices=agent.LANGUAGE_CHOICES,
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
    vit.set_defaults(handler=_vit)

    bimodal = train.add_parser(
        "bimodal",
        help="the GATS swap: a new GATS over the frozen LM and vision model, two passes",
        **with_example(
            "gats-mm train bimodal --data data/train --val-data data/val --vision checkpoints/tiny/vit "
            "--steps 1200 --caption-weight 3 --gats-width 256 --gats-heads 16"
        ),
    )
    _text_image_arguments(bimodal, "bimodal", 400)
    bimodal.add_argument("--vision", type=Path, default=None, help=f"the pretrained ViT (default {DEFAULT_VIT})")
    bimodal.add_argument("--lm", type=Path, default=None, help="the frozen LM (default: the one the ViT names)")
    bimodal.add_argument(
        "--maskgit-weight", type=ranged(float, 0.0), default=1.0, help="weight of the text->image loss (default 1)"
    )
    bimodal.add_argument(
        "--caption-weight", type=ranged(float, 0.0), default=1.0, help="weight of the image->text loss (default 1)"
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
    bimodal.set_defaults(handler=_bimodal)
    agent.add_train_parser(train)
    agent.add_goal_parser(train)


def _text_image_arguments(parser: argparse.ArgumentParser, stage: str, steps: int | None) -> None:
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
    parser.add_argument(
        "--block-weight",
        type=ranged(float, 1.0, 100.0),
        default=1.0,
        help="weight of the text->image loss at the codes of blocks, against 1 at the table's (default 1)",
    )
    parser.add_argument("--gats-width", type=POSITIVE, default=None, help="GATS width (default: the preset's)")
    parser.add_argument("--gats-depth", type=POSITIVE, default=None, help="GATS layers (default: the preset's)")
    run_arguments(parser)


def _tokenizer(args: argparse.Namespace) -> None:
    from gats_mm.models import text

    out = text.build_default_tokenizer(args.out, args.n or text.DEFAULT_CORPUS_SIZE, args.seed)
    print(f"tokenizer saved at {out}")


def _lm(args: argparse.Namespace) -> dict:
    from gats_mm.train.lm import train_lm

    sizes = sized(args.preset, "lm")
    return train_lm(
        args.out, args.steps, args.seed, args.texts, log=args.log, resume=args.resume, data=args.data,
        traits=args.traits, **sizes,
    )[1]  # fmt: skip


def _vq(args: argparse.Namespace) -> None:
    from gats_mm.models.vq import GRIDS
    from gats_mm.train.vq import train_vq

    if args.preset != "tiny":
        raise ValueError("the paper gives no sizes of its VQ tokenizer (it adapts Parti's); --preset paper "
                         "sizes lm, vit, bimodal and agent")  # fmt: skip
    train_vq(
        args.data, args.out, args.steps, args.seed, args.batch_size, config=GRIDS[args.grid], log=args.log,
        resume=args.resume, **({} if args.merge_radius is None else {"merge_radius": args.merge_radius}),
    )  # fmt: skip
    print(f"tokenizer saved in {args.out}; log in {args.log}")


def _vq_merge(args: argparse.Namespace) -> None:
    from gats_mm.train.vq import merge_trained

    if args.out.exists() and (not args.out.is_dir() or any(args.out.iterdir())):
        raise Refused(f"--out {args.out} is not empty; give a new folder (the tokenizer in --vq is kept as is)")
    merged, moved = merge_trained(
        args.vq, args.data, args.out, **({} if args.merge_radius is None else {"merge_radius": args.merge_radius})
    )
    groups = len(merged.canonical.unique())
    print(f"merged tokenizer saved in {args.out}: {groups} code groups of {merged.config.codebook_size}; "
          f"{moved:.1%} of the training renders' codes change")  # fmt: skip


def _vit(args: argparse.Namespace) -> None:
    from gats_mm.train.vit import train_vit, train_vit_schedule

    sizes = (args.width, args.depth, args.gats_width, args.gats_depth)
    if args.init is not None and (any(v is not None for v in sizes) or args.preset != "tiny"):
        raise ValueError("--init takes the vision model's and the GATS's sizes from its checkpoint; give no sizes")
    if args.init is not None and args.language != "lm":
        raise ValueError("--init takes the language model from its checkpoint; give no --language")
    fresh = args.init is None
    vision = sized(args.preset, "vision", width=args.width, depth=args.depth) if fresh else None
    gats = sized(args.preset, "vit_gats", width=args.gats_width, depth=args.gats_depth) if fresh else None
    if args.steps is None:
        one_stage = {"--init": args.init, "--steer-text": args.steer_text or None, "--warmup": args.warmup}
        one_stage |= {"--lr": args.lr != 1e-3 or None, "--schedule": args.schedule != "cosine" or None}
        given = [flag for flag, value in one_stage.items() if value is not None]
        if given:
            raise ValueError(f"{', '.join(given)} shape one stage: give --steps too (the schedule sets its own)")
        train_vit_schedule(
            args.data, args.val_data, args.out, args.lm, args.vq, log=args.log, resume=args.resume,
            vision=vision, gats=gats, seed=args.seed, batch_size=args.batch_size,
            caption_drop=args.caption_drop, language=args.language, block_weight=args.block_weight,
        )  # fmt: skip
        print(f"ViT saved in {args.out}; each stage's log beside {args.log}")
        return
    train_vit(
        args.data, args.val_data, args.out, args.lm, args.vq, args.steps, args.seed, args.batch_size, args.lr,
        caption_drop=args.caption_drop, vision=vision, gats=gats, log=args.log, resume=args.resume,
        schedule=args.schedule, language=args.language, init=args.init, steer_text=args.steer_text,
        block_weight=args.block_weight, **({} if args.warmup is None else {"warmup": args.warmup}),
    )  # fmt: skip
    print(f"ViT saved in {args.out}; log in {args.log}")


def _bimodal(args: argparse.Namespace) -> None:
    from gats_mm.train.bimodal import train_bimodal

    resized = any(v is not None for v in (args.gats_width, args.gats_depth, args.gats_heads))
    gats = None  # with --init, the checkpoint's; sizes given anyway reach train_bimodal, which refuses them
    if args.init is None or resized or args.preset != "tiny":
        gats = sized(args.preset, "bimodal_gats", width=args.gats_width, depth=args.gats_depth, heads=args.gats_heads)
    train_bimodal(
        args.data, args.val_data, args.out, args.vision, args.lm, args.vq, args.steps, args.seed, args.batch_size,
        args.lr, caption_drop=args.caption_drop, maskgit_weight=args.maskgit_weight,
        caption_weight=args.caption_weight, block_weight=args.block_weight, gats=gats, log=args.log,
        resume=args.resume, schedule=args.schedule, init=args.init,
        **({} if args.warmup is None else {"warmup": args.warmup}),
    )  # fmt: skip
    print(f"bimodal model saved in {args.out}; log in {args.log}")
