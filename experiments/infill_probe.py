"""Can the ViT draw a shape at all, given everything but the block? (docs/shapes.md)

    python experiments/infill_probe.py [--checkpoint checkpoints/tiny/vit] [--n 60] [--seed 1]
    python experiments/infill_probe.py --checkpoint checkpoints/tiny/bimodal    # a bimodal model too

For the first ``--n`` one-block scenes of the ``test`` evaluation set at ``--seed``: render the
scene, encode it, and mask a square of codes around the block (the block's patches' bounding
square, one code wider on every side, so that the mask's outline tells nothing of the shape).
The ViT (or the bimodal model at ``--checkpoint``) then fills the square in, MaskGIT-style over
its codes alone (``--iterations``, the most confident masked codes committed first), once with
the true caption and once with the caption whose shape word names the next shape. Prints how
often the scene detector then reads the block back with the true shape, with the other shape,
and how often the true render itself reads right (the ceiling). A model that can draw shapes
follows the caption's shape word.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from gats_mm.evaluate.t2i import block_patches
from gats_mm.inference.text_to_image import decode_codes, encode_prompts
from gats_mm.models.bimodal import load_model
from gats_mm.models.vit import MASK_CODE, ViT
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VIT, DEFAULT_VQ
from gats_mm.world.description import SHAPES, Scene
from gats_mm.world.detector import detect
from gats_mm.world.language import caption
from gats_mm.world.scene import render
from gats_mm.world.splits import evaluation_scenes


def square_mask(image: np.ndarray, side: int) -> np.ndarray:
    """[side * side] bool: the bounding square of the codes holding block pixels, one code wider."""
    rows, cols = np.nonzero(block_patches(image[None], side).reshape(side, side))
    mask = np.zeros((side, side), bool)
    mask[max(rows.min() - 1, 0) : rows.max() + 2, max(cols.min() - 1, 0) : cols.max() + 2] = True
    return mask.ravel()


@torch.inference_mode()
def infill(vit: ViT, texts: list[str], codes: torch.Tensor, masked: torch.Tensor, iterations: int, seed: int):
    """Fill the masked codes in: each iteration samples every masked code from the conditional
    logits and commits the most likely share of them; codes [B, N], masked [B, N] bool."""
    generator = torch.Generator().manual_seed(seed)
    text, text_mask = encode_prompts(vit, texts)
    tokens = codes.masked_fill(masked, MASK_CODE)
    total = masked.sum(1)
    for t in range(iterations):
        still = tokens == MASK_CODE
        if not still.any():
            break
        probs = vit(text, text_mask, tokens).softmax(-1)
        sampled = torch.multinomial(probs.flatten(0, 1), 1, generator=generator).view(tokens.shape)
        confidence = probs.gather(-1, sampled[..., None])[..., 0].masked_fill(~still, -1.0)
        keep = torch.ceil(total * (t + 1) / iterations).long() - (masked & ~still).sum(1)
        order = confidence.argsort(1, descending=True)
        chosen = torch.zeros_like(still)
        for row in range(len(tokens)):
            chosen[row, order[row, : max(int(keep[row]), 0)]] = True
        tokens = torch.where(chosen & still, sampled, tokens)
    return tokens


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_VIT)
    parser.add_argument("--n", type=int, default=60)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--iterations", type=int, default=8)
    args = parser.parse_args()
    vit, vq = load_model(args.checkpoint), VQTokenizer.from_pretrained(DEFAULT_VQ)
    scenes = [scene for _, scene in evaluation_scenes("test", args.n, args.seed, max_blocks=1)]
    images = np.stack([render(scene, vq.config.image_size) for scene in scenes])
    codes = vq.encode(torch.from_numpy(images)).flatten(1).long()
    side = math.isqrt(codes.shape[1])
    masked = torch.from_numpy(np.stack([square_mask(image, side) for image in images]))
    other = [Scene((replace(s.blocks[0], shape=SHAPES[(SHAPES.index(s.blocks[0].shape) + 1) % 6]),)) for s in scenes]
    ceiling = sum(bool(detect(image).blocks) and detect(image).blocks[0].shape == s.blocks[0].shape
                  for image, s in zip(images, scenes, strict=True))  # fmt: skip
    print(f"{args.n} one-block test scenes (seed {args.seed}); a square of {float(masked.sum(1).float().mean()):.1f} "
          f"codes masked on average; true renders read with their shape: {ceiling}")  # fmt: skip
    for name, told in (("true caption", scenes), ("next shape in the caption", other)):
        texts = [caption(s, np.random.default_rng([args.seed, 6, i])) for i, s in enumerate(told)]
        found = [detect(image) for image in decode_codes(vq, infill(vit, texts, codes, masked, args.iterations, 0))]
        shapes = [f.blocks[0].shape if len(f.blocks) == 1 else None for f in found]
        true = sum(shape == s.blocks[0].shape for shape, s in zip(shapes, scenes, strict=True))
        said = sum(shape == s.blocks[0].shape for shape, s in zip(shapes, told, strict=True))
        print(f"{name}: the true shape {true}, the caption's shape {said}, of {args.n} (chance {args.n / 6:.0f})")


if __name__ == "__main__":
    main()
