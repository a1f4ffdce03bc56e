"""Does the ViT read the shape word when it draws a block? Its conditionals over a block's codes.

    python experiments/block_conditionals.py [--checkpoint checkpoints/tiny/vit] [--n 60] [--seed 1]

For the first ``--n`` one-block scenes of the ``test`` evaluation set at ``--seed``, the true
render's codes, and three maskings of the codes that show block pixels (``block_patches``):

- ``alone``: one block code at a time, everything else given (the block's outline included);
- ``square``: the block's bounding square, one code wider, so the outline tells nothing of the
  shape (what :mod:`infill_probe` fills in), scored at the block's codes;
- ``all``: every code of the image masked, scored at the block's codes.

For each it prints the mean cross-entropy per block code with the true caption, and how much it
rises when the caption's shape word, or its colour word, is changed to the next one (a model
that draws the caption's shape pays for a wrong shape word). Last, a resampling test of the
conditionals themselves: every block code in turn is redrawn from the model's prediction with
it alone masked (the others as the walk has left them), and the scene detector reads the result.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch
import torch.nn.functional as F
from infill_probe import square_mask

from gats_mm.evaluate.t2i import block_patches
from gats_mm.inference.text_to_image import decode_codes, encode_prompts
from gats_mm.models.vit import CODEBOOK, MASK_CODE, ViT
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VIT, DEFAULT_VQ
from gats_mm.world.description import COLORS, SHAPES, Scene
from gats_mm.world.detector import detect
from gats_mm.world.language import caption
from gats_mm.world.scene import render
from gats_mm.world.splits import evaluation_scenes


def nth_block_code(block: torch.Tensor, k: int) -> torch.Tensor:
    """[B, N] bool: each image's k-th block code (none where it has fewer)."""
    chosen = torch.zeros_like(block)
    for row in range(len(block)):
        where = torch.nonzero(block[row])[:, 0]
        if k < len(where):
            chosen[row, where[k]] = True
    return chosen


@torch.inference_mode()
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=DEFAULT_VIT)
    parser.add_argument("--n", type=int, default=60)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    vit, vq = ViT.from_pretrained(args.checkpoint).eval(), VQTokenizer.from_pretrained(DEFAULT_VQ)
    scenes = [scene for _, scene in evaluation_scenes("test", args.n, args.seed, max_blocks=1)]
    images = np.stack([render(scene, vq.config.image_size) for scene in scenes])
    codes = vq.encode(torch.from_numpy(images)).flatten(1).long()
    side = int(codes.shape[1] ** 0.5)
    block = torch.from_numpy(block_patches(images, side))
    drop = torch.zeros(len(scenes), dtype=torch.bool)

    def shifted(field: str, names: list[str]):
        return lambda b: replace(b, **{field: names[(names.index(getattr(b, field)) + 1) % len(names)]})

    changes = {"true": lambda b: b, "shape": shifted("shape", list(SHAPES)), "colour": shifted("color", list(COLORS))}

    # One template and synonym stream per scene, whichever word is changed.
    def captions(change) -> list[str]:
        told = [Scene((change(s.blocks[0]),)) for s in scenes]
        return [caption(s, np.random.default_rng([args.seed, 6, i])) for i, s in enumerate(told)]

    prompts = {name: encode_prompts(vit, captions(change)) for name, change in changes.items()}

    def nll(inputs: torch.Tensor, scored: torch.Tensor, prompt: str) -> float:
        logits = vit(*prompts[prompt], codes.masked_fill(inputs, MASK_CODE), drop)
        return float(F.cross_entropy(logits.transpose(1, 2), codes, reduction="none")[scored].mean())

    square = torch.from_numpy(np.stack([square_mask(image, side) for image in images]))
    alone = [nth_block_code(block, k) for k in range(int(block.sum(1).max()))]
    settings = {
        "alone": [(m, m) for m in alone],
        "square": [(square, square & block)],
        "all": [(torch.ones_like(block), block)],
    }
    print(f"{args.n} one-block test scenes (seed {args.seed}), {int(block.sum())} block codes")
    print("| masked | NLL per block code, true caption | + shape word changed | + colour word changed |")
    print("| --- | ---: | ---: | ---: |")
    for name, maskings in settings.items():
        rows = [[nll(inputs, scored, p) * int(scored.sum()) for p in prompts] for inputs, scored in maskings]
        count = sum(int(scored.sum()) for _, scored in maskings)
        true, shape, colour = (sum(column) / count for column in zip(*rows, strict=True))
        print(f"| {name} | {true:.3f} | {shape - true:+.3f} | {colour - true:+.3f} |")

    generator, tokens, changed = torch.Generator().manual_seed(args.seed), codes.clone(), 0
    for masked in alone:
        probs = vit(*prompts["true"], tokens.masked_fill(masked, MASK_CODE), drop)[..., :CODEBOOK].softmax(-1)
        drawn = torch.multinomial(probs.flatten(0, 1), 1, generator=generator).view(tokens.shape)
        changed += int(((drawn != tokens) & masked).sum())
        tokens = torch.where(masked, drawn, tokens)
    found = [detect(image) for image in decode_codes(vq, tokens)]
    kept = sum(
        len(f.blocks) == 1 and f.blocks[0].shape == s.blocks[0].shape for f, s in zip(found, scenes, strict=True)
    )
    print(f"each block code redrawn alone in turn: {changed} of {int(block.sum())} changed; "
          f"the true shape read back in {kept} of {args.n}")  # fmt: skip


if __name__ == "__main__":
    main()
