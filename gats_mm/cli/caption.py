"""``gats-mm caption``: image to text with the bimodal model (section 5.1)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gats_mm.cli.common import EXIT_FAILED, MAX_CAPTION_TOKENS, caption_arguments, json_path, load, warn
from gats_mm.flags import COUNT, POSITIVE, ranged, with_example


def add(commands) -> None:
    describe = commands.add_parser(
        "caption",
        help="image to text: caption image files with the bimodal model",
        **with_example("gats-mm caption img.png"),
    )
    describe.add_argument("images", type=Path, nargs="+", help="PNG or JPEG files, any size and mode")
    caption_arguments(describe)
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
        type=json_path,
        nargs="?",
        const="-",
        default=None,
        metavar="PATH",
        help="also write JSON lines (each caption's tokens, their log-probabilities, whether it parses) to PATH; "
        "--json alone or --json - prints them instead of the captions",
    )
    describe.set_defaults(handler=_caption)


def _caption(args: argparse.Namespace) -> int:
    """Each file captioned or named with its problem; the others go on."""
    from dataclasses import asdict

    import numpy as np

    from gats_mm.images import ImageError
    from gats_mm.inference.pipelines import Captioner

    captioner = Captioner(*load(args, captions=True))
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
            warn("caption", f"{path}: the caption does not parse in the world's grammar: the model is unsure of it")
    if isinstance(args.json, Path):
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text("".join(row + "\n" for row in rows))
    return EXIT_FAILED if failed else 0
