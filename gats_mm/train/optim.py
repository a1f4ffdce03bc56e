"""What every recipe's optimiser loop shares: the learning-rate schedule and one checked step."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def warmup_cosine(optimizer: torch.optim.Optimizer, warmup: int, steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``steps``."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps))
    )


def optimizer_step(
    loss: Tensor, optimizer: torch.optim.Optimizer, schedule: torch.optim.lr_scheduler.LRScheduler, at: int
) -> None:
    """Backpropagate ``loss`` and take one optimiser and schedule step; a non-finite loss stops
    the run before it touches the weights (the last checkpoint stays as it was)."""
    if not torch.isfinite(loss):
        raise FloatingPointError(f"loss is {loss.item()} at step {at}; the weights were not updated")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    schedule.step()
