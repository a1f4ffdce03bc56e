"""The language model's head, loss and perplexity: a causal :class:`Transformer` over text tokens with
shared input and output embeddings (paper, Supplementary: "shared encoder-decoder embeddings")."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from gats_mm.core.transformer import Transformer


def tied_logits(model: Transformer, hidden: Tensor) -> Tensor:
    """Next-token logits from final hidden states: [B, T, D] -> [B, T, vocab], through the
    token embedding matrix."""
    return hidden @ model.tokens.weight.T


def token_pairs(mask: Tensor) -> Tensor:
    """[B, T - 1] bool: True where position t and t + 1 are both real tokens (the pairs the
    next-token loss counts), from the padding mask [B, T]."""
    return mask[:, 1:] & mask[:, :-1]


def next_token_loss(logits: Tensor, ids: Tensor, mask: Tensor, reduction: str = "mean") -> Tensor:
    """Mean cross-entropy of predicting token t + 1 from position t, over pairs of real tokens.
    logits [B, T, V] (from ``tied_logits``), ids and mask [B, T]. ``reduction="sum"`` gives the sum
    over the pairs (data-parallel training divides it by the global count of
    :func:`token_pairs`, :func:`gats_mm.train.distributed.share`)."""
    pairs = token_pairs(mask)
    return F.cross_entropy(logits[:, :-1][pairs], ids[:, 1:][pairs], reduction=reduction)


@torch.no_grad()
def perplexity(model: Transformer, ids: torch.Tensor, mask: torch.Tensor, batch_size: int = 256) -> float:
    """exp of the mean next-token cross-entropy over every real token pair of ``ids``."""
    model.eval()
    total, count = 0.0, 0
    for start in range(0, len(ids), batch_size):
        x, m = ids[start : start + batch_size], mask[start : start + batch_size]
        pairs = int(token_pairs(m).sum())
        total += next_token_loss(tied_logits(model, model(x, mask=m)), x, m).item() * pairs
        count += pairs
    model.train()
    return math.exp(total / count)
