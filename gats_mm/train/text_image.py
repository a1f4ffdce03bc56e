"""What the text-image recipes share (``train vit``, ``train bimodal``): image codes cached per
dataset, batches of (caption, masked image), the fixed validation set, and the training loop.

A batch samples images uniformly; each gets a caption drawn afresh from the grammar for the scene
it was rendered from (template and synonyms vary), a MaskGIT masking at a cosine-schedule ratio,
and a caption-drop flag. The validation set is fixed: the first ``val_images`` images of a
``val``-split dataset, one caption and one masking each, drawn from the seed, so the ViT run and
the bimodal run are scored on exactly the same masked images (the swap comparison, Figure 9).
The loop logs one JSON line per step (validation every ``log_every``) and saves the model and
the run's state atomically every ``save_every`` (:class:`gats_mm.train.run.Run`).

Under torchrun every rank draws the whole global batch (the same images, captions, maskings and
drop flags, from the same generators) and trains on its rows of it; the image codes are cached
by rank 0 first (:mod:`gats_mm.train.distributed`).
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from gats_mm.core.maskgit import mask_tokens, maskgit_loss
from gats_mm.data import describe, is_import, load
from gats_mm.evaluate.t2i import block_patches
from gats_mm.models.vit import CODEBOOK, MASK_CODE, ViT
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VQ
from gats_mm.train import distributed
from gats_mm.train.optim import optimizer_step, warmup_schedule
from gats_mm.train.run import Run
from gats_mm.world.dataset import save_array_atomic

Tokenize = Callable[[list[str]], tuple[Tensor, Tensor]]  # texts -> ids, mask [B, L]


class Batch(NamedTuple):
    """text, text_mask [B, L]; targets (codes), inputs (masked codes), masked [B, N]; drop [B]."""

    text: Tensor
    text_mask: Tensor
    targets: Tensor
    inputs: Tensor
    masked: Tensor
    drop: Tensor


def image_codes(
    data: str | Path, vq: str | Path = DEFAULT_VQ, batch_size: int = 500, progress: bool = True, part: str = "train"
) -> tuple[np.ndarray, list]:
    """VQ codes (int16 [N, grid * grid]) and descriptions (scenes, or an import's captions) of a
    dataset folder's ``part`` (:func:`gats_mm.data.load`). The codes are cached in the folder,
    keyed by the tokenizer's weights (and an import's part), so a second run does not re-encode."""
    data, vq = Path(data), Path(vq)
    images, scenes = load(data, part)
    digest = hashlib.sha256((vq / "model.safetensors").read_bytes()).hexdigest()[:16]
    cache = data / (f"codes-{digest}-{part}.npy" if is_import(data) else f"codes-{digest}.npy")
    if cache.is_file():
        codes = np.load(cache)
        if len(codes) == len(images):
            return codes, scenes
    tokenizer = VQTokenizer.from_pretrained(vq).eval()
    with torch.inference_mode():
        codes = np.concatenate(
            [
                tokenizer.encode(torch.from_numpy(images[i : i + batch_size])).flatten(1).to(torch.int16).numpy()
                for i in tqdm(
                    range(0, len(images), batch_size), desc="VQ codes", unit="batch", leave=False, disable=not progress
                )
            ]
        )
    save_array_atomic(cache, codes)
    return codes, scenes


@torch.no_grad()
def validation_loss(vit: ViT, batches: list[Batch], drop: bool) -> float:
    """Mean MaskGIT loss per masked code over the fixed validation batches, the caption kept or
    dropped from GATS."""
    vit.eval()
    total = count = 0.0
    for b in batches:
        drops = torch.full((len(b.text),), drop, device=b.text.device)
        total += maskgit_loss(vit(b.text, b.text_mask, b.inputs, drops), b.targets, b.masked).item() * int(
            b.masked.sum()
        )
        count += int(b.masked.sum())
    vit.train()
    return total / count


VALIDATION_SEED = 0  # the validation maskings of every run: with the run's seed, the shipped ViT's loss
# ranged over 0.862-0.904 across seeds 0-3 (a masking's share of masked codes is random)


def validation_batches(
    data: str | Path, vq: str | Path, n: int, seed: int, tokenize: Tokenize, batch_size: int = 64, progress: bool = True
) -> list[Batch]:
    """The first ``n`` held-out images of a dataset folder (a world build's, or an import's
    held-out part), each with one caption (through ``tokenize``, the text model's tokenizer) and
    one masking drawn from ``seed`` (none dropped)."""
    codes, scenes = image_codes(data, vq, progress=progress, part="heldout")
    n = min(n, len(codes))
    rng = np.random.default_rng([seed, 1])
    generator = torch.Generator().manual_seed(seed)
    batches = []
    for start in range(0, n, batch_size):
        stop = min(n, start + batch_size)
        text, text_mask = tokenize([describe(scenes[i], rng) for i in range(start, stop)])
        targets = torch.from_numpy(codes[start:stop]).long()
        inputs, masked = mask_tokens(targets, MASK_CODE, generator)
        batches.append(Batch(text, text_mask, targets, inputs, masked, torch.zeros(len(text), dtype=torch.bool)))
    return batches


def block_codes(data: str | Path, codes: np.ndarray, n: int = 4000) -> Tensor:
    """[CODEBOOK] bool: the codes that show block pixels in most of the patches they encode, over
    the first ``n`` renders of dataset folder ``data`` and their codes [N, grid * grid]
    (:func:`image_codes`, which a recipe has already run; :func:`gats_mm.evaluate.t2i.block_patches`).
    A block covers about 10 of an image's 256 codes; the rest show the table."""
    images, _ = load(data)
    images, codes = images[:n], codes[:n].astype(np.int64)
    on_block = block_patches(images, int(codes.shape[1] ** 0.5))
    shown = np.bincount(codes.ravel(), weights=on_block.ravel(), minlength=CODEBOOK)
    used = np.bincount(codes.ravel(), minlength=CODEBOOK)
    return torch.from_numpy(shown > used / 2)


def code_weights(data: str | Path, codes: np.ndarray, block_weight: float, device: torch.device) -> Tensor | None:
    """[CODEBOOK] weights of the MaskGIT loss (:func:`gats_mm.core.maskgit.maskgit_loss`):
    ``block_weight`` at the codes of blocks (:func:`block_codes` of ``data`` and its codes), 1 at
    the table's; None when ``block_weight`` is 1 (the plain loss). A ``ValueError`` below 1."""
    if block_weight < 1:
        raise ValueError("the block codes' weight must be >= 1")
    if block_weight == 1:
        return None
    weight = torch.ones(CODEBOOK, device=device)
    weight[block_codes(data, codes).to(device)] = block_weight
    return weight


def prepare(
    data: str | Path,
    val_data: str | Path,
    vq: str | Path,
    val_images: int,
    seed: int,
    progress: bool,
    tokenize: Tokenize,
) -> tuple[tuple[np.ndarray, list], list[Batch], np.random.Generator]:
    """What a recipe needs before it builds its model: the process group under torchrun, the
    training codes and scenes, the fixed validation batches (on the rank's device; their captions
    and maskings drawn from :data:`VALIDATION_SEED` whatever the run's ``seed``, so that every
    run's validation losses are on one scale), and its random streams seeded (torch's global
    one, and the returned numpy generator that draws the batches)."""
    device = distributed.init()
    with distributed.main_first():  # rank 0 writes the codes' caches, the others read them
        codes, scenes = image_codes(data, vq, progress=progress)
        val = validation_batches(val_data, vq, val_images, VALIDATION_SEED, tokenize, progress=progress)
    val = [Batch(*(t.to(device) for t in b)) for b in val]
    torch.manual_seed(seed)
    return (codes, scenes), val, np.random.default_rng(seed)


def sample(
    codes: np.ndarray,
    scenes: list,
    rng: np.random.Generator,
    batch_size: int,
    tokenize: Tokenize,
    caption_drop: float,
) -> Batch:
    """A training batch: images drawn by ``rng``, each with a fresh caption (an import's own caption), masking (torch's
    global generator) and a caption-drop flag with probability ``caption_drop``."""
    index = rng.integers(len(codes), size=batch_size)
    text, text_mask = tokenize([describe(scenes[i], rng) for i in index])
    targets = torch.from_numpy(codes[index]).long()
    inputs, masked = mask_tokens(targets, MASK_CODE)
    return Batch(text, text_mask, targets, inputs, masked, torch.rand(batch_size) < caption_drop)


def fit(
    model: ViT,
    out: str | Path,
    losses: Callable[[Batch], dict[str, Tensor]],
    validate: Callable[[], dict[str, float]],
    data: tuple[np.ndarray, list],
    rng: np.random.Generator,
    steps: int,
    batch_size: int,
    lr: float,
    warmup: int,
    caption_drop: float,
    log: str | Path,
    log_every: int,
    save_every: int,
    progress: bool,
    resume: bool = False,
    schedule: str = "cosine",
) -> ViT:
    """Adam on ``model``'s trainable parameters, warm-up then ``schedule`` (cosine decay, or
    constant: :func:`warmup_schedule`), minimising
    ``losses(batch)["loss"]``; one JSON line per step with each loss, the gradient norm, the
    learning rate and throughput, and every ``log_every`` steps ``validate()``'s figures. Saves ``model`` to
    ``out`` (and the run's state, :class:`Run`) every ``save_every`` steps and at the end;
    ``resume`` continues from the last saved state. Under torchrun each rank takes its rows of
    every batch, and ``losses`` runs as one DDP forward (:func:`distributed.wrap`)."""
    if steps < 1 or batch_size < 1:
        raise ValueError("--steps and --batch-size must be >= 1")
    if not 0 <= caption_drop <= 1:
        raise ValueError(f"the caption drop probability must lie in [0, 1], got {caption_drop}")
    device, rows = distributed.device(), distributed.rows(batch_size)
    model.to(device)
    trained = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trained, lr=lr)
    rates = warmup_schedule(optimizer, warmup, steps, schedule)
    save = functools.partial(model.save_pretrained, out)
    run = Run(steps, model, optimizer, rates, rng, log, save, resume, save_every, progress=progress)
    # A rank whose captions are all dropped from GATS leaves the text projections without a gradient.
    objective = distributed.wrap(model, losses, unused=True)
    for step in run:
        batch = sample(*data, rng, batch_size, model.tokenize, caption_drop)
        parts = objective(Batch(*(t[rows].to(device) for t in batch)))
        norm = optimizer_step(parts["loss"], optimizer, rates, step)
        validation = validate if step % log_every == 0 or step == steps else None
        run.record(step, {name: value.item() for name, value in parts.items()}, norm, batch_size, validation)
        run.end_of(step)
    return model.eval()
