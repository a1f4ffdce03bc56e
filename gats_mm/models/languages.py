"""The frozen language model that reads a caption or an instruction: ours or MiniLM.

``"lm"``: our causal LM (:mod:`gats_mm.models.text`'s BPE), one step per token, so each token sees only
the ones before it, as the LM was trained. ``"minilm"``: all-MiniLM-L6-v2 (bidirectional, from
its wheel, wrapped by :func:`gats_mm.models.hf.wrap`), the whole text at one step, so every token sees
the whole sentence, as MiniLM was trained. A model that reads text (the ViT, the agent) records
which in its checkpoint as ``"language"``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from gats_mm.models.text import load_tokenizer, tokenize

LANGUAGES = ("lm", "minilm")


def check(language: str) -> str:
    """``language`` if it is one of :data:`LANGUAGES`, else a ``ValueError`` naming them."""
    if language not in LANGUAGES:
        raise ValueError(f"the language model is one of {LANGUAGES}, got {language!r}")
    return language


def minilm_component() -> nn.Module:
    """MiniLM (all-MiniLM-L6-v2, from its wheel) as a frozen GATS component."""
    from gats_mm.models.hf import minilm, wrap

    return wrap(minilm()[0])


def tokenizer(language: str) -> Callable[[Sequence[str]], tuple[Tensor, Tensor]]:
    """The tokenizer of ``language``'s model: texts -> ids [B, L] and mask [B, L]."""
    if check(language) == "lm":
        bpe = load_tokenizer()
        return lambda texts: tokenize(texts, bpe)
    from gats_mm.models.hf import MiniLMTokenizer, minilm_path

    return MiniLMTokenizer(minilm_path() / "tokenizer.json")


class ReadsText:
    """For a model whose ``text`` stream is read by the language model ``self.language`` names:
    its tokenizer and the steps of a text."""

    language: str
    _tokenizer = None

    def tokenize(self, texts: Sequence[str]) -> tuple[Tensor, Tensor]:
        """Texts -> ids [B, L] and mask [B, L] in the language model's own tokenizer."""
        if self._tokenizer is None:
            self._tokenizer = tokenizer(self.language)
        return self._tokenizer(texts)

    def text_steps(self, length: int, device: torch.device | str) -> Tensor:
        """Steps [L] of a text of ``length`` tokens: one per token for the causal LM, all 0 for
        the bidirectional encoder."""
        if self.language == "lm":
            return torch.arange(length, device=device)
        return torch.zeros(length, dtype=torch.long, device=device)
