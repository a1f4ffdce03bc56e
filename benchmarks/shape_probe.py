"""Does the pretrained vision model see a block's shape where the block is?

The bimodal model's captions name a block's colour and cell but its shape at chance. This asks
whether the shape is there to be read: for every block of the first ``--images`` renders of a
world build, the vision model's residual stream after ``b`` blocks (as a GATS layer placed there
gathers it, ``recency_probe.frame_features``) at the 3 x 3 patches around the block's centre.
The top camera is orthographic over the table's [-1, 1]^2, so a block at (x, y) has its centre
in patch column floor((x + 1) / 2 G) and row floor((1 - y) / 2 G) of the G x G grid. Linear
probes (softmax regression on standardised features) are fit on the blocks of the first 5/6 of
the images and scored on the rest: on the nine patches' mean (what one attention read that
spreads its weight over the block can average), on the centre patch, and on the nine
concatenated; and, for reference, on the nine VQ codes one-hot. Prints held-out shape accuracy
per feature (chance: 1 / 6). The same probes are then scored on the blocks of the six held-out
colour x shape combinations in ``--test-images`` test-split renders (``world.splits``): no
training image holds one, so a probe reads them only if the features hold the shape apart from
the colour.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
import torch.nn.functional as F
from recency_probe import frame_features

from gats_mm.inference.captioning import encode_images
from gats_mm.models.vit import CODEBOOK, ViT
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VQ
from gats_mm.train.text_image import image_codes
from gats_mm.world.description import SHAPES
from gats_mm.world.scene import render
from gats_mm.world.splits import is_heldout, split_scene


def block_patches(scenes: list, grid: int) -> np.ndarray:
    """[n_blocks, 4]: image index, patch row and column of each block's centre (kept one patch
    inside the border so that its 3 x 3 neighbourhood exists), shape index."""
    rows = []
    for i, scene in enumerate(scenes):
        for block in scene.blocks:
            row, column = (np.clip(int(v * grid), 1, grid - 2) for v in ((1 - block.y) / 2, (block.x + 1) / 2))
            rows.append((i, row, column, SHAPES.index(block.shape)))
    return np.array(rows)


def neighbourhood(values: torch.Tensor, blocks: np.ndarray, grid: int) -> torch.Tensor:
    """values [N, grid * grid, ...] -> the 3 x 3 patches around each block [n_blocks, 9, ...]."""
    image, row, column = (torch.from_numpy(blocks[:, k]) for k in range(3))
    offsets = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)]
    return torch.stack([values[image, (row + dr) * grid + column + dc] for dr, dc in offsets], 1)


def probe(train: torch.Tensor, labels: torch.Tensor, test: torch.Tensor, expected: torch.Tensor, steps: int) -> float:
    """Held-out accuracy of softmax regression fit with Adam on standardised features."""
    mean, std = train.mean(0), train.std(0) + 1e-5
    train, test = (train - mean) / std, (test - mean) / std
    linear = torch.nn.Linear(train.shape[1], len(SHAPES))
    optimizer = torch.optim.Adam(linear.parameters(), lr=1e-2)
    g = torch.Generator().manual_seed(0)
    for _ in range(steps):
        batch = torch.randint(len(train), (512,), generator=g)
        loss = F.cross_entropy(linear(train[batch]), labels[batch])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        return (linear(test).argmax(-1) == expected).float().mean().item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a world build (`gats-mm data build`), its scenes known")
    parser.add_argument("--vit", default="checkpoints/tiny/vit", help="the ViT whose vision model is probed")
    parser.add_argument("--images", type=int, default=6000)
    parser.add_argument("--steps", type=int, default=800, help="optimiser steps of each probe")
    parser.add_argument("--test-images", type=int, default=1000, help="test renders for the held-out combinations")
    parser.add_argument("--vq", default=str(DEFAULT_VQ), help="the VQ tokenizer that encodes the test renders")
    args = parser.parse_args()
    torch.manual_seed(0)
    codes, scenes = image_codes(args.data)
    codes, scenes = torch.from_numpy(codes[: args.images].astype(np.int64)), scenes[: args.images]
    vision = ViT.from_pretrained(args.vit).vision.eval()
    grid = vision.config["patch_grid"]
    blocks = block_patches(scenes, grid)
    fit = blocks[:, 0] < len(scenes) * 5 // 6
    labels = torch.from_numpy(blocks[:, 3])
    vq = VQTokenizer.from_pretrained(args.vq)
    test_scenes = [split_scene("test", 0, i, max_blocks=2) for i in range(args.test_images)]
    test_codes = encode_images(vq, np.stack([render(scene, vq.config.image_size) for scene in test_scenes]), "cpu")
    test_blocks = block_patches(test_scenes, grid)
    heldout = torch.tensor([is_heldout(b) for scene in test_scenes for b in scene.blocks])
    test_labels = torch.from_numpy(test_blocks[:, 3])[heldout]
    print(f"{fit.sum()} blocks to fit the probes on, {(~fit).sum()} held out; {len(SHAPES)} shapes (chance 0.17)")
    print(f"{int(heldout.sum())} blocks of held-out combinations in {args.test_images} test renders")
    print()
    print("| features | mean of the 3 x 3 | centre patch | 3 x 3 concatenated | held-out combos: mean | concatenated |")
    print("|---|---:|---:|---:|---:|---:|")

    def row(name: str, patches: torch.Tensor, test: torch.Tensor, pooled: bool = True) -> None:
        """patches [n_blocks, 9, ...] of the training renders' blocks; test: the test renders'."""

        def score(pool, combos: bool = False) -> str:
            x = pool(patches)
            scored, expected = (pool(test[heldout]), test_labels) if combos else (x[~fit], labels[~fit])
            return f"{probe(x[fit], labels[fit], scored, expected, args.steps):.3f}"

        mean, centre, concatenated = (lambda p: p.mean(1)), (lambda p: p[:, 4]), (lambda p: p.flatten(1))
        if pooled:
            cells = [score(mean), score(centre), score(concatenated), score(mean, True), score(concatenated, True)]
        else:
            cells = ["-", "-", score(concatenated), "-", score(concatenated, True)]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)

    def one_hot(c: torch.Tensor, at: np.ndarray) -> torch.Tensor:
        return F.one_hot(neighbourhood(c, at, grid), CODEBOOK).float()

    row("VQ codes, one-hot", one_hot(codes, blocks), one_hot(test_codes, test_blocks), pooled=False)
    for depth in range(vision.depth + 1):
        row(
            f"vision model after {depth} blocks",
            neighbourhood(frame_features(vision, codes, depth), blocks, grid),
            neighbourhood(frame_features(vision, test_codes, depth), test_blocks, grid),
        )


if __name__ == "__main__":
    main()
