"""What the frozen language model's states say about a caption's words (``gats-mm eval lm``).

GATS reads the LM's residual stream at the layers it is placed after (section 2.2), so a word the
image must follow has to stand out there. On one-block captions of the ``val`` split, changing
one word only (the same template and synonyms), per layer (0: the token embeddings, k: after
block k):

- ``shape_word_cosine`` / ``colour_word_cosine``: the mean cosine between the states at the word
  when its shape (or colour) word is changed and when it is not: near 1, the word hardly moves
  the state;
- ``shape_at_word`` / ``shape_at_end`` / ``colour_at_end``: held-out accuracy of a linear probe
  (:func:`probe_accuracy`: a penalised ridge classifier on standardised states, fit on two thirds
  of the captions, scored on the rest) of the block's shape at the shape word, and of its shape
  and colour at the caption's last token ([EOS], the newest token an image query gathers).
  Chance is 1 / 6.

:func:`evaluate_lm` adds the held-out perplexities (:func:`gats_mm.models.language_model.perplexity`).
"""

from __future__ import annotations

import re

import numpy as np
import torch
from torch import Tensor

from gats_mm.core.streams import StreamLayout
from gats_mm.core.transformer import Transformer
from gats_mm.models.language_model import perplexity
from gats_mm.models.text import tokenize
from gats_mm.world.description import COLORS, SHAPES
from gats_mm.world.language import SHAPE_WORDS, article, caption
from gats_mm.world.splits import split_scene


@torch.no_grad()
def layer_states(lm: Transformer, ids: Tensor, mask: Tensor) -> list[Tensor]:
    """The residual stream of a text, one step per token: [depth + 1] of [B, T, D] (0: the token
    embeddings; k: after block k, where a GATS layer placed after block k gathers it)."""
    layout = StreamLayout.build(ids.shape[0], ids.shape[1], None, mask, device=ids.device)
    x = lm.embed(ids, layout)
    context = lm.attention_context(layout, layout)
    states = [x]
    for block in lm.blocks:
        x, _ = block(x, context)
        states.append(x)
    return states


def probe_accuracy(features: Tensor, labels: Tensor, ridge: float = 0.1) -> float:
    """Held-out accuracy of a ridge classifier: features [N, D] (standardised on the fit part),
    fit on the first two thirds, scored on the rest. The penalty is ``ridge`` times the number of
    fitted rows, so the probe reads what stands out in the states, not any direction however
    faint (with no penalty, every layer after the first reads both attributes perfectly at the
    caption's end: the information is there, along directions of little variance)."""
    cut = 2 * len(features) // 3
    ridge = ridge * cut
    mean, std = features[:cut].mean(0), features[:cut].std(0) + 1e-6
    x = torch.cat([(features - mean) / std, torch.ones(len(features), 1)], 1).double()
    y = torch.nn.functional.one_hot(labels, int(labels.max()) + 1).double()
    gram = x[:cut].T @ x[:cut] + ridge * torch.eye(x.shape[1], dtype=x.dtype)
    weights = torch.linalg.solve(gram, x[:cut].T @ y[:cut])
    return float(((x[cut:] @ weights).argmax(1) == labels[cut:]).double().mean())


def _changed_at(a: Tensor, b: Tensor) -> int:
    """The last position where two equally long id rows differ (the changed word; a changed
    colour may change its article too, which comes before it)."""
    where = torch.nonzero(a != b).flatten() if a.shape == b.shape else []
    if len(where) == 0:
        raise ValueError("the changed caption must differ from the original in place, token for token")
    return int(where[-1])


@torch.no_grad()
def attribute_probes(lm: Transformer, n: int = 1200, seed: int = 0) -> dict[str, list[float]]:
    """The figures of the module docstring, each a list over layers 0..depth, on ``n`` one-block
    captions of ``split_scene("val", seed, i, max_blocks=1)``."""
    if n < 12:
        raise ValueError("the probes need at least 12 captions")
    lm = lm.eval()
    scenes = [split_scene("val", seed, i, max_blocks=1) for i in range(n)]
    texts = [caption(scene, np.random.default_rng([seed, 5, i])) for i, scene in enumerate(scenes)]

    def changed(attribute: str) -> list[str]:
        """Each caption with its block's shape (or colour) word alone replaced by the next one's."""
        out = []
        for scene, text in zip(scenes, texts, strict=True):
            block = scene.blocks[0]
            values = list(SHAPES) if attribute == "shape" else list(COLORS)
            value = values[(values.index(getattr(block, attribute)) + 1) % len(values)]
            phrase = re.search(
                rf"\b{article(block.color)} {block.color} ({'|'.join(SHAPE_WORDS[block.shape])})\b", text
            )
            if attribute == "shape":
                new = f"{article(block.color)} {block.color} {SHAPE_WORDS[value][0]}"
            else:
                new = f"{article(value)} {value} {phrase.group(1)}"
            out.append(text[: phrase.start()] + new + text[phrase.end() :])
        return out

    device = next(lm.parameters()).device
    ids, mask = (t.to(device) for t in tokenize(texts))
    states = layer_states(lm, ids, mask)
    rows = torch.arange(n, device=device)
    last = mask.sum(1) - 1
    shapes = torch.tensor([list(SHAPES).index(s.blocks[0].shape) for s in scenes])
    colours = torch.tensor([list(COLORS).index(s.blocks[0].color) for s in scenes])
    figures: dict[str, list[float]] = {}
    for name, attribute in (("shape", "shape"), ("colour", "color")):
        other_ids, other_mask = (t.to(device) for t in tokenize(changed(attribute)))
        if not torch.equal(other_mask, mask):
            raise ValueError(f"changing the {name} word changed a caption's length in tokens")
        at = torch.tensor([_changed_at(a, b) for a, b in zip(ids, other_ids, strict=True)], device=device)
        other = layer_states(lm, other_ids, other_mask)
        figures[f"{name}_word_cosine"] = [
            float(torch.cosine_similarity(s[rows, at], o[rows, at], dim=-1).mean())
            for s, o in zip(states, other, strict=True)
        ]
        if name == "shape":
            figures["shape_at_word"] = [probe_accuracy(s[rows, at].cpu(), shapes) for s in states]
    figures["shape_at_end"] = [probe_accuracy(s[rows, last].cpu(), shapes) for s in states]
    figures["colour_at_end"] = [probe_accuracy(s[rows, last].cpu(), colours) for s in states]
    return figures


def evaluate_lm(lm: Transformer, n: int = 2000, seed: int = 0, probes: int = 1200) -> dict:
    """``gats-mm eval lm``: perplexity per token on ``n`` texts of the ``val`` split (other scenes
    and wordings) and of the ``test`` split (also naming the held-out combinations), and the
    :func:`attribute_probes` on ``probes`` captions."""
    from gats_mm.world.language import corpus

    if n < 1:
        raise ValueError("--n must be >= 1")
    device = next(lm.parameters()).device
    figures = {}
    for split in ("val", "test"):
        ids, mask = (t.to(device) for t in tokenize(corpus(n, seed, split=split)))
        figures[f"{split}_perplexity"] = perplexity(lm, ids, mask)
    return figures | {"probes": attribute_probes(lm, probes, seed), "n": n, "seed": seed}
