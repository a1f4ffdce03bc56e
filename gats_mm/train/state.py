"""Exact resume: a training run's whole state in a folder, written atomically, verified on load.

A state folder ``state-00000250/`` (the step, zero-padded) holds:

- ``model.safetensors``: the trained module's ``state_dict``;
- ``optimizer.safetensors``: the optimiser's per-parameter tensors (Adam's moments and steps);
- ``state.json``: the step, the optimiser's parameter groups, the learning-rate schedule's state,
  the random states (torch's CPU generator, every CUDA device's, the numpy generator that draws
  batches, which is the data position), the recipe's own counters, and each file's SHA-256.

No pickle: tensors in safetensors, everything else JSON. A folder is written under a temporary
name, fsynced and renamed (:func:`gats_mm.core.checkpoint.write_atomically`), and the last ``keep``
are kept. :func:`load_latest` restores the newest folder whose files match their digests; a
truncated or corrupted one is reported by name and the one before it is used.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from gats_mm.core.checkpoint import CheckpointError, write_atomically

STATE = "state.json"
_NAME = re.compile(r"state-(\d{8})")


def save_state(
    directory: str | Path,
    step: int,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    schedule: torch.optim.lr_scheduler.LRScheduler,
    rng: np.random.Generator,
    extra: dict | None = None,
    keep: int = 3,
) -> Path:
    """Write the run's state after ``step`` optimiser steps; drop all but the last ``keep``."""
    directory = Path(directory)
    optimizer_state = optimizer.state_dict()
    tensors = {
        f"{index}.{name}": value.detach().cpu().contiguous()
        for index, values in optimizer_state["state"].items()
        for name, value in values.items()
    }

    def write(folder: Path) -> None:
        save_file(
            {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, folder / "model.safetensors"
        )
        save_file(tensors, folder / "optimizer.safetensors")
        record = {
            "step": step,
            "param_groups": optimizer_state["param_groups"],
            "schedule": schedule.state_dict(),
            "rng": {
                "torch": torch.get_rng_state().tolist(),
                "cuda": [state.tolist() for state in torch.cuda.get_rng_state_all()]
                if torch.cuda.is_available()
                else [],
                "numpy": rng.bit_generator.state,
            },
            "extra": extra or {},
            "sha256": {name: _digest(folder / name) for name in ("model.safetensors", "optimizer.safetensors")},
        }
        (folder / STATE).write_text(json.dumps(record) + "\n")

    target = write_atomically(directory / f"state-{step:08d}", write)
    for old in _folders(directory)[:-keep] + _temporaries(directory):
        shutil.rmtree(old, ignore_errors=True)
    return target


def load_latest(
    directory: str | Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    schedule: torch.optim.lr_scheduler.LRScheduler,
    rng: np.random.Generator,
) -> tuple[int, dict] | None:
    """Restore the newest intact state in ``directory`` into the given objects and the global
    random generators; returns (step, extra), or None when there is none. A broken folder is
    reported on stderr, naming the file, and skipped for the one before it."""
    for folder in reversed(_folders(Path(directory))):
        try:
            record = _verified(folder)
        except CheckpointError as error:
            print(f"resume: skipping {error}", file=sys.stderr)
            continue
        model.load_state_dict(load_file(folder / "model.safetensors"), strict=True)
        tensors = load_file(folder / "optimizer.safetensors")
        state: dict[int, dict] = {}
        for key, value in tensors.items():
            index, name = key.split(".", 1)
            state.setdefault(int(index), {})[name] = value
        optimizer.load_state_dict({"state": state, "param_groups": record["param_groups"]})
        schedule.load_state_dict(record["schedule"])
        torch.set_rng_state(torch.tensor(record["rng"]["torch"], dtype=torch.uint8))
        for device, cuda in enumerate(record["rng"]["cuda"][: torch.cuda.device_count()]):
            torch.cuda.set_rng_state(torch.tensor(cuda, dtype=torch.uint8), device)
        rng.bit_generator.state = record["rng"]["numpy"]
        return record["step"], record["extra"]
    return None


def clear_states(directory: str | Path) -> None:
    """Remove every state folder in ``directory``, and any half-written one (a fresh run starts
    over)."""
    for folder in _folders(Path(directory)) + _temporaries(Path(directory)):
        shutil.rmtree(folder, ignore_errors=True)


def _folders(directory: Path) -> list[Path]:
    """State folders, oldest first."""
    if not directory.is_dir():
        return []
    return sorted(p for p in directory.iterdir() if p.is_dir() and _NAME.fullmatch(p.name))


def _temporaries(directory: Path) -> list[Path]:
    """Half-written state folders that a killed save left under their temporary names."""
    return sorted(directory.glob(".state-*")) if directory.is_dir() else []


def _verified(folder: Path) -> dict:
    path = folder / STATE
    try:
        record = json.loads(path.read_text())
        digests = record["sha256"]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise CheckpointError(f"{path}: unreadable ({error})") from None
    for name, digest in digests.items():
        try:
            if _digest(folder / name) != digest:
                raise CheckpointError(f"{folder / name}: corrupted (its SHA-256 does not match {STATE})")
        except OSError:
            raise CheckpointError(f"{folder / name}: missing") from None
    return record


def _digest(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()
