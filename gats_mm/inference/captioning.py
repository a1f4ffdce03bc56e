"""Image to text: pixels -> VQ codes -> a caption decoded by the bimodal model (section 5.1).

The image enters as one step; the prompt ("An image of") follows; the caption is decoded one
token per step through a session with KV caches (:meth:`Bimodal.caption`). What ``gats-mm
caption``, ``gats-mm eval caption`` and the demo share.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from gats_mm.models.bimodal import Bimodal
from gats_mm.models.language_model import tied_logits
from gats_mm.models.text import BOS_ID, EOS_ID, decode, encode, load_tokenizer
from gats_mm.models.vq import VQTokenizer
from gats_mm.world.language import read

PROMPT = "An image of"
MAX_CAPTION_TOKENS = 1024  # the most new tokens `gats-mm caption --max-tokens` asks for


@dataclass(frozen=True)
class CaptionResult:
    """A caption: its text (prompt included), its tokens and their log-probabilities, and
    whether the world's grammar parses the text (``world.language.read``): a caption that does
    not parse is one the model was unsure of, not a description to trust."""

    text: str
    tokens: list[str]
    log_probs: list[float]
    parses: bool


def prompt_ids(prompt: str = PROMPT) -> list[int]:
    """[BOS] and the prompt's tokens (no [EOS]: the caption continues it)."""
    return [BOS_ID, *encode(load_tokenizer(), prompt, add_special=False)]


@torch.inference_mode()
def encode_images(vq: VQTokenizer, images: np.ndarray, device: torch.device, batch_size: int = 100) -> torch.Tensor:
    """VQ codes [B, N] on ``device`` of uint8 images [B, H, W, 3] (the tokenizer's size)."""
    return torch.cat(
        [
            vq.encode(torch.from_numpy(images[start : start + batch_size]).to(device)).flatten(1)
            for start in range(0, len(images), batch_size)
        ]
    )


@torch.inference_mode()
def caption_codes(
    model: Bimodal,
    codes: torch.Tensor,
    prompt: str = PROMPT,
    max_tokens: int = 64,
    temperature: float = 0.0,
    top_k: int | None = None,
    seed: int = 0,
    batch_size: int = 100,
    progress: str | None = None,
) -> list[CaptionResult]:
    """Captions of images given as VQ codes [B, N] (on the model's device); greedy by default.
    ``progress``: a progress bar over the images, labelled so (on stderr)."""
    generator = torch.Generator(device=codes.device).manual_seed(seed)
    tokenizer = load_tokenizer()
    results = []
    for start in tqdm(range(0, len(codes), batch_size), desc=progress, unit="batch", disable=progress is None):
        batch = codes[start : start + batch_size]
        for c in model.caption(batch, prompt_ids(prompt), max_tokens, temperature, top_k, generator):
            words = [tokenizer.id_to_token(i) for i in c.ids]
            text = f"{prompt} {decode(tokenizer, c.ids)}".strip()
            results.append(CaptionResult(text, words, c.log_probs, read(text) is not None))
    return results


def caption_images(model: Bimodal, vq: VQTokenizer, images: np.ndarray, **options) -> list[CaptionResult]:
    """Captions of uint8 images [B, H, W, 3] (the VQ tokenizer's size): :func:`caption_codes`
    (whose keyword ``options`` it takes) of their codes."""
    return caption_codes(model, encode_images(vq, images, next(model.parameters()).device), **options)


@torch.inference_mode()
def lm_alone(model: Bimodal, prompt: str = PROMPT, max_tokens: int = 64) -> str:
    """The frozen LM's own greedy continuation of the prompt, with no image and no GATS: the
    baseline a captioner must beat (it writes the same caption for every image)."""
    ids = torch.tensor([prompt_ids(prompt)], device=next(model.parameters()).device)
    new = []
    for _ in range(max_tokens):
        token = int(tied_logits(model.lm, model.lm(ids))[0, -1].argmax())
        if token == EOS_ID:
            break
        new.append(token)
        ids = torch.cat([ids, ids.new_tensor([[token]])], dim=1)
    return f"{prompt} {decode(load_tokenizer(), new)}".strip()
