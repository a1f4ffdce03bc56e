"""Wall-clock timing shared by the benchmarks: synchronise the device around the timed call."""

from __future__ import annotations

import time
from collections.abc import Callable

import torch


def time_ms(fn: Callable[[], object], device: str) -> float:
    """Milliseconds one call of ``fn`` takes, waiting for CUDA work to finish on both sides."""
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    start = time.perf_counter()
    fn()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return 1000 * (time.perf_counter() - start)
