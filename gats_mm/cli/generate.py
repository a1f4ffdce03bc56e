"""``gats-mm generate``: text to image, MaskGIT decoding through GATS (section 5.2)."""

from __future__ import annotations

import argparse
from pathlib import Path

from gats_mm.cli.common import Refused, generation_arguments, load, warn
from gats_mm.flags import COUNT, ranged, with_example


def add(commands) -> None:
    generate = commands.add_parser(
        "generate",
        help="text to image: MaskGIT decoding through GATS, saved as a PNG",
        **with_example('gats-mm generate "An image of a red star in the top left corner." -o star.png'),
    )
    generate.add_argument("prompt", help='e.g. "An image of a red star in the top left corner."')
    generate.add_argument("-o", "--out", type=Path, required=True, help="output image file (PNG)")
    generation_arguments(generate)
    generate.add_argument("--seed", type=COUNT, default=0, help="random seed (default 0): same seed, same image")
    generate.add_argument(
        "--grid", type=ranged(int, 1, 64), default=1, help="N samples of the prompt tiled in one picture (default 1)"
    )
    generate.add_argument(
        "--scale", type=ranged(int, 1, 16), default=4, help="enlarge each 64px image this many times (default 4)"
    )
    generate.set_defaults(handler=_generate)


def _generate(args: argparse.Namespace) -> None:
    from PIL import Image

    from gats_mm.inference.text_to_image import encode_prompts, generate_images, tile
    from gats_mm.world.language import read

    model, vq = load(args)
    try:
        encode_prompts(model, [args.prompt])
    except ValueError as error:
        raise Refused(str(error)) from None
    if read(args.prompt) is None:
        warn("generate", "the prompt is outside the world's grammar (e.g. 'An image of a red cube in the "
             "center.'); the image may show nothing it says")  # fmt: skip
    progress = "drawing" if args.grid > 1 else None
    images = generate_images(model, vq, [args.prompt] * args.grid, args.iterations, args.guidance, args.seed,
                             progress=progress, candidates=args.candidates, reader=args.reader,
                             temperature=args.temperature)  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    partial = args.out.with_name(f".{args.out.stem}.partial{args.out.suffix}")  # never a half-written image
    Image.fromarray(tile(images, args.scale)).save(partial)
    partial.replace(args.out)
    print(f"{args.grid} image{'s' if args.grid > 1 else ''} of {args.prompt!r} saved to {args.out}")
