"""Recipe: train the VQ image tokenizer on a rendered dataset (``gats-mm train vq``).

Adam with a linear warm-up and cosine decay; loss = block-weighted reconstruction MSE +
commitment. Every ``log_every`` steps one JSON line (step, losses, PSNR, codebook use over the
last ``log_every`` batches, learning rate, images/s) goes to ``log`` (outside the checkpoint
folder, which holds only config.json and model.safetensors); the checkpoint is written
atomically every ``save_every`` steps and at the end, so an interrupted run keeps its last
checkpoint intact.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import numpy as np
import torch

from gats_mm.train.optim import optimizer_step, warmup_cosine
from gats_mm.train.run import Run
from gats_mm.vq import VQConfig, VQTokenizer, psnr, reconstruction_loss
from gats_mm.world.dataset import load


def train_vq(
    data: str | Path,
    out: str | Path,
    steps: int = 2400,
    seed: int = 0,
    batch_size: int = 32,
    lr: float = 2e-3,
    warmup: int = 100,
    config: VQConfig | None = None,
    log_every: int = 50,
    save_every: int = 500,
    log: str | Path = "runs/vq/log.jsonl",
    resume: bool = False,
    progress: bool = True,
) -> VQTokenizer:
    """Train a tokenizer of ``config`` on the dataset folder ``data``; save it in ``out``;
    ``resume`` continues the run logged at ``log`` from its last saved state (:class:`Run`)."""
    if steps < 1 or batch_size < 1:
        raise ValueError("--steps and --batch-size must be >= 1")
    config = config or VQConfig()
    images, _ = load(data)
    if images.shape[1] != config.image_size:
        raise ValueError(
            f"{data} holds {images.shape[1]}px images, the tokenizer is configured for {config.image_size}px"
        )
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = VQTokenizer(config)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    schedule = warmup_cosine(optimizer, warmup, steps)
    save = functools.partial(model.save_pretrained, out)
    run = Run(steps, model, optimizer, schedule, rng, log, save, resume, save_every, progress=progress)
    used = torch.tensor(run.extra.get("used", [False] * config.codebook_size))
    window = run.extra.get("window", {"loss": 0.0, "commit": 0.0, "psnr": 0.0})
    start = time.perf_counter()
    for step in run:
        batch = torch.from_numpy(images[rng.integers(len(images), size=batch_size)])
        target = VQTokenizer.to_float(batch)
        reconstruction, codes, commit = model(batch)
        loss = reconstruction_loss(reconstruction, target) + commit
        optimizer_step(loss, optimizer, schedule, step)
        used[codes.flatten()] = True
        window["loss"] += loss.item()
        window["commit"] += commit.item()
        window["psnr"] += psnr(reconstruction.detach(), target).mean().item()
        if step % log_every == 0 or step == steps:
            n = log_every if step % log_every == 0 else step % log_every
            record = {k: v / n for k, v in window.items()} | {
                "step": step,
                "codebook_usage": used.float().mean().item(),
                "lr": schedule.get_last_lr()[0],
                "images_per_s": (step - run.first + 1) * batch_size / (time.perf_counter() - start),
            }
            run.record(record)
            used.zero_()
            window = dict.fromkeys(window, 0.0)
        run.end_of(step, {"used": used.tolist(), "window": window})
    return model.eval()
