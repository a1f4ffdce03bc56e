"""Held-out splits: colour x shape combinations and seeds that training never sees.

Compositional test: six of the 36 colour x shape combinations never appear in any training image
or training text. They form a Latin diagonal, so every colour and every shape is still seen in
training, each with five other partners. Seeds: every split draws its scenes from its own random
stream, ``numpy.random.default_rng([seed, SPLIT_IDS[split], index])``, so a held-out image is
never a training image whatever seeds a user picks.

- ``train``: training combinations only.
- ``val``: training combinations only, other random streams (validation losses, early stopping).
- ``test``: every combination; scenes drawn so that about half of them hold a held-out combination.
- ``text``: every combination, for the language model's corpus alone. No image is rendered from it
  (``world.dataset`` refuses it), so the held-out combinations are held out of paired image-text
  data only, as in the paper, whose LM has read of things no training image shows.

The evaluations of drawing and captioning (``gats-mm eval t2i|caption|cycle``) score two sets
apart, both taken from the ``test`` stream (:func:`evaluation_scenes`): ``test``, its scenes of
training combinations only (new scenes of what training saw), and ``compositional``, its scenes
that hold a held-out combination. A scene either holds one or not, so the two never share a
scene, and neither shares a stream with ``train`` or ``val``.
"""

from __future__ import annotations

import numpy as np

from gats_mm.world.description import COLORS, SHAPES, Block, Scene, sample_scene

HELDOUT_COMBOS = frozenset(
    {
        ("red", "star"),
        ("orange", "moon"),
        ("yellow", "pentagon"),
        ("green", "triangle"),
        ("blue", "circle"),
        ("purple", "cube"),
    }
)
ALL_COMBOS = [(c, s) for c in COLORS for s in SHAPES]
TRAIN_COMBOS = [combo for combo in ALL_COMBOS if combo not in HELDOUT_COMBOS]
SPLIT_IDS = {"train": 0, "val": 1, "test": 2, "text": 3}
IMAGE_SPLITS = ("train", "val", "test")  # those images are rendered from


def scene_rng(split: str, seed: int, index: int) -> np.random.Generator:
    """The random stream of scene ``index`` of a split."""
    if split not in SPLIT_IDS:
        raise ValueError(f"unknown split {split!r}; known: {', '.join(SPLIT_IDS)}")
    if seed < 0 or index < 0:
        raise ValueError("seed and index must be >= 0")
    return np.random.default_rng([seed, SPLIT_IDS[split], index])


def split_scene(split: str, seed: int, index: int, max_blocks: int = 4) -> Scene:
    """Scene ``index`` of a split: 1..max_blocks blocks from the split's combinations."""
    rng = scene_rng(split, seed, index)
    n_blocks = int(rng.integers(1, max_blocks + 1))
    if split == "text":
        return sample_scene(rng, n_blocks, ALL_COMBOS)
    if split != "test":
        return sample_scene(rng, n_blocks, TRAIN_COMBOS)
    if rng.random() < 0.5:  # make sure one held-out combination is in the scene
        heldout = sorted(HELDOUT_COMBOS)[int(rng.integers(len(HELDOUT_COMBOS)))]
        rest = [c for c in ALL_COMBOS if c != heldout]
        scene = sample_scene(rng, n_blocks, rest)
        first = scene.blocks[0]
        return Scene((type(first)(heldout[0], heldout[1], first.x, first.y, first.yaw), *scene.blocks[1:]))
    return sample_scene(rng, n_blocks, ALL_COMBOS)


def is_heldout(block: Block) -> bool:
    """Is the block's colour x shape combination one that training never sees?"""
    return (block.color, block.shape) in HELDOUT_COMBOS


def has_heldout(scene: Scene) -> bool:
    return any(is_heldout(b) for b in scene.blocks)


EVALUATION_SETS = ("test", "compositional")


def evaluation_scenes(which: str, n: int, seed: int = 0, max_blocks: int = 2) -> list[tuple[int, Scene]]:
    """The first ``n`` scenes of an evaluation set (see the module docstring), each with its index
    in the test split's stream: ``split_scene("test", seed, index, max_blocks)`` for the indices
    whose scene holds no held-out combination (``which="test"``) or holds one
    (``"compositional"``), in order."""
    if which not in EVALUATION_SETS:
        raise ValueError(f"unknown evaluation set {which!r}; known: {', '.join(EVALUATION_SETS)}")
    if n < 1:
        raise ValueError("--n must be >= 1")
    wanted, found, index = which == "compositional", [], 0
    while len(found) < n:
        scene = split_scene("test", seed, index, max_blocks)
        if has_heldout(scene) == wanted:
            found.append((index, scene))
        index += 1
    return found
