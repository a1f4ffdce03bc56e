"""Expert demonstrations for behaviour cloning (paper section 4.2: the agent is trained on
demonstrations): the scripted expert's episodes, frames stored as VQ codes.

A demonstrations folder holds ``demos.json`` (the request: episodes, seed, blocks, cameras,
shard size, step limit, the action space, the physics step and the VQ tokenizer's SHA-256) and,
per shard k of ``shard_size`` episodes:

- ``codes-k.npy``: uint16 [F, C, 256], the VQ codes (16 x 16, row-major) of each camera's frame,
  C cameras in the request's order; frame t of an episode is the observation before action t.
- ``actions-k.npy``: int64 [F, 2], the expert's action bins (``gats_mm.agent.actions``).
- ``effector-k.npy``: float32 [F, 2], the effector's (x, y) in table units at each frame: the
  proprioception the agent's action model reads (folders recorded before it lack this file).
- ``named-k.npy``: float32 [F, 2], the (x, y) of the block the instruction names first (the one
  it moves) at each frame, from the simulator: what the agent must find in its frame, for
  training's perception target (``gats-mm train agent --find-weight``).
- ``goal-k.npy``: float32 [F, 2], where the expert takes the block it pushes at each frame
  (:func:`gats_mm.agent.expert.goal_point`): the finder's other target (``--find-goal``).
- ``reference-k.npy``: float32 [F, 2], the (x, y) of the block the instruction names second (the
  reference of block2block, block2block_relative_location and separate_blocks) at each frame,
  NaN where it names one block: the finder's reference target (``--find-reference``).
  Folders recorded before these three files get them from :func:`add_positions`, which replays
  their episodes without cameras.
- ``episodes-k.json``: one {"seed", "family", "instruction", "start", "length", "success"} per
  episode; its frames are rows start .. start + length - 1 of the shard's arrays. An episode
  ends on success or at the step limit; failures are kept as they happened, flagged
  ``"success": false``, for training to skip.

Episode i is ``TableEnv(split="train").reset(seed=episode_seed(seed, i), options={"family":
families[i % 5]})``: the families take turns, and the recording does not depend on the shard
size or the number of workers. Shards are written atomically (temporary name, fsync, rename;
codes last, which marks a shard done), so the same command after an interruption records only
the missing shards; a different request in the same folder is refused. Workers are spawned
processes (EGL does not survive a fork), one per core by default, each with one torch thread.
"""

from __future__ import annotations

import io
import json
import multiprocessing
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gats_mm.agent.actions import BINS, MAX_DELTA
from gats_mm.agent.env import MAX_STEPS, SUBSTEPS, TIMESTEP, TableEnv
from gats_mm.agent.expert import goal_point
from gats_mm.core.checkpoint import weights_sha256
from gats_mm.paths import DEFAULT_VQ
from gats_mm.world.dataset import write_atomic

MANIFEST = "demos.json"
POSITIONS = ("named", "goal", "reference")  # the finder's targets per frame, from the simulator's state


def episode_seed(seed: int, index: int) -> int:
    """The environment seed of episode ``index`` of a recording made with ``seed``."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def record(
    out: str | Path,
    episodes: int,
    seed: int = 0,
    blocks: int = 4,
    workers: int | None = None,
    shard_size: int = 50,
    progress: bool = True,
    vq: str | Path = DEFAULT_VQ,
    cameras: tuple[str, ...] = ("top",),
    max_steps: int = MAX_STEPS,
) -> Path:
    """Record ``episodes`` expert episodes into ``out`` with ``workers`` processes (default:
    one per core; 1 records in this process), resuming a recording of the same request."""
    if episodes < 1 or shard_size < 1 or seed < 0:
        raise ValueError("episodes and the shard size must be >= 1, the seed >= 0")
    if not cameras:
        raise ValueError("demonstrations record frames: name at least one camera")
    TableEnv(blocks=blocks, max_steps=max_steps, cameras=cameras).close()  # validates them
    request = manifest(episodes, seed, blocks, cameras, shard_size, max_steps, vq)
    return record_shards(_record_shard, Path(out), request, vq, workers, progress)


def record_shards(work, out: Path, request: dict, vq: str | Path, workers: int | None, progress: bool) -> Path:
    """Open the folder ``out`` with ``request`` (:func:`open_folder`) and run ``work((out, k, start,
    stop, request, vq))`` for each shard k not done yet, episodes start .. stop - 1 of the
    request's, with ``workers`` processes (:func:`_run_shards`) and a progress bar of episodes."""
    open_folder(out, request)
    episodes, size = request["episodes"], request["shard_size"]
    shards = [(k, k * size, min(episodes, (k + 1) * size)) for k in range(-(-episodes // size))]
    jobs = [(out, k, start, stop, request, str(vq)) for k, start, stop in shards if not shard_done(out, k)]
    done = episodes - sum(stop - start for _, _, start, stop, _, _ in jobs)
    with tqdm(total=episodes, initial=done, unit="episode", disable=not progress) as bar:
        _run_shards(work, jobs, workers, bar)
    return out


def manifest(episodes: int, seed: int, blocks: int, cameras: tuple[str, ...], shard_size: int, max_steps: int,
             vq: str | Path) -> dict:  # fmt: skip
    """The request a folder's ``demos.json`` holds (training-split episodes)."""
    return {
        "episodes": episodes,
        "seed": seed,
        "blocks": blocks,
        "cameras": list(cameras),
        "shard_size": shard_size,
        "max_steps": max_steps,
        "split": "train",
        "bins": BINS,
        "max_delta": MAX_DELTA,
        "timestep": TIMESTEP,
        "substeps": SUBSTEPS,
        "vq_sha256": weights_sha256(vq),
    }


def open_folder(out: Path, request: dict) -> None:
    """Create the folder ``out`` with the manifest ``request``, or check that the folder's is the
    same (an interrupted recording resumes; another request is refused)."""
    out.mkdir(parents=True, exist_ok=True)
    manifest = out / MANIFEST
    if manifest.exists():
        existing = json.loads(manifest.read_text())
        if existing != request:
            raise ValueError(f"{out} holds other demonstrations ({existing}); choose another folder")
    else:
        write_atomic(manifest, json.dumps(request, indent=2).encode())


class Demos:
    """A complete demonstrations folder: ``episodes`` (dicts as in ``episodes-k.json``, with
    "start" indexing the arrays below), ``codes`` (uint16 [F, C, 256], all shards),
    ``actions`` (int64 [F, 2]), ``effector``, ``named``, ``goal`` and ``reference`` (float32
    [F, 2], or None for a folder recorded without them), ``cameras`` and ``request`` (the
    manifest)."""

    def __init__(self, directory: str | Path):
        directory = Path(directory)
        if not (directory / MANIFEST).is_file():
            raise FileNotFoundError(f"{directory}: not a demonstrations folder (no {MANIFEST})")
        self.request = json.loads((directory / MANIFEST).read_text())
        n_shards = -(-self.request["episodes"] // self.request["shard_size"])
        missing = [k for k in range(n_shards) if not shard_done(directory, k)]
        if missing:
            raise ValueError(f"{directory}: {len(missing)} of {n_shards} shards missing; rerun its recording")
        self.cameras = tuple(self.request["cameras"])
        codes = [np.load(directory / f"codes-{k:05d}.npy", mmap_mode="r") for k in range(n_shards)]
        self.codes = codes[0] if n_shards == 1 else np.concatenate(codes)
        self.actions = np.concatenate([np.load(directory / f"actions-{k:05d}.npy") for k in range(n_shards)])
        self.effector = _optional(directory, "effector", n_shards)
        self.named, self.goal, self.reference = (_optional(directory, name, n_shards) for name in POSITIONS)
        self.episodes, offset = [], 0
        for k, shard in enumerate(codes):
            for episode in json.loads((directory / f"episodes-{k:05d}.json").read_text()):
                self.episodes.append(episode | {"start": offset + episode["start"]})
            offset += len(shard)

    def __len__(self) -> int:
        return len(self.episodes)

    @classmethod
    def concatenate(cls, parts: Sequence[Demos]) -> Demos:
        """Several folders' demonstrations as one: arrays concatenated (an optional one None
        unless every part holds it), episodes' "start" moved on; ``request`` is the first part's.
        Every part must hold the same cameras, in the same order, and the same action space."""
        if len(parts) == 1:
            return parts[0]
        first = parts[0]
        for part in parts[1:]:
            if part.cameras != first.cameras:
                raise ValueError(f"demonstrations of cameras {list(part.cameras)} and {list(first.cameras)} do not mix")
            if (part.request["bins"], part.request["max_delta"]) != (first.request["bins"], first.request["max_delta"]):
                raise ValueError("demonstrations recorded in different action spaces do not mix")
        joined = cls.__new__(cls)
        joined.request, joined.cameras, joined.episodes, offset = first.request, first.cameras, [], 0
        for part in parts:
            joined.episodes += [e | {"start": e["start"] + offset} for e in part.episodes]
            offset += len(part.codes)
        for name in ("codes", "actions", "effector", *POSITIONS):
            arrays = [getattr(part, name) for part in parts]
            setattr(joined, name, None if any(a is None for a in arrays) else np.concatenate(arrays))
        return joined


def add_positions(directory: str | Path, workers: int | None = None, progress: bool = True) -> Path:
    """Write the ``named-k.npy``, ``goal-k.npy`` and ``reference-k.npy`` files (:data:`POSITIONS`)
    of a folder recorded without them: each episode replayed from its seed with its recorded actions,
    physics only (no cameras). The replay must give the recorded effector positions again, or
    the folder was recorded by another version (refused). Shards that already have all three
    files are skipped, so an interrupted call resumes."""
    directory = Path(directory)
    demos = Demos(directory)
    if demos.effector is None:
        raise ValueError(f"{directory} holds no effector positions to check a replay against; record it again")
    size = demos.request["shard_size"]
    jobs = []
    for k in range(-(-len(demos) // size)):
        if not all((directory / f"{name}-{k:05d}.npy").is_file() for name in POSITIONS):
            episodes = demos.episodes[k * size : (k + 1) * size]
            rows = slice(episodes[0]["start"], episodes[-1]["start"] + episodes[-1]["length"])
            jobs.append((directory, k, demos.request, episodes, demos.actions[rows], demos.effector[rows]))
    with tqdm(total=len(jobs), unit="shard", disable=not progress) as bar:
        _run_shards(_replay_shard, jobs, workers, bar)
    return directory


def _run_shards(work, jobs: list, workers: int | None, bar: tqdm) -> None:
    """``work(job)`` for every job, in this process (``workers`` 1, or one job) or in spawned
    worker processes (EGL contexts do not survive fork) of one torch thread each; each call's
    count advances ``bar``."""
    if workers == 1 or len(jobs) <= 1:
        for job in jobs:
            bar.update(work(job))
        return
    context = multiprocessing.get_context("spawn")
    with context.Pool(min(workers or os.cpu_count(), len(jobs)), initializer=_one_thread) as pool:
        for count in pool.imap_unordered(work, jobs):
            bar.update(count)


def positions_of(info: dict) -> tuple[tuple[float, float], ...]:
    """(x, y) per name of :data:`POSITIONS`, in the current scene of ``info``: the block its
    instruction names first, where the expert takes the block it pushes, and the block the
    instruction names second (NaN where it names one)."""
    goal, scene = info["goal"], info["scene"]
    named, *reference = (next((b.x, b.y) for b in scene.blocks if (b.color, b.shape) == c) for c in goal.blocks)
    return named, goal_point(goal, info["start_scene"], scene), reference[0] if reference else (np.nan, np.nan)


def _write_positions(directory: Path, k: int, positions: list) -> None:
    for name, rows in zip(POSITIONS, zip(*positions, strict=True), strict=True):
        write_atomic(directory / f"{name}-{k:05d}.npy", _npy(np.asarray(rows, dtype=np.float32)))


def _replay_shard(job: tuple) -> int:
    directory, k, request, episodes, actions, effector = job
    env = TableEnv(blocks=request["blocks"], max_steps=request["max_steps"], cameras=(), split=request["split"])
    positions, row = [], 0
    for e in episodes:
        _, info = env.reset(seed=e["seed"], options={"family": e["family"]})
        for t in range(e["length"]):
            if not np.allclose(info["effector"], effector[row + t], atol=1e-5):
                raise ValueError(f"{directory}: episode seed {e['seed']} does not replay; recorded by another version")
            positions.append(positions_of(info))
            _, _, _, _, info = env.step_bins(actions[row + t])
        row += e["length"]
    env.close()
    _write_positions(directory, k, positions)
    return 1


def _optional(directory: Path, name: str, n_shards: int) -> np.ndarray | None:
    """The shards' ``name-k.npy`` arrays concatenated, or None unless every shard has one."""
    files = [directory / f"{name}-{k:05d}.npy" for k in range(n_shards)]
    return np.concatenate([np.load(f) for f in files]) if all(f.is_file() for f in files) else None


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)  # one worker per core


def _record_shard(job: tuple[Path, int, int, int, dict, str]) -> int:
    import torch

    from gats_mm.agent.expert import act
    from gats_mm.models.vq import VQTokenizer

    out, k, start, stop, request, vq_path = job
    tokenizer = VQTokenizer.from_pretrained(vq_path)
    env = TableEnv(blocks=request["blocks"], size=tokenizer.config.image_size, max_steps=request["max_steps"],
                   cameras=tuple(request["cameras"]), split=request["split"])  # fmt: skip
    codes, actions, effector, positions, episodes = [], [], [], [], []
    for i in range(start, stop):
        family = env.families[i % len(env.families)]
        obs, info = env.reset(seed=episode_seed(request["seed"], i), options={"family": family})
        frames = []
        while True:
            bins = act(info["goal"], info["start_scene"], info["scene"], info["effector"])
            frames.append(np.stack([obs[c] for c in env.cameras]))
            actions.append(bins)
            effector.append(info["effector"])
            positions.append(positions_of(info))
            obs, _, terminated, truncated, info = env.step_bins(bins)
            if terminated or truncated:
                break
        images = torch.from_numpy(np.stack(frames)).flatten(0, 1)  # [length * C, H, W, 3]
        codes.append(tokenizer.encode(images).reshape(len(frames), len(env.cameras), -1).numpy().astype(np.uint16))
        episodes.append(
            {
                "seed": info["seed"],
                "family": info["family"],
                "instruction": info["instruction"],
                "start": sum(len(c) for c in codes[:-1]),
                "length": len(frames),
                "success": bool(info["success"]),
            }
        )
    env.close()
    write_shard(out, k, episodes, np.concatenate(codes), actions, effector, positions)
    return stop - start


def write_shard(out: Path, k: int, episodes: list[dict], codes: np.ndarray, actions: list, effector: list,
                positions: list) -> None:  # fmt: skip
    """Shard k's files, atomically, codes (uint16 [F, C, 256]) last: they mark the shard done.
    Per frame: ``actions`` bins [2], ``effector`` (x, y), ``positions`` as :func:`positions_of`."""
    write_atomic(out / f"episodes-{k:05d}.json", json.dumps(episodes).encode())
    write_atomic(out / f"actions-{k:05d}.npy", _npy(np.stack(actions).astype(np.int64)))
    write_atomic(out / f"effector-{k:05d}.npy", _npy(np.asarray(effector, dtype=np.float32)))
    _write_positions(out, k, positions)
    write_atomic(out / f"codes-{k:05d}.npy", _npy(codes))


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def shard_done(directory: Path, k: int) -> bool:
    return all((directory / f"{name}-{k:05d}.{ext}").is_file() for name, ext in (("episodes", "json"),
               ("actions", "npy"), ("codes", "npy")))  # fmt: skip
