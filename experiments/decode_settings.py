"""Does any MaskGIT decoding setting make a text-image model draw the prompted shape? (docs/shapes.md)

    python experiments/decode_settings.py [--checkpoint checkpoints/tiny/vit] [--n 60] [--seed 1] \
        [--settings 8,4.5,1 24,1,3 8,4.5,1,0.5 ...]

Decodes, with the ViT or bimodal model at ``--checkpoint``, the first ``--n`` one-block prompts
of the ``test`` evaluation set at ``--seed`` (the selection seed) under a few (iterations, choice
temperature, guidance and, optionally, the codes' sampling temperature, default 1) settings and
prints, per setting, how many images the scene detector reads back exactly (colour, shape and
cell), how many hold a block of the prompted colour and shape, how many the prompted colour in
the prompted cell, and the three shapes it detects most often.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import torch

from gats_mm.evaluate.t2i import prompts
from gats_mm.inference.text_to_image import decode_codes, encode_prompts
from gats_mm.models.bimodal import load_model
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VIT, DEFAULT_VQ
from gats_mm.world.detector import detect

SETTINGS = [(8, 4.5, 1.0, 1.0), (24, 4.5, 1.0, 1.0), (8, 1.0, 1.0, 1.0), (24, 1.0, 1.0, 1.0), (8, 4.5, 3.0, 1.0),
            (24, 1.0, 3.0, 1.0)]  # fmt: skip


def setting(text: str) -> tuple[int, float, float, float]:
    """``"8,4.5,1"`` -> (8, 4.5, 1.0, 1.0); ``"8,4.5,1,0.5"`` -> (8, 4.5, 1.0, 0.5)."""
    iterations, choice, guidance, *sampling = text.split(",")
    return int(iterations), float(choice), float(guidance), float(sampling[0]) if sampling else 1.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_VIT)
    parser.add_argument("--n", type=int, default=60)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--settings",
        nargs="+",
        type=setting,
        default=SETTINGS,
        metavar="I,C,G[,T]",
        help="iterations,choice temperature,guidance[,sampling temperature] (default: the table in docs/shapes.md)",
    )
    args = parser.parse_args()
    vit, vq = load_model(args.checkpoint), VQTokenizer.from_pretrained(DEFAULT_VQ)
    cases = [case for case in prompts(3 * args.n, args.seed, "test") if len(case[0].blocks) == 1][: args.n]
    ids, mask = encode_prompts(vit, [text for _, text in cases])
    print("| iterations | choice temperature | guidance | sampling temperature | exact | colour + shape "
          "| colour + cell | shapes seen most |")  # fmt: skip
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for iterations, choice, guidance, sampling in args.settings:
        generator = torch.Generator().manual_seed(args.seed)
        codes = vit.generate(
            ids, mask, iterations=iterations, guidance=guidance, choice_temperature=choice, generator=generator,
            temperature=sampling,
        )  # fmt: skip
        found = [detect(image) for image in decode_codes(vq, codes)]
        truth = [scene.blocks[0] for scene, _ in cases]
        exact = sum(f.summary() == s.summary() for (s, _), f in zip(cases, found, strict=True))
        shaped = sum(
            any((b.color, b.shape) == (t.color, t.shape) for b in f.blocks) for t, f in zip(truth, found, strict=True)
        )
        placed = sum(
            len(f.blocks) == 1 and (f.blocks[0].color, f.blocks[0].cell) == (t.color, t.cell)
            for t, f in zip(truth, found, strict=True)
        )
        seen = ", ".join(
            f"{shape} {count}" for shape, count in Counter(b.shape for f in found for b in f.blocks).most_common(3)
        )
        print(f"| {iterations} | {choice} | {guidance} | {sampling} | {exact} | {shaped} | {placed} | {seen} |")
    print(f"of {len(cases)} one-block prompts; chance for the shape: 1 in 6")


if __name__ == "__main__":
    main()
