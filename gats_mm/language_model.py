"""The language model's head and loss: a causal :class:`Transformer` over text tokens with
shared input and output embeddings (paper, Supplementary: "shared encoder-decoder embeddings")."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

from gats_mm.transformer import Transformer


def tied_logits(model: Transformer, hidden: Tensor) -> Tensor:
    """Next-token logits from final hidden states: [B, T, D] -> [B, T, vocab], through the
    token embedding matrix."""
    return hidden @ model.tokens.weight.T


def next_token_loss(logits: Tensor, ids: Tensor, mask: Tensor) -> Tensor:
    """Mean cross-entropy of predicting token t + 1 from position t, over pairs of real tokens.
    logits [B, T, V] (from ``tied_logits``), ids and mask [B, T]."""
    pairs = mask[:, 1:] & mask[:, :-1]
    return F.cross_entropy(logits[:, :-1][pairs], ids[:, 1:][pairs])
