"""Views of the table with the effector placed apart from the named block: frames for the
finder (:mod:`gats_mm.agent.find`; a training aid beyond the paper).

The expert pushes the block its instruction names, so in its demonstrations the effector is
mostly beside that block (within 0.4 table units in 63% of ``demos10k``'s frames), and a finder
trained on them learns to mark the block by the effector. Acting, the agent's effector is
often elsewhere, and there its mark falls on the block the effector touches, or on the effector
itself (``docs/history.md``, "The split and what was tried on it"). A view is a state of an expert
episode with the effector moved: beside another block, or anywhere on the table clear of the
blocks, so that where the effector is tells nothing of where the named block is.

:func:`record` writes views into a folder of the demonstrations' format
(:mod:`gats_mm.agent.demos`; the manifest adds ``views``, the views per episode): each view is
an episode of one frame, labelled with the expert's action for its state and the simulator's
positions of the named, goal and reference blocks, and flagged ``"relabelled": true`` (a state
the expert did not visit, labelled by it) so that ``gats-mm train agent --demos DEMOS VIEWS``
trains on it; ``--privileged-drop P 1`` makes every view's window train the finder alone.

Episode i of a recording with ``seed`` is the demonstrations' episode i of that seed (its
scene, family and instruction; :func:`gats_mm.agent.demos.episode_seed`), run by the expert
without cameras; ``per_episode`` of its steps are then drawn uniformly, each step's scene shown
again (:meth:`gats_mm.world.scene.World.set_scene`) with the effector placed by
:func:`place_effector`, and rendered. Sharded, parallel and resumable as the demonstrations.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gats_mm.agent.demos import episode_seed, manifest, positions_of, record_shards, write_shard
from gats_mm.agent.env import MAX_STEPS, TableEnv
from gats_mm.paths import DEFAULT_VQ
from gats_mm.world.description import BLOCK_RADIUS, Scene
from gats_mm.world.scene import EFFECTOR_RADIUS

TOUCH = BLOCK_RADIUS + EFFECTOR_RADIUS + 0.01  # effector to block centres: never inside a block's circle
BESIDE = 0.08  # a placement "beside" a block lies within TOUCH + BESIDE of its centre


def place_effector(scene: Scene, named: int, rng: np.random.Generator, tries: int = 100) -> tuple[float, float]:
    """Where a view puts the effector (x, y), wholly in view and at least ``TOUCH`` from every
    block's centre: with probability 1/2 beside a block other than ``named`` (the index of the
    instruction's block in ``scene.blocks``; a distance from its centre uniform in [TOUCH,
    TOUCH + BESIDE], in a uniform direction), else uniform over the table. A placement that
    would touch a block is drawn again (after ``tries`` draws beside, the uniform one)."""
    centres = np.array([(b.x, b.y) for b in scene.blocks])
    others = [i for i in range(len(centres)) if i != named]
    reach = 1 - EFFECTOR_RADIUS

    def clear(point: np.ndarray) -> bool:
        return bool(np.abs(point).max() <= reach and np.linalg.norm(centres - point, axis=1).min() >= TOUCH)

    if others and rng.random() < 0.5:
        for _ in range(tries):
            angle, distance = rng.uniform(0, 2 * np.pi), rng.uniform(TOUCH, TOUCH + BESIDE)
            point = centres[rng.choice(others)] + distance * np.array([np.cos(angle), np.sin(angle)])
            if clear(point):
                return float(point[0]), float(point[1])
    while True:
        point = rng.uniform(-reach, reach, size=2)
        if clear(point):
            return float(point[0]), float(point[1])


def record(
    out: str | Path,
    episodes: int,
    per_episode: int = 4,
    seed: int = 2,
    blocks: int = 4,
    workers: int | None = None,
    shard_size: int = 50,
    progress: bool = True,
    vq: str | Path = DEFAULT_VQ,
    cameras: tuple[str, ...] = ("top",),
    max_steps: int = MAX_STEPS,
) -> Path:
    """Record ``per_episode`` views of each of ``episodes`` expert episodes into ``out`` (module
    docstring) with ``workers`` processes (default one per core), resuming a recording of the
    same request. Returns ``out``."""
    if episodes < 1 or per_episode < 1 or shard_size < 1 or seed < 0:
        raise ValueError("episodes, views per episode and the shard size must be >= 1, the seed >= 0")
    if not cameras:
        raise ValueError("views are frames: name at least one camera")
    TableEnv(blocks=blocks, max_steps=max_steps, cameras=cameras).close()  # validates them
    request = manifest(episodes, seed, blocks, cameras, shard_size, max_steps, vq) | {"views": per_episode}
    return record_shards(_record_shard, Path(out), request, vq, workers, progress)


def _record_shard(job: tuple[Path, int, int, int, dict, str]) -> int:
    import torch

    from gats_mm.agent.evaluate import expert_bins
    from gats_mm.models.vq import VQTokenizer

    out, k, start, stop, request, vq_path = job
    tokenizer = VQTokenizer.from_pretrained(vq_path)
    cameras = tuple(request["cameras"])
    env = TableEnv(blocks=request["blocks"], size=tokenizer.config.image_size, max_steps=request["max_steps"],
                   cameras=(), split=request["split"])  # fmt: skip
    frames, actions, effector, positions, episodes = [], [], [], [], []
    for i in range(start, stop):
        family = env.families[i % len(env.families)]
        seed = episode_seed(request["seed"], i)
        _, info = env.reset(seed=seed, options={"family": family})
        states = []
        while True:
            states.append(info)
            _, _, terminated, truncated, info = env.step_bins(expert_bins(info))
            if terminated or truncated:
                break
        rng = np.random.default_rng([request["seed"], i, 1])
        for t in rng.integers(len(states), size=request["views"]):
            state = states[t]
            scene, goal = state["scene"], state["goal"]
            named = next(j for j, b in enumerate(scene.blocks) if (b.color, b.shape) == goal.blocks[0])
            place = place_effector(scene, named, rng)
            env.world.set_scene(scene)
            env.world.place_effector(*place)
            view = state | {"effector": env.world.effector()}
            frames.append(np.stack([env.world.render(c) for c in cameras]))
            actions.append(expert_bins(view))
            effector.append(view["effector"])
            positions.append(positions_of(view))
            episodes.append({"seed": seed, "family": family, "instruction": state["instruction"],
                             "start": len(episodes), "length": 1, "step": int(t), "success": False,
                             "relabelled": True})  # fmt: skip
    env.close()
    images = torch.from_numpy(np.stack(frames)).flatten(0, 1)  # [views * C, H, W, 3]
    codes = tokenizer.encode(images).reshape(len(frames), len(cameras), -1).numpy().astype(np.uint16)
    write_shard(out, k, episodes, codes, actions, effector, positions)
    return stop - start
