"""Recipe: train the VQ image tokenizer on a rendered dataset (``gats-mm train vq``).

Adam with a linear warm-up and cosine decay; loss = block-weighted reconstruction MSE +
commitment. One JSON line per step (losses, PSNR, gradient norm, learning rate, images/s; every
``log_every`` steps also the codebook use over the last ``log_every`` batches) goes to ``log``
(outside the checkpoint folder, which holds only config.json and model.safetensors); the
checkpoint and the run's state are written atomically every ``save_every`` steps and at the end
(:class:`gats_mm.train.run.Run`), so an interrupted run resumes exactly. Every saved tokenizer
has its codes merged at ``merge_radius`` over the training renders (:func:`merge_codes`).

Under torchrun each rank encodes its rows of the global batch (:mod:`gats_mm.train.distributed`).
The codebook's EMA statistics and k-means sums are summed over the ranks
(``vector_quantize_pytorch``'s ``sync_codebook``, on when the process group exists as the model
is built); the vectors its k-means initialisation and dead-code restarts sample are drawn, on
every rank alike, from the global batch's (:func:`sample_global`), as one process draws them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from vector_quantize_pytorch.vector_quantize_pytorch import batched_sample_vectors

from gats_mm.data import load
from gats_mm.models.vq import VQConfig, VQTokenizer, code_counts, merge_codes, psnr, reconstruction_loss
from gats_mm.train import distributed
from gats_mm.train.optim import optimizer_step, warmup_schedule
from gats_mm.train.run import Run


def sample_global(samples: Tensor, num: int) -> Tensor:
    """The codebook's vector sampling (``batched_sample_vectors``: ``num`` of ``samples``
    [1, n, d]) over every rank's vectors, so that each rank draws what one process would draw
    from the global batch (the library's own distributed sampling splits the draw by rank). The
    library's one special case, more dead codes than vectors in a batch, is then not taken."""
    return batched_sample_vectors(distributed.gather(samples, dim=1), num)


MERGE_RADIUS = 0.03  # chosen on round-trip captions at the selection seed (docs/world.md)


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
    merge_radius: float = MERGE_RADIUS,
) -> VQTokenizer:
    """Train a tokenizer of ``config`` on the dataset folder ``data``; save it in ``out``, its
    codes merged at ``merge_radius``; ``resume`` continues the run logged at ``log`` from its last
    saved state (:class:`Run`)."""
    if steps < 1 or batch_size < 1:
        raise ValueError("--steps and --batch-size must be >= 1")
    config = config or VQConfig()
    images, _ = load(data)
    if images.shape[1] != config.image_size:
        raise ValueError(
            f"{data} holds {images.shape[1]}px images, the tokenizer is configured for {config.image_size}px"
        )
    device = distributed.init()
    rows = distributed.rows(batch_size)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = VQTokenizer(config).to(device)
    if distributed.is_distributed():
        codebook = model.quantizer._codebook
        codebook.sample_fn = codebook.replace_sample_fn = sample_global
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    schedule = warmup_schedule(optimizer, warmup, steps)
    pixels = torch.from_numpy(images)

    def save() -> None:  # the codebook has moved since the last save, so its groups are found anew
        merge_codes(model, code_counts(model, pixels), merge_radius).save_pretrained(out)

    run = Run(steps, model, optimizer, schedule, rng, log, save, resume, save_every, progress=progress)
    used = torch.tensor(run.extra.get("used", [False] * config.codebook_size), device=device)

    def losses(batch: torch.Tensor) -> dict[str, torch.Tensor]:
        target = VQTokenizer.to_float(batch)
        reconstruction, codes, commit = model(batch)
        used[codes.flatten()] = True
        return {
            "loss": reconstruction_loss(reconstruction, target, across=distributed.mean) + commit,
            "commit": commit,
            "psnr": psnr(reconstruction.detach(), target).mean(),
        }

    objective = distributed.wrap(model, losses)
    for step in run:
        parts = objective(torch.from_numpy(images[rng.integers(len(images), size=batch_size)[rows]]).to(device))
        norm = optimizer_step(parts["loss"], optimizer, schedule, step)
        used.copy_(distributed.total(used.int()) > 0)  # the codes any rank used
        parts = {name: value.item() for name, value in parts.items()}
        if step % log_every == 0 or step == steps:
            parts["codebook_usage"] = used.float().mean().item()
            used.zero_()
        run.record(step, parts, norm, batch_size)
        run.end_of(step, {"used": used.tolist()})
    return merge_codes(model.eval(), code_counts(model, pixels), merge_radius)


def merge_trained(
    vq: str | Path, data: str | Path, out: str | Path, merge_radius: float = MERGE_RADIUS
) -> tuple[VQTokenizer, float]:
    """The tokenizer in ``vq`` with its codes merged at ``merge_radius`` over the renders of the dataset
    folder ``data`` (its training data), saved in ``out`` (``gats-mm train vq-merge``), and the
    fraction of those renders' codes the merge changes."""
    tokenizer = VQTokenizer.from_pretrained(vq)
    counts = code_counts(tokenizer, torch.from_numpy(load(data)[0]))
    merged = merge_codes(tokenizer, counts, merge_radius)
    merged.save_pretrained(out)
    moved = counts[merged.canonical.cpu() != torch.arange(len(counts))].sum()
    return merged, (moved / counts.sum()).item()
