"""Checkpoints: a folder with ``config.json`` and ``model.safetensors``, nothing else executable.

Writing is atomic (a temporary folder beside the target, fsync, rename), so an interrupted save
never leaves a half-written checkpoint under the real name. Loading is strict: a missing file, a
broken JSON, a checkpoint of another kind, a config field missing, unknown or of the wrong type,
a tensor missing, unexpected or of the wrong shape is a ``CheckpointError`` naming the file or
tensor, never a partial load. No pickle is ever read.

Every model of the package gets ``save_pretrained`` / ``from_pretrained`` from :class:`Pretrained`.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

CONFIG, WEIGHTS = "config.json", "model.safetensors"
CARD = "README.md"  # a model card: it describes the weights it sits beside, so a new save drops it


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be loaded as asked."""


class Pretrained:
    """``save_pretrained`` / ``from_pretrained`` for a model whose checkpoint is one config and the
    tensors of one module. A model says what its checkpoint holds:

    - ``kind``: the config's ``"kind"``, checked on load;
    - ``checkpoint_config(directory)``: the config's other fields (``directory`` is where it is
      saved, so that a frozen model it stands on can be named by a path relative to it);
    - ``from_config(config, directory, **options)``, a classmethod: the model the config
      describes, weights not loaded yet (a missing or mistyped field is a ``CheckpointError``);
    - ``trained()``: the module whose tensors the weights file holds (default: the whole model;
      a model on frozen components stores only its own parts).
    """

    kind: str

    def checkpoint_config(self, directory: Path) -> dict:
        raise NotImplementedError

    @classmethod
    def from_config(cls, config: dict, directory: Path, **options):
        raise NotImplementedError

    def trained(self) -> nn.Module:
        return self

    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.json`` + ``model.safetensors`` (atomically) to ``directory``."""
        directory = Path(directory)
        return save_checkpoint(self.trained(), {"kind": self.kind, **self.checkpoint_config(directory)}, directory)

    @classmethod
    def from_pretrained(cls, directory: str | Path, **options):
        """A model saved by :meth:`save_pretrained`, loaded strictly (its config's fields and its
        tensors exactly the model's; no pickle), in eval mode."""
        directory = Path(directory)
        config = read_config(directory, cls.kind)
        config.pop("kind")
        with described_by(directory):
            model = cls.from_config(config, directory, **options)
        load_weights(model.trained(), directory)
        return model.eval()


def save_checkpoint(model: nn.Module, config: dict, directory: str | Path) -> Path:
    """Write ``config`` and ``model.state_dict()`` to ``directory`` atomically. The folder is
    replaced whole (a model card of the weights replaced goes with them), so one that holds
    anything else (a run's log, another model) is refused with a ``CheckpointError`` instead of
    emptied."""
    directory = Path(directory)
    held = directory.iterdir() if directory.is_dir() else ()
    others = sorted(p.name for p in held if p.name not in (CONFIG, WEIGHTS, CARD))
    if others:
        listed = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
        raise CheckpointError(f"{directory}: holds {listed} besides a checkpoint; not replacing it (save elsewhere)")

    def write(folder: Path) -> None:
        (folder / CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, str(folder / WEIGHTS))

    return write_atomically(directory, write)


def write_atomically(directory: str | Path, write: Callable[[Path], None]) -> Path:
    """Make the folder ``directory`` with ``write(folder)`` so that it appears whole or not at
    all: written under a temporary name beside it, every file fsynced, then renamed over it.
    Temporaries that a killed writer of the same name left behind are removed first (one writer
    per target: under torchrun only rank 0 writes)."""
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    for stale in directory.parent.glob(f".{glob.escape(directory.name)}.*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        write(tmp)
        for path in tmp.iterdir():
            with open(path, "rb") as f:
                os.fsync(f.fileno())
            os.chmod(path, 0o644)
        os.chmod(tmp, 0o755)  # mkdtemp makes it private; a checkpoint is an ordinary folder
        if directory.exists():
            shutil.rmtree(directory)
        os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def read_config(directory: str | Path, kind: str | None = None) -> dict:
    """The ``config.json`` of a checkpoint folder; with ``kind``, it must say that kind."""
    path = Path(directory) / CONFIG
    if not Path(directory).is_dir():
        raise CheckpointError(f"{directory}: not a checkpoint folder (expected {CONFIG} and {WEIGHTS})")
    try:
        config = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CheckpointError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(config, dict):
        raise CheckpointError(f"{path}: not a JSON object")
    if kind is not None and config.get("kind") != kind:
        raise CheckpointError(f"{directory}: not a {kind} checkpoint (kind {config.get('kind')!r})")
    return config


@contextmanager
def described_by(directory: str | Path) -> Iterator[None]:
    """Around building a model from the fields of ``directory``'s config: a field missing,
    unknown or of the wrong type (the KeyError or TypeError it raises) is a CheckpointError
    naming the file."""
    try:
        yield
    except (KeyError, TypeError) as error:
        problem = f"no field {error}" if isinstance(error, KeyError) else str(error)
        raise CheckpointError(f"{Path(directory) / CONFIG}: does not describe the model ({problem})") from None


def load_weights(model: nn.Module, directory: str | Path) -> nn.Module:
    """Load ``model.safetensors`` into ``model``, strictly (names, shapes and dtypes must match)."""
    path = Path(directory) / WEIGHTS
    if not path.is_file():
        raise CheckpointError(f"{path}: missing")
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as error:
        raise CheckpointError(f"{path}: unreadable safetensors file ({error})") from None
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{path}: tensors missing {missing[:5]} / unexpected {unexpected[:5]}")
    for name, tensor in tensors.items():
        if tensor.shape != expected[name].shape or tensor.dtype != expected[name].dtype:
            raise CheckpointError(
                f"{path}: tensor {name} is {tuple(tensor.shape)} {tensor.dtype}, "
                f"the model expects {tuple(expected[name].shape)} {expected[name].dtype}"
            )
    with torch.no_grad():
        model.load_state_dict(tensors, strict=True)
    return model


def weights_sha256(directory: str | Path) -> str:
    """SHA-256 of a checkpoint folder's ``model.safetensors``."""
    path = Path(directory) / WEIGHTS
    if not path.is_file():
        raise CheckpointError(f"{path}: missing")
    return hashlib.sha256(path.read_bytes()).hexdigest()


def reference(target: str | Path, directory: str | Path) -> dict:
    """How a checkpoint in ``directory`` names a frozen model it was trained with, the folder
    ``target``: its path relative to ``directory`` and the SHA-256 of its weights."""
    return {
        "path": os.path.relpath(Path(target).resolve(), Path(directory).resolve()),
        "sha256": weights_sha256(target),
    }


def find_referenced(directory: str | Path, ref: dict, fallback: str | Path, what: str) -> Path:
    """The folder a :func:`reference` names: at its recorded relative path, else ``fallback``
    (the shipped model), whichever holds the recorded weights, so that a checkpoint copied
    elsewhere still finds the shipped model."""
    candidates = [(Path(directory) / ref["path"]).resolve(), Path(fallback)]
    for candidate in candidates:
        if (candidate / WEIGHTS).is_file() and weights_sha256(candidate) == ref["sha256"]:
            return candidate
    raise CheckpointError(
        f"{directory}: its {what} (sha256 {ref['sha256'][:12]}...) is not at "
        f"{' or '.join(map(str, candidates))}; pass its folder explicitly"
    )
