"""Text-to-image evaluation (``gats-mm eval t2i``): generate from held-out prompts, read each image
back with the scene detector, and compare it with the prompt's scene.

Prompts: scenes ``split_scene("test", seed, i, max_blocks=2)`` (one or two blocks; about half
hold a colour x shape combination that no training image or text has), captioned by the grammar
with a random template. An image *matches colour and cell* when the detector finds exactly the
prompt's blocks as (colour, cell) pairs, no more, no fewer. Shape accuracy is per prompted block:
a found block of the same colour in the same cell with the same shape. The unconditional row
generates from the same prompts with the caption dropped from GATS: the chance level.
Two diagnostics: ``no_block_found`` (images in which the detector sees no block at all) and
``color_found`` (images holding a block of a colour the prompt names, wherever it is).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from gats_mm.text_to_image import generate_images
from gats_mm.vit import ViT
from gats_mm.vq import VQTokenizer
from gats_mm.world.description import Scene
from gats_mm.world.detector import detect
from gats_mm.world.language import caption
from gats_mm.world.splits import HELDOUT_COMBOS, split_scene


def prompts(n: int, seed: int = 0) -> list[tuple[Scene, str]]:
    """The first ``n`` held-out (scene, caption) prompts of one or two blocks."""
    scenes = [split_scene("test", seed, i, max_blocks=2) for i in range(n)]
    return [(scene, caption(scene, np.random.default_rng([seed, 3, i]))) for i, scene in enumerate(scenes)]


def color_cell_match(truth: Scene, found: Scene) -> bool:
    """The found blocks are exactly the true ones as a multiset of (colour, cell)."""
    return Counter((b.color, b.cell) for b in truth.blocks) == Counter((b.color, b.cell) for b in found.blocks)


def shape_hits(truth: Scene, found: Scene) -> int:
    """True blocks with a found block of the same colour, cell and shape (each found block used once)."""
    left = Counter((b.color, b.cell, b.shape) for b in found.blocks)
    hits = 0
    for b in truth.blocks:
        key = (b.color, b.cell, b.shape)
        if left[key]:
            left[key] -= 1
            hits += 1
    return hits


def score(pairs: list[tuple[Scene, Scene]]) -> dict:
    """Figures over (prompt scene, detected scene) pairs."""

    def rate(selected: list[tuple[Scene, Scene]]) -> float | None:
        return sum(color_cell_match(t, f) for t, f in selected) / len(selected) if selected else None

    def shapes(selected: list[tuple[Scene, Scene]]) -> float | None:
        blocks = sum(len(t.blocks) for t, _ in selected)
        return sum(shape_hits(t, f) for t, f in selected) / blocks if blocks else None

    heldout = [(t, f) for t, f in pairs if any((b.color, b.shape) in HELDOUT_COMBOS for b in t.blocks)]
    return {
        "one_block_color_cell": rate([p for p in pairs if len(p[0].blocks) == 1]),
        "two_block_color_cell": rate([p for p in pairs if len(p[0].blocks) == 2]),
        "shape_accuracy": shapes(pairs),
        "heldout_combo_color_cell": rate(heldout),
        "heldout_combo_shape_accuracy": shapes(heldout),
    }


def evaluate_t2i(
    model: ViT, vq: VQTokenizer, n: int = 500, seed: int = 0, guidance: float = 3.0, iterations: int = 8
) -> dict:
    """Generate one image per held-out prompt (and once more with the caption dropped) and score
    them; see the module docstring. Keys as ``gats-mm eval t2i`` writes them."""
    if n < 1:
        raise ValueError("--n must be >= 1")
    cases = prompts(n, seed)
    texts = [text for _, text in cases]
    conditional = generate_images(model, vq, texts, iterations, guidance, seed)
    unconditional = generate_images(model, vq, texts, iterations, 0.0, seed, unconditional=True)
    found = [detect(image) for image in conditional]
    results = score([(scene, f) for (scene, _), f in zip(cases, found, strict=True)])
    chance = score([(scene, detect(image)) for (scene, _), image in zip(cases, unconditional, strict=True)])
    results["unconditional_color_cell"] = chance["one_block_color_cell"]
    results["unconditional_two_block_color_cell"] = chance["two_block_color_cell"]
    results["no_block_found"] = sum(not f.blocks for f in found) / n
    results["color_found"] = (
        sum(
            any(b.color in {t.color for t in scene.blocks} for b in f.blocks)
            for (scene, _), f in zip(cases, found, strict=True)
        )
        / n
    )
    results |= {
        "guidance": guidance,
        "steps": iterations,
        "n": n,
        "one_block_prompts": sum(len(s.blocks) == 1 for s, _ in cases),
        "heldout_combo_prompts": sum(any((b.color, b.shape) in HELDOUT_COMBOS for b in s.blocks) for s, _ in cases),
        "seed": seed,
    }
    return results
