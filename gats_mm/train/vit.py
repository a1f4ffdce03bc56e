"""Recipe: pretrain the ViT through GATS against the frozen LM (``gats-mm train vit``, section 5.2).

One pass per batch: the caption (one step per token) then the image's VQ codes (one step), masked
at a cosine-schedule ratio; the MaskGIT loss is the cross-entropy on masked codes only. The vision
model and the GATS are trained from scratch; the LM is frozen. The caption is dropped from GATS
with probability ``caption_drop`` per sample, which trains the unconditional model that
classifier-free guidance needs (section 3.1). Captions are drawn afresh from the grammar each time
an image is sampled (template and synonyms vary), from the scene the image was rendered from.

Validation: a fixed set of ``val``-split images, each with one fixed caption and one fixed
masking, scored with the caption (``val_loss``) and with it dropped (``val_loss_unconditional``;
the gap is what the caption is worth). One JSON line per ``log_every`` steps goes to ``log``; the
checkpoint is written atomically every ``save_every`` steps and at the end.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from gats_mm.maskgit import mask_tokens, maskgit_loss
from gats_mm.text import load_tokenizer, tokenize
from gats_mm.train.optim import optimizer_step, warmup_cosine
from gats_mm.transformer import Transformer
from gats_mm.vit import MASK_CODE, ViT, vision_model, vit_gats
from gats_mm.vq import DEFAULT_PATH as DEFAULT_VQ
from gats_mm.vq import VQTokenizer
from gats_mm.world.dataset import load
from gats_mm.world.language import caption


def image_codes(
    data: str | Path, vq: str | Path = DEFAULT_VQ, batch_size: int = 500, progress: bool = True
) -> tuple[np.ndarray, list]:
    """VQ codes (int16 [N, grid * grid]) and scenes of a dataset folder. The codes are cached in
    the folder, keyed by the tokenizer's weights, so a second run does not re-encode."""
    data, vq = Path(data), Path(vq)
    images, scenes = load(data)
    digest = hashlib.sha256((vq / "model.safetensors").read_bytes()).hexdigest()[:16]
    cache = data / f"codes-{digest}.npy"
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
    tmp = cache.with_name(f".{cache.name}.tmp")
    with open(tmp, "wb") as f:
        np.save(f, codes)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, cache)
    return codes, scenes


@torch.no_grad()
def validation_loss(vit: ViT, batches: list[tuple[torch.Tensor, ...]], drop: bool) -> float:
    """Mean MaskGIT loss over fixed (text, text_mask, inputs, targets, masked) batches."""
    vit.eval()
    total = count = 0.0
    for text, text_mask, inputs, targets, masked in batches:
        drops = torch.full((len(text),), drop)
        total += maskgit_loss(vit(text, text_mask, inputs, drops), targets, masked).item() * int(masked.sum())
        count += int(masked.sum())
    vit.train()
    return total / count


def validation_batches(
    data: str | Path, vq: str | Path, n: int, seed: int, batch_size: int = 64, progress: bool = True
) -> list[tuple[torch.Tensor, ...]]:
    """The first ``n`` images of a dataset folder, each with one caption and one masking drawn
    from ``seed``: (text, text_mask, inputs, targets, masked) batches."""
    codes, scenes = image_codes(data, vq, progress=progress)
    n = min(n, len(codes))
    rng = np.random.default_rng([seed, 1])
    generator = torch.Generator().manual_seed(seed)
    tokenizer = load_tokenizer()
    batches = []
    for start in range(0, n, batch_size):
        stop = min(n, start + batch_size)
        text, text_mask = tokenize([caption(scenes[i], rng) for i in range(start, stop)], tokenizer)
        targets = torch.from_numpy(codes[start:stop]).long()
        inputs, masked = mask_tokens(targets, MASK_CODE, generator)
        batches.append((text, text_mask, inputs, targets, masked))
    return batches


def train_vit(
    data: str | Path,
    val_data: str | Path,
    out: str | Path,
    lm: str | Path,
    vq: str | Path = DEFAULT_VQ,
    steps: int = 1500,
    seed: int = 0,
    batch_size: int = 32,
    lr: float = 1e-3,
    warmup: int = 100,
    caption_drop: float = 0.1,
    vision: dict | None = None,
    gats: dict | None = None,
    val_images: int = 256,
    log_every: int = 50,
    save_every: int = 250,
    log: str | Path = "runs/vit/log.jsonl",
    progress: bool = True,
) -> ViT:
    """Train the vision model and a GATS from scratch against the frozen LM at ``lm``; save the
    ViT in ``out``. ``vision``: :func:`vision_model` arguments; ``gats``: :func:`vit_gats` ones."""
    if steps < 1 or batch_size < 1:
        raise ValueError("--steps and --batch-size must be >= 1")
    if not 0 <= caption_drop <= 1:
        raise ValueError(f"the caption drop probability must lie in [0, 1], got {caption_drop}")
    codes, scenes = image_codes(data, vq, progress=progress)
    val = validation_batches(val_data, vq, val_images, seed, progress=progress)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    language_model = Transformer.from_pretrained(lm)
    vision_transformer = vision_model(**(vision or {}))
    vit = ViT(
        language_model,
        vision_transformer,
        vit_gats(language_model.width, vision_transformer.width, image_tokens=codes.shape[1], **(gats or {})),
        lm_path=lm,
    )
    trained = [p for p in vit.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trained, lr=lr)
    schedule = warmup_cosine(optimizer, warmup, steps)
    tokenizer = load_tokenizer()
    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    start, window = time.perf_counter(), 0.0
    with open(log, "w") as log_file:
        for step in tqdm(range(1, steps + 1), disable=not progress, unit="step"):
            batch = rng.integers(len(codes), size=batch_size)
            text, text_mask = tokenize([caption(scenes[i], rng) for i in batch], tokenizer)
            targets = torch.from_numpy(codes[batch]).long()
            inputs, masked = mask_tokens(targets, MASK_CODE)
            drop = torch.rand(batch_size) < caption_drop
            loss = maskgit_loss(vit(text, text_mask, inputs, drop), targets, masked)
            optimizer_step(loss, optimizer, schedule, step)
            window += loss.item()
            if step % log_every == 0 or step == steps:
                record = {
                    "step": step,
                    "loss": window / (log_every if step % log_every == 0 else step % log_every),
                    "val_loss": validation_loss(vit, val, drop=False),
                    "val_loss_unconditional": validation_loss(vit, val, drop=True),
                    "lr": schedule.get_last_lr()[0],
                    "seconds": time.perf_counter() - start,
                    "images_per_s": step * batch_size / (time.perf_counter() - start),
                }
                log_file.write(json.dumps(record) + "\n")
                log_file.flush()
                window = 0.0
            if step % save_every == 0 or step == steps:
                vit.save_pretrained(out)
    return vit.eval()
