"""Captioning evaluation (``gats-mm eval caption``) and the text -> image -> caption loop
(``gats-mm eval cycle``).

Held-out renders: scenes ``split_scene("test", seed, i, max_blocks=2)`` (one or two blocks;
more than half hold a colour x shape combination never trained on: 308 of the first 500 at seed
0), rendered by the simulator. A
caption is *exact* when it parses (``world.language.parse``) to the scene's summary: the same
blocks with the same colours, shapes and cells. Attribute F1: for colour, shape and cell, the F1
of the multiset of values the caption states against the scene's (an unparsable caption states
none), pooled over all images; ``attribute_f1`` is their mean. The frozen LM alone decodes the
same prompt without any image: one caption for every scene, the chance level.
``by_combination`` reports the exact rates again on the renders with only trained combinations
(``trained``) and on those holding a held-out one (``heldout``), and the teacher-forced shape
accuracy on the blocks of each kind: the held-out combinations test composition, not reading.

With ``--data`` (a folder from ``gats-mm data import``) the images are the folder's held-out
part and a caption is exact when it equals the imported caption after the tokenizer's
normalisation (case and spacing); decoding starts from ``[BOS]`` alone, as the captions were
trained, and the LM alone decodes from ``[BOS]`` too.
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from gats_mm.bimodal import Bimodal
from gats_mm.captioning import caption_codes, caption_images, encode_images, lm_alone
from gats_mm.data import load
from gats_mm.evaluate.t2i import prompts
from gats_mm.text import normalise
from gats_mm.text_to_image import DEFAULT_GUIDANCE, generate_images
from gats_mm.vq import VQTokenizer
from gats_mm.world.description import Block, Scene
from gats_mm.world.language import SHAPE_WORDS, ParseError, article, caption, parse
from gats_mm.world.scene import render
from gats_mm.world.splits import has_heldout, is_heldout, split_scene

ATTRIBUTES = ("color", "shape", "cell")


def read(text: str) -> list[tuple[str, str, str]] | None:
    """The (colour, shape, cell) summary a caption states, or None if it does not parse."""
    try:
        return parse(text)
    except ParseError:
        return None


def exact_rate(scenes: list[Scene], stated: list[list | None]) -> float | None:
    pairs = list(zip(scenes, stated, strict=True))
    return sum(s is not None and s == scene.summary() for scene, s in pairs) / len(pairs) if pairs else None


def attribute_f1(scenes: list[Scene], stated: list[list | None]) -> dict[str, float]:
    """Pooled F1 per attribute (see the module docstring)."""
    scores = {}
    for k, name in enumerate(ATTRIBUTES):
        hits = predicted = true = 0
        for scene, summary in zip(scenes, stated, strict=True):
            truth = Counter(block[k] for block in scene.summary())
            found = Counter(block[k] for block in summary or [])
            hits += sum((truth & found).values())
            predicted += sum(found.values())
            true += sum(truth.values())
        precision, recall = hits / max(predicted, 1), hits / max(true, 1)
        scores[name] = 2 * precision * recall / (precision + recall) if hits else 0.0
    return scores


def shape_word_at(text: str, block: Block) -> int:
    """Where ``block``'s shape word starts in caption ``text``, which names each block once as
    "a <colour> <shape word>"."""
    starts = [
        m.start(1)
        for form in SHAPE_WORDS[block.shape]
        for m in re.finditer(rf"\b{article(block.color)} {block.color} ({form})\b", text)
    ]
    if len(starts) != 1:
        raise ValueError(f"{text!r} does not name the {block.color} {block.shape} exactly once")
    return starts[0]


def teacher_forced_shape(model: Bimodal, codes: torch.Tensor, scenes: list[Scene], seed: int) -> float:
    """Teacher-forced shape accuracy (module docstring); codes [len(scenes), N]. Each shape word
    must be one token of the model's tokenizer (ours: the grammar's words are in its vocabulary)."""
    hits = [hit for row in shape_hits(model, codes, scenes, seed) for hit in row]
    return sum(hits) / len(hits)


@torch.inference_mode()
def shape_hits(model: Bimodal, codes: torch.Tensor, scenes: list[Scene], seed: int) -> list[list[bool]]:
    """Per scene, per block: is the block's true shape the likeliest of the six at its shape
    word, teacher-forced (see :func:`teacher_forced_shape`)?"""
    rng = np.random.default_rng([seed, 2])
    references = [caption(scene, rng) for scene in scenes]

    def lengths(texts: list[str]) -> list[int]:  # tokens with [BOS], without [EOS]
        return [int(m.sum()) - 1 for m in model.tokenize(texts)[1]]

    (bos,) = lengths([""])
    tokens = {}  # shape -> its words' token ids
    for shape, words in SHAPE_WORDS.items():
        ids, mask = model.tokenize([f"a {word}" for word in words])
        if bool((mask.sum(1) != bos + 3).any()):  # [BOS] "a" word [EOS]
            raise ValueError("teacher-forced shape accuracy needs every shape word to be one token")
        tokens[shape] = ids[:, bos + 1].to(codes.device)
    logp = []
    for start in range(0, len(scenes), 100):
        text, mask = (t.to(codes.device) for t in model.tokenize(references[start : start + 100]))
        logp += model.caption_logits(codes[start : start + 100], text, mask).log_softmax(-1).unbind()
    hits = []
    for scene, text, scores in zip(scenes, references, logp, strict=True):
        cuts = [text[: shape_word_at(text, block)] for block in scene.blocks]
        hits.append([])
        for block, at in zip(scene.blocks, lengths(cuts), strict=True):  # logits at at - 1 predict the word
            chance = {shape: torch.logsumexp(scores[at - 1, ids], 0) for shape, ids in tokens.items()}
            hits[-1].append(max(chance, key=chance.get) == block.shape)
    return hits


def evaluate_caption(model: Bimodal, vq: VQTokenizer, n: int = 500, seed: int = 0) -> dict:
    """Caption ``n`` held-out renders greedily and score them; see the module docstring."""
    if n < 1:
        raise ValueError("--n must be >= 1")
    scenes = [split_scene("test", seed, i, max_blocks=2) for i in range(n)]
    images = np.stack([render(scene, vq.config.image_size) for scene in scenes])
    codes = encode_images(vq, images, next(model.parameters()).device)
    stated = [read(c.text) for c in caption_codes(model, codes)]
    alone = lm_alone(model)
    f1 = attribute_f1(scenes, stated)
    hits = shape_hits(model, codes, scenes, seed)

    def subset(keep) -> float | None:
        chosen = [(s, c) for s, c in zip(scenes, stated, strict=True) if keep(s)]
        return exact_rate([s for s, _ in chosen], [c for _, c in chosen]) if chosen else None

    def shape(heldout: bool | None = None) -> float | None:  # over all blocks, or those of one kind of combination
        chosen = [h for scene, row in zip(scenes, hits, strict=True) for b, h in zip(scene.blocks, row, strict=True)
                  if heldout is None or is_heldout(b) == heldout]  # fmt: skip
        return sum(chosen) / len(chosen) if chosen else None

    def part(heldout: bool) -> dict:
        return {
            "one_block_exact": subset(lambda s: len(s.blocks) == 1 and has_heldout(s) == heldout),
            "two_block_exact": subset(lambda s: len(s.blocks) == 2 and has_heldout(s) == heldout),
            "teacher_forced_shape": shape(heldout),
            "n": sum(has_heldout(s) == heldout for s in scenes),
        }

    return {
        "one_block_exact": subset(lambda s: len(s.blocks) == 1),
        "two_block_exact": subset(lambda s: len(s.blocks) == 2),
        "attribute_f1": sum(f1.values()) / len(f1),
        "per_attribute_f1": f1,
        "teacher_forced_shape": shape(),
        "heldout_combo_exact": subset(has_heldout),
        "by_combination": {"trained": part(False), "heldout": part(True)},
        "lm_alone_exact": exact_rate(scenes, [read(alone)] * n),
        "lm_alone_caption": alone,
        "parsed": sum(s is not None for s in stated) / n,
        "n": n,
        "seed": seed,
    }


def evaluate_imported_captions(model: Bimodal, vq: VQTokenizer, data: str | Path, n: int = 500) -> dict:
    """Caption the first ``n`` held-out images of an imported folder greedily and count exact
    matches with their own captions (see the module docstring)."""
    if n < 1:
        raise ValueError("--n must be >= 1")
    images, references = load(data, "heldout")
    if images.shape[1] != vq.config.image_size:
        raise ValueError(f"{data} holds {images.shape[1]}px images, the tokenizer reads {vq.config.image_size}px")
    images, references = images[:n], references[:n]
    written = [c.text for c in caption_images(model, vq, images, prompt="")]
    alone = lm_alone(model, prompt="")
    wanted = [normalise(r) for r in references]
    return {
        "exact": sum(normalise(w) == r for w, r in zip(written, wanted, strict=True)) / len(wanted),
        "lm_alone_exact": sum(normalise(alone) == r for r in wanted) / len(wanted),
        "lm_alone_caption": alone,
        "examples": [{"caption": w, "reference": r} for w, r in zip(written[:5], references[:5], strict=False)],
        "n": len(wanted),
        "data": str(data),
    }


def evaluate_cycle(
    model: Bimodal,
    vq: VQTokenizer,
    n: int = 200,
    seed: int = 0,
    guidance: float = DEFAULT_GUIDANCE,
    iterations: int = 8,
) -> dict:
    """Text -> image -> caption: generate from each held-out prompt, caption the image, and count
    captions that parse back to the prompt's scene (``cycle_exact``)."""
    if n < 1:
        raise ValueError("--n must be >= 1")
    cases = prompts(n, seed)
    images = generate_images(model, vq, [text for _, text in cases], iterations, guidance, seed)
    stated = [read(c.text) for c in caption_images(model, vq, images)]
    scenes = [scene for scene, _ in cases]
    one = [k for k, scene in enumerate(scenes) if len(scene.blocks) == 1]
    return {
        "cycle_exact": exact_rate(scenes, stated),
        "one_block_cycle_exact": exact_rate([scenes[k] for k in one], [stated[k] for k in one]),
        "guidance": guidance,
        "steps": iterations,
        "n": n,
        "seed": seed,
    }
