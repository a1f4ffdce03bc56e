"""Which merge radius for the VQ tokenizer's codes? (docs/world.md, "Merged codes")

    python experiments/merge_radius.py --data data/train [--captioner FOLDER] [--radii 0 0.03] [--json PATH]

For each radius, merges the shipped tokenizer's codes over the training renders
(:func:`gats_mm.models.vq.merge_codes`; the tokenizer's own merge undone first) and scores, on the
first 120 prompts of the ``test`` set at the selection seed (1): how many codes of the prompts'
renders a decode and encode gives back, how many codes of the shipped ViT's drawings encoding
their pixels gives back, and the scenes a bimodal model (``--captioner``, default the shipped one)
captions exactly from the renders, from their reconstructions, from the drawings' own codes and
from the drawings' pixels (the loop the demo runs). Default radii: 0, 0.003, 0.01, 0.03, 0.06.
The radius is chosen here; ``gats-mm eval`` reports at seed 0.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from gats_mm.data import load
from gats_mm.evaluate.t2i import prompts
from gats_mm.inference.captioning import caption_codes
from gats_mm.inference.text_to_image import DEFAULT_GUIDANCE, decode_codes, encode_prompts
from gats_mm.models.bimodal import load_model
from gats_mm.models.vq import VQTokenizer, code_counts, merge_codes
from gats_mm.paths import DEFAULT_BIMODAL, DEFAULT_VIT, DEFAULT_VQ
from gats_mm.world.language import read
from gats_mm.world.scene import render

SELECTION_SEED = 1


def exact(model, codes: torch.Tensor, truth: list) -> int:
    said = [read(c.text) for c in caption_codes(model, codes)]
    return sum(s is not None and sorted(map(tuple, s)) == t for s, t in zip(said, truth, strict=True))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="the tokenizer's training renders")
    parser.add_argument("--radii", type=float, nargs="+", default=[0, 0.003, 0.01, 0.03, 0.06])
    parser.add_argument("--captioner", type=Path, default=DEFAULT_BIMODAL, help="the bimodal model that captions")
    parser.add_argument("--n", type=int, default=120)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    shipped = VQTokenizer.from_pretrained(DEFAULT_VQ)
    counts = code_counts(shipped, torch.from_numpy(load(args.data)[0]))
    vit, captioner = load_model(DEFAULT_VIT), load_model(args.captioner)
    cases = prompts(args.n, SELECTION_SEED, "test")
    truth = [sorted((b.color, b.shape, b.cell) for b in scene.blocks) for scene, _ in cases]
    renders = torch.from_numpy(np.stack([render(scene) for scene, _ in cases]))
    with torch.inference_mode():
        ids, mask = encode_prompts(vit, [text for _, text in cases])
        generator = torch.Generator().manual_seed(SELECTION_SEED)
        drawn = vit.generate(ids, mask, iterations=8, guidance=DEFAULT_GUIDANCE, generator=generator)
    rows = []
    for radius in args.radii:
        vq = merge_codes(shipped, counts, radius)
        with torch.inference_mode():
            codes = vq.encode(renders).flatten(1)
            again = vq.encode(torch.from_numpy(decode_codes(vq, codes))).flatten(1)
            drawn_codes = vq.canonical[drawn]
            drawn_again = vq.encode(torch.from_numpy(decode_codes(vq, drawn))).flatten(1)
        row = {
            "radius": radius,
            "groups": len(vq.canonical.unique()),
            "render_round_trip_codes": (again == codes).float().mean().item(),
            "drawing_round_trip_codes": (drawn_again == drawn_codes).float().mean().item(),
            "captions_exact_renders": exact(captioner, codes, truth),
            "captions_exact_reconstructions": exact(captioner, again, truth),
            "captions_exact_drawing_codes": exact(captioner, drawn_codes, truth),
            "captions_exact_drawing_pixels": exact(captioner, drawn_again, truth),
        }
        print(json.dumps(row), flush=True)
        rows.append(row)
    if args.json:
        args.json.write_text(json.dumps({"n": args.n, "seed": SELECTION_SEED, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
