"""Wall-clock timing shared by the benchmarks: synchronise the device around the timed call."""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from pathlib import Path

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


def processor(device: str) -> str:
    """The device's name: the GPU's, or the CPU's model from ``/proc/cpuinfo`` where there is one.
    The same benchmark differs by 2x between the hosts a VM lands on; tables should say which."""
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(device)
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"
