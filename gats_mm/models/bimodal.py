"""The bimodal model (paper sections 5.1, 5.3): the frozen LM and the frozen pretrained vision
model joined by one new, larger GATS that steers both, trained in two passes per batch.

- Pass (a), text to image: the caption (steps 0..L-1), then the masked image (step L); MaskGIT
  loss. This is :meth:`ViT.forward`.
- Pass (b), image to text: the unmasked image (step 0), then the caption (steps 1..L); the LM's
  next-token loss on the caption, through its tied head.

Both passes run through the same GATS parameters. The GATS swap (section 5.3): the ViT's GATS is
discarded; :func:`swap` builds a bimodal model from a ViT's vision model and LM (our LM, when the
ViT read its captions with MiniLM) and a fresh GATS.
Captioning decodes through a :class:`Session`: the image step once, then the prompt, then one
token per step against the KV caches, through a :class:`gats_mm.core.decoding.Decoder` of the session.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from gats_mm.core.checkpoint import CheckpointError, read_config
from gats_mm.core.decoding import Decoder
from gats_mm.core.transformer import Transformer
from gats_mm.models.language_model import tied_logits, token_pairs
from gats_mm.models.text import BOS_ID, EOS_ID
from gats_mm.models.vit import IMAGE, TEXT, ViT, vit_gats


def bimodal_gats(text_width: int, image_width: int, depth: int = 2, width: int = 128, heads: int = 16, **kwargs):
    """The bimodal GATS: both streams steered; by default twice the ViT's GATS width and four
    times its heads (the paper's tables go from 512 wide, 8 heads to 2048, 16 for the bimodal
    model; with 16 heads of 8 rather than 8 of 16 the shipped recipe reaches the ViT's MaskGIT
    loss sooner and draws two-block prompts better, ``docs/swap.md``).
    ``image_grid`` (in ``kwargs``): see :func:`gats_mm.models.vit.vit_gats`."""
    return vit_gats(text_width, image_width, depth=depth, width=width, heads=heads, steer_text=True, **kwargs)


def swap(vit: ViT, lm: Transformer | None = None, lm_path: str | Path | None = None, **gats_kwargs) -> Bimodal:
    """Section 5.3: keep the ViT's LM and vision model (both frozen), discard its GATS and build a
    new one from scratch (:func:`bimodal_gats` arguments), its image recency embedding started at
    the vision model's patch grid. ``lm`` (loaded from ``lm_path``)
    replaces the ViT's language model: a ViT that read its captions with MiniLM, which cannot
    write one, hands on only its vision model, and the bimodal model needs our causal LM."""
    if lm is None:
        if vit.language != "lm":
            raise ValueError(f"this ViT read its captions with {vit.language}, which cannot caption; give the LM")
        lm, lm_path = vit.lm, vit.lm_path
    grid = vit.vision.config["patch_grid"]
    gats = bimodal_gats(lm.width, vit.vision.width, image_tokens=vit.image_tokens, image_grid=grid, **gats_kwargs)
    return Bimodal(lm, vit.vision, gats, lm_path=lm_path)


@dataclass(frozen=True)
class Caption:
    """Decoded caption tokens of one image: ids (without [BOS] / [EOS]) and the log-probability
    of each under the model's distribution (before temperature and top-k)."""

    ids: list[int]
    log_probs: list[float]


class Bimodal(ViT):
    """Frozen LM + frozen vision model + one GATS over both, steering both (section 5.1)."""

    kind = "bimodal"
    frozen = (TEXT, IMAGE)

    def caption_logits(self, image: Tensor, text: Tensor, text_mask: Tensor) -> Tensor:
        """Pass (b), image then caption: image [B, N] codes (unmasked), text and text_mask [B, L]
        ([BOS] caption [EOS]). Returns next-token logits [B, L, vocab] at every caption position."""
        return tied_logits(self.lm, self._caption_hidden(image, text, text_mask))

    @torch.inference_mode()
    def caption_log_likelihood(self, image: Tensor, text: Tensor, text_mask: Tensor) -> Tensor:
        """log p(caption | image) under pass (b): image [B, N] codes, text and text_mask [B, L]
        ([BOS] caption [EOS]). Returns [B], the log-probabilities of every real token after
        [BOS] summed, [EOS] included (a caption that should go on past it is unlikely)."""
        log_probs = self.caption_logits(image, text, text_mask).float().log_softmax(-1)
        token = log_probs[:, :-1].gather(-1, text[:, 1:, None])[..., 0]
        return (token * token_pairs(text_mask)).sum(1)

    @torch.inference_mode()
    def caption(
        self,
        image: Tensor,
        prompt: list[int],
        max_tokens: int = 64,
        temperature: float = 0.0,
        top_k: int | None = None,
        generator: torch.Generator | None = None,
        cache: bool = True,
    ) -> list[Caption]:
        """Caption images [B, N] (codes): feed the image as one step, then ``prompt`` ([BOS] and
        the prompt's tokens, e.g. "An image of"), then decode one token per step until [EOS] or
        ``max_tokens`` new tokens. ``temperature`` 0 is greedy; ``top_k`` keeps the k likeliest.
        ``cache=False`` re-runs the whole sequence at every token (the reference the cached
        decoder must equal)."""
        if not prompt or prompt[0] != BOS_ID:
            raise ValueError("the caption prompt must start with [BOS]")
        if max_tokens < 1 or temperature < 0 or (top_k is not None and top_k < 1):
            raise ValueError("max_tokens must be >= 1, temperature >= 0 and top_k >= 1")
        b, device = image.shape[0], image.device
        ids = torch.tensor(prompt, device=device).repeat(b, 1)
        if cache:
            session = self.model.session(b, outputs=(TEXT,))
            session.step({IMAGE: image}, step=0)
            hidden = session.step({TEXT: ids}, steps={TEXT: torch.arange(1, ids.shape[1] + 1, device=device)})[TEXT]
            decoder = Decoder(session, TEXT, max(max_tokens - 1, 1))
        new, log_probs = [], []
        done = torch.zeros(b, dtype=torch.bool, device=device)
        for i in range(max_tokens):
            if not cache:
                hidden = self._caption_hidden(image, ids)
            logits = tied_logits(self.lm, hidden[:, -1]).float()
            token = _pick(logits, temperature, top_k, generator)
            new.append(token.masked_fill(done, EOS_ID))
            log_probs.append(logits.log_softmax(-1).gather(1, token[:, None])[:, 0])
            done |= token == EOS_ID
            if bool(done.all()) or i == max_tokens - 1:
                break
            if cache:
                hidden = decoder.step(token[:, None])
            else:
                ids = torch.cat([ids, token[:, None]], dim=1)
        tokens, scores = torch.stack(new, 1).tolist(), torch.stack(log_probs, 1).tolist()
        out = []
        for row, row_scores in zip(tokens, scores, strict=True):
            end = row.index(EOS_ID) if EOS_ID in row else len(row)
            out.append(Caption(row[:end], row_scores[:end]))
        return out

    def _caption_hidden(self, image: Tensor, ids: Tensor, mask: Tensor | None = None) -> Tensor:
        """Final caption hidden states [B, L, D] of image [B, N] (step 0), then ids [B, L]
        (steps 1..L); the vision model stops at the last GATS layer that reads it."""
        steps = {
            IMAGE: torch.zeros(image.shape[1], dtype=torch.long, device=image.device),
            TEXT: torch.arange(1, ids.shape[1] + 1, device=ids.device),
        }
        mask = {TEXT: mask} if mask is not None else None
        return self.model({TEXT: ids, IMAGE: image}, steps=steps, mask=mask, outputs=(TEXT,))[TEXT]


def load_model(directory: str | Path) -> ViT:
    """The text-image model saved in ``directory``: a :class:`Bimodal` or a :class:`ViT`,
    whichever its ``config.json`` says."""
    kind = read_config(directory).get("kind")
    for cls in (Bimodal, ViT):
        if kind == cls.kind:
            return cls.from_pretrained(directory)
    raise CheckpointError(f"{directory}: not a text-image model checkpoint (kind {kind!r}; expected vit or bimodal)")


def _pick(logits: Tensor, temperature: float, top_k: int | None, generator: torch.Generator | None) -> Tensor:
    """Next tokens [B] from logits [B, V]: argmax at temperature 0, else a sample."""
    if temperature == 0:
        return logits.argmax(-1)
    if top_k is not None:
        kth = logits.topk(min(top_k, logits.shape[-1]), dim=-1).values[:, -1:]
        logits = logits.masked_fill(logits < kth, float("-inf"))
    return torch.multinomial((logits / temperature).softmax(-1), 1, generator=generator)[:, 0]
