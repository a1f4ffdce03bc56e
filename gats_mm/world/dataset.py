"""Image datasets of the tabletop world: sharded renders with their descriptions.

A dataset folder holds ``dataset.json`` (what was asked: split, seed, number of images, size,
blocks per scene, shard size) and, per shard k, ``images-k.npy`` (uint8 [n, H, W, 3]) and
``scenes-k.json`` (the n structured descriptions). Shards are written atomically (temporary
name, fsync, rename), so a build that is killed leaves only whole shards; running the same
command again renders only the missing ones. Image i of a dataset is always scene i of its
split's random stream (``gats_mm.world.splits``), whichever shard or process renders it.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gats_mm.world.description import MAX_BLOCKS, Scene
from gats_mm.world.splits import IMAGE_SPLITS, split_scene

MANIFEST = "dataset.json"


def build(
    out: str | Path,
    images: int,
    seed: int,
    split: str = "train",
    size: int = 64,
    max_blocks: int = 4,
    shard_size: int = 1000,
    workers: int | None = None,
    progress: bool = True,
) -> Path:
    """Render ``images`` scenes of ``split`` into ``out`` with ``workers`` processes (default:
    one per core), resuming a build of the same request that was interrupted."""
    if images < 1 or shard_size < 1:
        raise ValueError("--images and the shard size must be >= 1")
    if not 1 <= max_blocks <= MAX_BLOCKS:
        raise ValueError(f"a scene holds 1 to {MAX_BLOCKS} blocks, got --max-blocks {max_blocks}")
    out = Path(out)
    request = {
        "split": split,
        "seed": seed,
        "images": images,
        "size": size,
        "max_blocks": max_blocks,
        "shard_size": shard_size,
    }
    if split not in IMAGE_SPLITS:
        raise ValueError(f"images are rendered of the splits {', '.join(IMAGE_SPLITS)}, not {split!r}")
    split_scene(split, seed, 0, max_blocks)  # validates seed and max_blocks before any work
    out.mkdir(parents=True, exist_ok=True)
    manifest = out / MANIFEST
    if manifest.exists():
        existing = json.loads(manifest.read_text())
        if existing != request:
            raise ValueError(f"{out} holds a different dataset ({existing}); choose another --out")
    else:
        write_atomic(manifest, json.dumps(request, indent=2).encode())
    shards = [(k, k * shard_size, min(images, (k + 1) * shard_size)) for k in range(-(-images // shard_size))]
    todo = [s for s in shards if not _shard_done(out, s[0])]
    jobs = [(out, k, start, stop, request) for k, start, stop in todo]
    bar = tqdm(
        total=images, initial=images - sum(stop - start for _, start, stop in todo), unit="img", disable=not progress
    )
    with bar:
        if workers == 1 or len(jobs) <= 1:
            for job in jobs:
                bar.update(_render_shard(job))
        else:
            context = multiprocessing.get_context("spawn")  # EGL contexts do not survive fork
            with context.Pool(workers or os.cpu_count()) as pool:
                for count in pool.imap_unordered(_render_shard, jobs):
                    bar.update(count)
    return out


def load(directory: str | Path) -> tuple[np.ndarray, list[Scene]]:
    """All images (uint8 [N, H, W, 3]) and scenes of a complete dataset folder."""
    directory = Path(directory)
    manifest = directory / MANIFEST
    if not manifest.is_file():
        raise FileNotFoundError(
            f"{directory}: not a dataset folder (no {MANIFEST}); build one with `gats-mm data build`"
        )
    request = json.loads(manifest.read_text())
    n_shards = -(-request["images"] // request["shard_size"])
    missing = [k for k in range(n_shards) if not _shard_done(directory, k)]
    if missing:
        raise ValueError(f"{directory}: {len(missing)} of {n_shards} shards missing; rerun its `gats-mm data build`")
    images = np.concatenate([np.load(directory / f"images-{k:05d}.npy") for k in range(n_shards)])
    scenes = [
        Scene.from_json(s)
        for k in range(n_shards)
        for s in json.loads((directory / f"scenes-{k:05d}.json").read_text())
    ]
    return images, scenes


def _render_shard(job: tuple[Path, int, int, int, dict]) -> int:
    from gats_mm.world.scene import render  # imported in the worker: each process has its own renderer

    out, k, start, stop, request = job
    scenes = [split_scene(request["split"], request["seed"], i, request["max_blocks"]) for i in range(start, stop)]
    images = np.stack([render(scene, request["size"]) for scene in scenes])
    write_atomic(out / f"scenes-{k:05d}.json", json.dumps([s.to_json() for s in scenes]).encode())
    save_array_atomic(out / f"images-{k:05d}.npy", images)  # last: marks the shard done
    return stop - start


def _shard_done(directory: Path, k: int) -> bool:
    return (directory / f"images-{k:05d}.npy").is_file() and (directory / f"scenes-{k:05d}.json").is_file()


def save_array_atomic(path: Path, array: np.ndarray) -> None:
    """``np.save`` to a temporary name, fsync, rename: a reader never sees half an array."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.save(f, array)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary name, fsync, rename."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
