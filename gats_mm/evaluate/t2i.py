"""Text-to-image evaluation (``gats-mm eval t2i``): generate from held-out prompts, read each image
back with the scene detector, and compare it with the prompt's scene.

Prompts: the scenes of an evaluation set (:func:`gats_mm.world.splits.evaluation_scenes`: one or
two blocks; ``test``, new scenes of the training combinations, and ``compositional``, scenes
holding a colour x shape combination no paired training data has), captioned by the grammar with
a random template. Each set is scored apart, under its own key. An image is *exact* when the
detector finds exactly the prompt's blocks as (colour, shape, cell) triples, nothing extra; it
*matches colour and cell* when it does so for (colour, cell) pairs. Shape accuracy is per
prompted block: a found block of the same colour in the same cell with the same shape. The
unconditional rows generate from the same prompts with the caption dropped from GATS: the chance
level. Two diagnostics: ``no_block_found`` (images in which the detector sees no block at all)
and ``color_found`` (images holding a block of a colour the prompt names, wherever it is).

``placement`` looks one step earlier, at the first MaskGIT iteration: for one-block prompts of
every cell, how much of the fully masked image's predicted non-table probability lies in the
prompt's row, column and cell of the 3 x 3 grid (a model that ignores the caption's place puts
about a third in each row and column).

``sensitivity`` asks which words of the caption the prediction reads at all: on one-block scenes
of the set, the fully masked image's cross-entropy at the codes of the block's patches (patches
holding any block pixel of the render), with the true caption, with the block's colour (or shape)
changed in the caption alone (the same template and synonyms), and with the caption dropped.
``colour_swap_gap`` and ``shape_swap_gap`` are the rises in nats per block code when the word
lies; zero means the word is ignored, and a model that reads the colour pays for a wrong one.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch
from torch import Tensor

from gats_mm.inference.text_to_image import DEFAULT_GUIDANCE, encode_prompts, generate_images
from gats_mm.models.bimodal import Bimodal
from gats_mm.models.vit import MASK_CODE, ViT
from gats_mm.models.vq import VQTokenizer
from gats_mm.world.description import CELLS, COLORS, SHAPES, Scene
from gats_mm.world.detector import detect
from gats_mm.world.language import caption
from gats_mm.world.scene import TABLE_RGB, render
from gats_mm.world.splits import EVALUATION_SETS, evaluation_scenes


def prompts(n: int, seed: int = 0, which: str = "test") -> list[tuple[Scene, str]]:
    """The first ``n`` (scene, caption) prompts of evaluation set ``which``, one or two blocks."""
    return [
        (scene, caption(scene, np.random.default_rng([seed, 3, i])))
        for i, scene in evaluation_scenes(which, n, seed, max_blocks=2)
    ]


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

    def rate(match, blocks: int) -> float | None:
        selected = [(t, f) for t, f in pairs if len(t.blocks) == blocks]
        return sum(match(t, f) for t, f in selected) / len(selected) if selected else None

    def exact(truth: Scene, found: Scene) -> bool:
        return truth.summary() == found.summary()

    blocks = sum(len(t.blocks) for t, _ in pairs)
    return {
        "one_block_exact": rate(exact, 1),
        "two_block_exact": rate(exact, 2),
        "one_block_color_cell": rate(color_cell_match, 1),
        "two_block_color_cell": rate(color_cell_match, 2),
        "shape_accuracy": sum(shape_hits(t, f) for t, f in pairs) / blocks if blocks else None,
    }


@torch.inference_mode()
def placement(model: ViT, colors: tuple[str, ...] = ("red", "blue", "green")) -> dict[str, float]:
    """Where the fully masked prediction puts a prompted block (see the module docstring).

    Prompts "An image of a {colour} cube at the {cell}." for the 9 cells and ``colors``. Per
    prompt, every code's probability of not being the table's code (the likeliest code of the
    image interior over all prompts) is summed over the tokens of the prompt's row, column and
    cell, over the sum on the whole interior. The outer ring of tokens (the image edge, coded
    apart) is left out; a token belongs to the cell its centre falls in. Returns the means, and
    the ``*_chance`` a uniform spread would give."""
    cases = [(r, c, f"An image of a {color} cube at the {name}.") for r, row in enumerate(CELLS)
             for c, name in enumerate(row) for color in colors]  # fmt: skip
    device = next(model.parameters()).device
    text, mask = (t.to(device) for t in encode_prompts(model, [p for _, _, p in cases]))
    side = int(model.image_tokens**0.5)
    codes = torch.full((len(cases), model.image_tokens), MASK_CODE, device=device)
    probs = model(text, mask, codes).softmax(-1).view(len(cases), side, side, -1)[:, 1:-1, 1:-1]
    table = probs.mean((0, 1, 2)).argmax()
    mass = 1 - probs[..., table]  # [P, side - 2, side - 2]
    inner = side - 2
    centre = torch.arange(1, side - 1) + 0.5  # token centres, in tokens
    third = (centre * 3 / side).long()  # the grid row (or column) each centre falls in
    sums, chance = {"row": [], "column": [], "cell": []}, {"row": [], "column": [], "cell": []}
    for k, (r, c, _) in enumerate(cases):
        rows, cols = (third == r)[:, None].expand(inner, inner), (third == c)[None, :].expand(inner, inner)
        for key, region in (("row", rows), ("column", cols), ("cell", rows & cols)):
            sums[key].append(float(mass[k][region].sum() / mass[k].sum()))
            chance[key].append(float(region.float().mean()))
    return {f"placement_{k}": float(np.mean(v)) for k, v in sums.items()} | {
        f"placement_{k}_chance": float(np.mean(v)) for k, v in chance.items()
    }


def block_patches(images: np.ndarray, side: int) -> np.ndarray:
    """Which of the ``side`` x ``side`` patches of each render show a block: uint8 images
    [B, H, W, 3] -> bool [B, side * side], True where a pixel is off the table's colour by more
    than 24 of 255 (the table is one flat grey; blocks and their edges are not)."""
    patch = images.shape[1] // side
    table = np.round(np.asarray(TABLE_RGB) * 255)
    off = np.abs(images.astype(np.float64) - table).max(-1) > 24
    return off.reshape(len(images), side, patch, side, patch).any((2, 4)).reshape(len(images), -1)


def sensitivity(model: ViT, vq: VQTokenizer, n: int = 100, seed: int = 0, which: str = "test") -> dict[str, float]:
    """:func:`word_sensitivity` of a ViT."""

    def predict(texts: list[str], drop: bool, codes: Tensor) -> Tensor:
        text, mask = (t.to(codes.device) for t in encode_prompts(model, texts))
        return model(text, mask, codes, torch.full((len(texts),), drop, device=codes.device))

    return word_sensitivity(predict, vq, n, seed, next(model.parameters()).device, which)


@torch.no_grad()
def word_sensitivity(
    predict: Callable[[list[str], bool, Tensor], Tensor],
    vq: VQTokenizer,
    n: int = 100,
    seed: int = 0,
    device: torch.device | str = "cpu",
    which: str = "test",
) -> dict[str, float]:
    """Which caption words a text-to-image model's fully masked prediction reads (see the module
    docstring): mean cross-entropy per block code with the true caption (``block_code_nll``), the
    rises when the colour or the shape word is changed, and when the caption is dropped; the
    scenes are the first ``n`` one-block scenes of evaluation set ``which``.
    ``predict(captions, dropped, codes [n, N])`` returns image logits [n, N, codebook]."""
    scenes = [scene for _, scene in evaluation_scenes(which, n, seed, max_blocks=1)]
    images = np.stack([render(scene, vq.config.image_size) for scene in scenes])
    codes = vq.encode(torch.from_numpy(images).to(device)).flatten(1)
    block = torch.from_numpy(block_patches(images, int(codes.shape[1] ** 0.5))).to(device)
    colours, shapes = list(COLORS), list(SHAPES)

    def told(change) -> list[str]:
        return [caption(change(s), np.random.default_rng([seed, 4, i])) for i, s in enumerate(scenes)]

    def nll(texts: list[str], drop: bool = False) -> float:
        logits = predict(texts, drop, torch.full_like(codes, MASK_CODE))
        loss = torch.nn.functional.cross_entropy(logits.transpose(1, 2), codes, reduction="none")
        return float(loss[block].mean())

    def recolour(s: Scene) -> Scene:
        b = s.blocks[0]
        return Scene((replace(b, color=colours[(colours.index(b.color) + 1) % len(colours)]),))

    def reshape(s: Scene) -> Scene:
        b = s.blocks[0]
        return Scene((replace(b, shape=shapes[(shapes.index(b.shape) + 1) % len(shapes)]),))

    true = nll(told(lambda s: s))
    return {
        "block_code_nll": true,
        "colour_swap_gap": nll(told(recolour)) - true,
        "shape_swap_gap": nll(told(reshape)) - true,
        "caption_drop_gap": nll(told(lambda s: s), drop=True) - true,
    }


def evaluate_t2i(
    model: ViT,
    vq: VQTokenizer,
    n: int = 500,
    seed: int = 0,
    guidance: float = DEFAULT_GUIDANCE,
    iterations: int = 8,
    sets: tuple[str, ...] = EVALUATION_SETS,
    progress: bool = False,
    candidates: int = 1,
    reader: Bimodal | None = None,
    temperature: float = 1.0,
) -> dict:
    """Generate one image per prompt of each evaluation set in ``sets`` (``n`` each; and once more
    with the caption dropped) and score them; see the module docstring. ``candidates`` > 1: each
    image is the drawing ``reader`` (default: the model) reads its prompt in best of that many
    (:func:`gats_mm.inference.text_to_image.generate_images`); the unconditional rows stay one
    drawing each, the drawing's chance level. ``temperature``: of the codes' sampling (the
    unconditional rows too). Keys as ``gats-mm eval t2i`` writes them: one entry
    per set, then the set-free ``placement`` figures and the settings."""
    if n < 1:
        raise ValueError("--n must be >= 1")
    results = {}
    for which in sets:
        cases = prompts(n, seed, which)
        texts = [text for _, text in cases]
        bars = [f"{which}: {what}" if progress else None for what in ("drawing", "drawing, caption dropped")]
        conditional = generate_images(
            model, vq, texts, iterations, guidance, seed, progress=bars[0], candidates=candidates, reader=reader,
            temperature=temperature,
        )  # fmt: skip
        unconditional = generate_images(
            model, vq, texts, iterations, 0.0, seed, unconditional=True, progress=bars[1], temperature=temperature
        )
        found = [detect(image) for image in conditional]
        figures = score([(scene, f) for (scene, _), f in zip(cases, found, strict=True)])
        chance = score([(scene, detect(image)) for (scene, _), image in zip(cases, unconditional, strict=True)])
        figures["unconditional_exact"] = chance["one_block_exact"]
        figures["unconditional_color_cell"] = chance["one_block_color_cell"]
        figures["no_block_found"] = sum(not f.blocks for f in found) / n
        pairs = zip([scene for scene, _ in cases], found, strict=True)
        named = [{b.color for b in truth.blocks} & {b.color for b in seen.blocks} for truth, seen in pairs]
        figures["color_found"] = sum(map(bool, named)) / n
        figures |= sensitivity(model, vq, min(n, 100), seed, which)
        figures |= {"n": n, "one_block_prompts": sum(len(s.blocks) == 1 for s, _ in cases)}
        results[which] = figures
    settings = {
        "guidance": guidance, "steps": iterations, "candidates": candidates, "seed": seed, "temperature": temperature
    }  # fmt: skip
    return results | placement(model) | settings
