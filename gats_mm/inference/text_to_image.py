"""Text to image: prompts -> MaskGIT codes (through GATS) -> pixels (through the VQ decoder).

What ``gats-mm generate``, ``gats-mm eval t2i`` and the demo share: checking and tokenizing
prompts, seeded generation in batches, choosing among candidates, and tiling samples into one
picture.

Choosing among candidates: a bimodal model reads as well as it draws (section 5.1, pass (b)), so
each prompt can be drawn ``candidates`` times and the drawing kept whose pixels, encoded again as
the caption reader sees them, make the prompt itself the likeliest caption. The reranking of
DALL-E's and Parti's samples by a separate image-text model, here by the model's own reader.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from gats_mm.models.bimodal import Bimodal
from gats_mm.models.vit import MASK_CODE, TEXT, ViT
from gats_mm.models.vq import VQTokenizer

DEFAULT_GUIDANCE = 1.0  # picked by the sweep in docs/text_to_image.md
MAX_PROMPT_CHARACTERS = 1000
MAX_ITERATIONS = 32
MAX_GUIDANCE = 20.0
MAX_CANDIDATES = 16
DEFAULT_CANDIDATES = 4  # drawings per prompt the model chooses among, picked in docs/shapes.md
MAX_TEMPERATURE = 10.0
DEFAULT_TEMPERATURE = 0.3  # the codes' sampling temperature where a user draws, picked in docs/shapes.md


def check_generation(iterations: int, guidance: float, candidates: int = 1, temperature: float = 1.0) -> None:
    """A ``ValueError`` naming the setting unless ``iterations`` is a whole number in
    1..``MAX_ITERATIONS``, ``guidance`` lies in 0..``MAX_GUIDANCE``, ``candidates`` is a whole
    number in 1..``MAX_CANDIDATES`` and ``temperature`` lies in 0..``MAX_TEMPERATURE``."""
    if int(iterations) != iterations or not 1 <= iterations <= MAX_ITERATIONS:
        raise ValueError(f"iterations must be a whole number in 1..{MAX_ITERATIONS}")
    if not 0.0 <= guidance <= MAX_GUIDANCE:
        raise ValueError(f"guidance must lie in 0..{MAX_GUIDANCE:g}")
    if int(candidates) != candidates or not 1 <= candidates <= MAX_CANDIDATES:
        raise ValueError(f"candidates must be a whole number in 1..{MAX_CANDIDATES}")
    if not 0.0 <= temperature <= MAX_TEMPERATURE:
        raise ValueError(f"temperature must lie in 0..{MAX_TEMPERATURE:g}")


def encode_prompts(model: ViT, prompts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """Check and tokenize prompts: ids and mask [B, L]. An empty prompt, or one longer than the
    GATS text context (what the image can attend to), is a ``ValueError`` saying so."""
    context = model.gats.modalities[TEXT].context
    for prompt in prompts:
        if not prompt.strip():
            raise ValueError("the prompt is empty; describe the image, e.g. 'An image of a red cube in the center.'")
        if len(prompt) > MAX_PROMPT_CHARACTERS:
            raise ValueError(f"the prompt is {len(prompt)} characters; at most {MAX_PROMPT_CHARACTERS} are accepted")
    ids, mask = model.tokenize(prompts)
    longest = int(mask.sum(1).max())
    if longest > context:
        raise ValueError(f"the prompt is {longest} tokens; this model reads at most {context}")
    return ids, mask


def generate_images(
    model: ViT,
    vq: VQTokenizer,
    prompts: Sequence[str],
    iterations: int = 8,
    guidance: float = DEFAULT_GUIDANCE,
    seed: int = 0,
    unconditional: bool = False,
    batch_size: int = 50,
    on_iteration: Callable[[np.ndarray], None] | None = None,
    progress: str | None = None,
    candidates: int = 1,
    reader: Bimodal | None = None,
    temperature: float = 1.0,
) -> np.ndarray:
    """One image per prompt: uint8 [B, H, W, 3]. The same seed and prompts give the same images.
    ``on_iteration`` (single batch of ``batch_size`` rows only) gets the partly decoded images
    after each iteration, masked codes drawn as the decoder renders code 0. ``progress``: a
    progress bar over the drawings, labelled so (on stderr). ``temperature``: of the codes'
    sampling (1, the library's default, samples the model's own distribution; 0 takes the likeliest
    code; ``DEFAULT_TEMPERATURE`` is where a user draws). ``candidates`` > 1: each prompt is
    drawn that many times (rows in a row, so ``on_iteration`` sees [B * candidates, H, W, 3]) and
    the drawing :func:`choose` prefers is kept, read by ``reader`` (default: ``model``, which must
    then be a :class:`Bimodal`), which must read the codes of ``vq``."""
    if candidates > 1:
        reader = model if reader is None else reader
        if not isinstance(reader, Bimodal):
            raise ValueError(f"choosing among candidates needs a bimodal model to read them; got a {reader.kind} one")
        drawn = generate_images(model, vq, [p for p in prompts for _ in range(candidates)], iterations, guidance,
                                seed, unconditional, batch_size, on_iteration, progress,
                                temperature=temperature)  # fmt: skip
        return choose(reader, vq, prompts, drawn.reshape(len(prompts), candidates, *drawn.shape[1:]))[0]
    device = next(model.parameters()).device
    generator = torch.Generator(device=device).manual_seed(seed)
    if on_iteration is not None and len(prompts) > batch_size:
        raise ValueError("on_iteration needs all prompts in one batch")
    images = []
    bar = tqdm(total=len(prompts), desc=progress, unit="image", disable=progress is None)
    for start in range(0, len(prompts), batch_size):
        ids, mask = encode_prompts(model, prompts[start : start + batch_size])

        def show(codes: torch.Tensor) -> None:
            on_iteration(decode_codes(vq, codes.masked_fill(codes == MASK_CODE, 0)))

        codes = model.generate(
            ids.to(device),
            mask.to(device),
            iterations=iterations,
            guidance=guidance,
            generator=generator,
            unconditional=unconditional,
            on_iteration=show if on_iteration is not None else None,
            temperature=temperature,
        )
        images.append(decode_codes(vq, codes))
        bar.update(len(codes))
    bar.close()
    return np.concatenate(images)


@torch.inference_mode()
def choose(
    reader: Bimodal, vq: VQTokenizer, prompts: Sequence[str], drawings: np.ndarray, batch_size: int = 100
) -> tuple[np.ndarray, torch.Tensor]:
    """The candidate drawing of each prompt whose pixels make the prompt the likeliest caption.

    drawings: uint8 [B, K, H, W, 3], K candidates of each of the B prompts. Each is encoded again
    by ``vq`` (as a caption reader sees a picture) and scored by
    :meth:`Bimodal.caption_log_likelihood` of its own prompt. Returns (the chosen drawings uint8
    [B, H, W, 3], the scores [B, K]); ties go to the first candidate."""
    device = next(reader.parameters()).device
    b, k = drawings.shape[:2]
    flat = drawings.reshape(b * k, *drawings.shape[2:])
    ids, mask = reader.tokenize([p for p in prompts for _ in range(k)])
    scores = []
    for start in range(0, b * k, batch_size):
        stop = start + batch_size
        codes = vq.encode(torch.from_numpy(flat[start:stop]).to(device)).flatten(1)
        scores.append(reader.caption_log_likelihood(codes, ids[start:stop].to(device), mask[start:stop].to(device)))
    scores = torch.cat(scores).view(b, k).cpu()
    return drawings[np.arange(b), scores.argmax(1).numpy()], scores


@torch.inference_mode()
def decode_codes(vq: VQTokenizer, codes: torch.Tensor) -> np.ndarray:
    """Codes [B, grid * grid] -> uint8 images [B, H, W, 3]."""
    grid = vq.config.grid
    pixels = vq.decode(codes.view(-1, grid, grid).to(next(vq.parameters()).device))
    return VQTokenizer.to_uint8(pixels).cpu().numpy()


def tile(images: np.ndarray, scale: int = 1) -> np.ndarray:
    """uint8 [N, H, W, 3] -> one picture, ceil(sqrt(N)) columns, 2-pixel white gutters, each
    image enlarged ``scale`` times (nearest neighbour)."""
    images = images.repeat(scale, axis=1).repeat(scale, axis=2)
    n, h, w, _ = images.shape
    columns = math.ceil(math.sqrt(n))
    rows = math.ceil(n / columns)
    gutter = 2 if n > 1 else 0
    out = np.full((rows * h + (rows - 1) * gutter, columns * w + (columns - 1) * gutter, 3), 255, np.uint8)
    for i, image in enumerate(images):
        r, c = divmod(i, columns)
        out[r * (h + gutter) : r * (h + gutter) + h, c * (w + gutter) : c * (w + gutter) + w] = image
    return out
