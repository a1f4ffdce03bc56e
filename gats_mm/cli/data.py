"""``gats-mm data build|import|corpus``: the tabletop world's datasets, and your own."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gats_mm.cli.common import DEFAULT_TRAITS
from gats_mm.flags import COUNT, FRACTION, POSITIVE, ranged, with_example


def add(commands) -> None:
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
    build.set_defaults(handler=_build)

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
    imported.set_defaults(handler=_import)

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
    corpus.set_defaults(handler=_corpus)


def _build(args: argparse.Namespace) -> None:
    from gats_mm.world.dataset import build

    build(args.out, args.images, args.seed, args.split, args.size, args.max_blocks, args.shard_size, args.workers)
    print(f"dataset ready in {args.out}")


def _import(args: argparse.Namespace) -> None:
    from gats_mm.data import import_captions

    report = import_captions(
        args.images, args.captions, args.out, args.size, args.heldout, args.seed, caption_column=args.caption_column
    )
    skipped = sum(report["skipped"].values())
    reasons = ", ".join(f"{count} {reason}" for reason, count in report["skipped"].items())
    print(f"imported {report['imported']} of {report['rows']} rows into {args.out} ({report['heldout']} held out)")
    if skipped:
        print(f"skipped {skipped} broken rows: {reasons} (each in {args.out / 'skipped.jsonl'})", file=sys.stderr)


def _corpus(args: argparse.Namespace) -> None:
    from gats_mm.world.language import corpus

    texts = corpus(args.n, args.seed, args.max_blocks, split="text", traits=args.traits)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(texts) + "\n")
    print(f"{len(texts)} texts written to {args.out}")
