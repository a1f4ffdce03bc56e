"""What every recipe's optimiser loop shares: the learning-rate schedule and one checked step."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from gats_mm.train import distributed

SCHEDULES = ("cosine", "constant")  # what the learning rate does after warm-up


def warmup_schedule(
    optimizer: torch.optim.Optimizer, warmup: int, steps: int, decay: str = "cosine"
) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``steps`` (``decay``
    "cosine") or the peak rate held to the end ("constant")."""
    if decay not in SCHEDULES:
        raise ValueError(f"the learning-rate schedule is one of {SCHEDULES}, got {decay!r}")

    def factor(s: int) -> float:
        ramp = min(1.0, (s + 1) / warmup)
        return ramp if decay == "constant" else ramp * 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def optimizer_step(
    loss: Tensor, optimizer: torch.optim.Optimizer, schedule: torch.optim.lr_scheduler.LRScheduler, at: int
) -> float:
    """Backpropagate ``loss`` and take one optimiser and schedule step; returns the gradient's
    norm over every optimised parameter. A non-finite loss or gradient stops the run before it
    touches the weights (the last checkpoint stays as it was). Under torchrun ``loss`` is this
    rank's part (:mod:`gats_mm.train.distributed`): the loss is checked averaged over the ranks,
    and the gradient after DDP has averaged it, so every rank stops at the same step."""
    value = distributed.mean(loss.detach())
    if not torch.isfinite(value):
        raise FloatingPointError(f"loss is {value.item()} at step {at}; the weights were not updated")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grads = [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
    norm = float(torch.nn.utils.get_total_norm(grads)) if grads else 0.0
    if not math.isfinite(norm):
        raise FloatingPointError(f"gradient norm is {norm} at step {at}; the weights were not updated")
    optimizer.step()
    schedule.step()
    return norm
