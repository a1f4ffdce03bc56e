"""Captioning evaluation (``gats-mm eval caption``) and the text -> image -> caption loop
(``gats-mm eval cycle``).

Held-out renders: the scenes of each evaluation set (:func:`gats_mm.world.splits.evaluation_scenes`:
one or two blocks; ``test``, new scenes of the training combinations, and ``compositional``,
scenes holding a colour x shape combination no paired training data has), rendered by the
simulator, and each set scored apart under its own key. A caption is *exact* when it parses
(``world.language.parse``) to the scene's summary: the same blocks with the same colours, shapes
and cells. Attribute F1: for colour, shape and cell, the F1 of the multiset of values the caption
states against the scene's (an unparsable caption states none), pooled over all images;
``attribute_f1`` is their mean. ``teacher_forced_shape``: at each block's shape word of a true
caption, is the true shape the likeliest of the six? The frozen LM alone decodes the same prompt
without any image: one caption for every scene, the chance level.

With ``--data`` (a folder from ``gats-mm data import``) the images are the folder's held-out
part and a caption is exact when it equals the imported caption after the tokenizer's
normalisation (case and spacing); decoding starts from ``[BOS]`` alone, as the captions were
trained, and the LM alone decodes from ``[BOS]`` too.

The loop's caption is read by the model that drew the image, so it can agree with itself where
the drawing is wrong (the more so when the model chose the drawing it reads its prompt in best).
``eval cycle`` therefore also reports ``*_drawn_and_cycle_exact``: the caption gives the prompt
back and the scene detector, which no model reads, finds exactly the prompt's scene in the
drawing.
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from gats_mm.data import load
from gats_mm.evaluate.t2i import prompts
from gats_mm.inference.captioning import caption_codes, caption_images, encode_images, lm_alone
from gats_mm.inference.text_to_image import DEFAULT_GUIDANCE, generate_images
from gats_mm.models.bimodal import Bimodal
from gats_mm.models.text import normalise
from gats_mm.models.vq import VQTokenizer
from gats_mm.world.description import Block, Scene
from gats_mm.world.detector import detect
from gats_mm.world.language import SHAPE_WORDS, article, caption, read
from gats_mm.world.scene import render
from gats_mm.world.splits import EVALUATION_SETS, evaluation_scenes

ATTRIBUTES = ("color", "shape", "cell")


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


def evaluate_caption(
    model: Bimodal,
    vq: VQTokenizer,
    n: int = 500,
    seed: int = 0,
    sets: tuple[str, ...] = EVALUATION_SETS,
    progress: bool = False,
) -> dict:
    """Caption ``n`` renders of each evaluation set in ``sets`` greedily and score them; see the
    module docstring."""
    if n < 1:
        raise ValueError("--n must be >= 1")
    alone = lm_alone(model)
    results = {}
    for which in sets:
        scenes = [scene for _, scene in evaluation_scenes(which, n, seed, max_blocks=2)]
        images = np.stack([render(scene, vq.config.image_size) for scene in scenes])
        codes = encode_images(vq, images, next(model.parameters()).device)
        stated = [read(c.text) for c in caption_codes(model, codes, progress=_label(which, "captioning", progress))]
        f1 = attribute_f1(scenes, stated)

        def subset(blocks: int, scenes=scenes, stated=stated) -> float | None:
            chosen = [(s, c) for s, c in zip(scenes, stated, strict=True) if len(s.blocks) == blocks]
            return exact_rate([s for s, _ in chosen], [c for _, c in chosen]) if chosen else None

        results[which] = {
            "one_block_exact": subset(1),
            "two_block_exact": subset(2),
            "attribute_f1": sum(f1.values()) / len(f1),
            "per_attribute_f1": f1,
            "teacher_forced_shape": teacher_forced_shape(model, codes, scenes, seed),
            "lm_alone_exact": exact_rate(scenes, [read(alone)] * n),
            "parsed": sum(s is not None for s in stated) / n,
            "n": n,
        }
    return results | {"lm_alone_caption": alone, "seed": seed}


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
    sets: tuple[str, ...] = EVALUATION_SETS,
    progress: bool = False,
    candidates: int = 1,
    reader: Bimodal | None = None,
    temperature: float = 1.0,
) -> dict:
    """Text -> image -> caption: generate from each prompt of each evaluation set in ``sets``
    (``n`` each; ``candidates`` > 1: the drawing ``reader``, by default the model, reads its
    prompt in best of that many; ``temperature``: of the codes' sampling), caption the image,
    and count captions that parse back to the prompt's scene."""
    if n < 1:
        raise ValueError("--n must be >= 1")
    results = {}
    for which in sets:
        cases = prompts(n, seed, which)
        drawing, captioning = (_label(which, what, progress) for what in ("drawing", "captioning"))
        texts = [text for _, text in cases]
        images = generate_images(
            model, vq, texts, iterations, guidance, seed, progress=drawing, candidates=candidates, reader=reader,
            temperature=temperature,
        )  # fmt: skip
        stated = [read(c.text) for c in caption_images(model, vq, images, progress=captioning)]
        scenes = [scene for scene, _ in cases]
        # A caption counts as drawn right too only where the detector reads the prompt's scene.
        both = [s if detect(image).summary() == s else None for s, image in zip(stated, images, strict=True)]
        by_size = {k: [i for i, scene in enumerate(scenes) if len(scene.blocks) == k] for k in (1, 2)}
        results[which] = {"cycle_exact": exact_rate(scenes, stated), "drawn_and_cycle_exact": exact_rate(scenes, both)}
        for name, chosen in (("one", by_size[1]), ("two", by_size[2])):
            truth = [scenes[i] for i in chosen]
            results[which][f"{name}_block_cycle_exact"] = exact_rate(truth, [stated[i] for i in chosen])
            results[which][f"{name}_block_drawn_and_cycle_exact"] = exact_rate(truth, [both[i] for i in chosen])
        results[which]["n"] = n
    settings = {
        "guidance": guidance, "steps": iterations, "candidates": candidates, "seed": seed, "temperature": temperature
    }  # fmt: skip
    return results | settings


def _label(which: str, what: str, progress: bool) -> str | None:
    """A progress bar's label (``"test: drawing"``), or None for no bar."""
    return f"{which}: {what}" if progress else None
