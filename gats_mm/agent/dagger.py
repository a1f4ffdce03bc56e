"""Dataset aggregation (DAgger, Ross, Gordon and Bagnell 2011): the agent's own states, labelled
by the scripted expert. A training aid beyond the paper, which clones demonstrations only.

Behaviour cloning trains on the states the expert visits; acting, the agent's mistakes take it
to states no demonstration shows (the effector on the wrong side of the block, the block pushed
past its goal), and its errors compound. :func:`relabel` runs a trained agent on fresh
training-split episodes and records, at every state it visits, the frame's VQ codes it read and the
expert's action for that state (the expert plans from the simulator's state, so it can label any
state); the agent's own action is the one executed, drawn from its policy as
:func:`gats_mm.agent.evaluate.evaluate_agent` draws it (``sample=False``: its likeliest bins).
The folder has the demonstrations' format (:mod:`gats_mm.agent.demos`; the manifest adds
``policy``, the agent's weights' SHA-256, ``guidance`` and ``sample``), each episode flagged
``"relabelled": true`` so that training uses it whether the agent succeeded or not
(``"success"`` is the agent's). ``gats-mm train agent --demos EXPERT RELABELLED --init AGENT``
then trains on both.

Shard k holds ``shard_size`` episodes of family ``families[k % 5]``, stepped together (one
batch); its episode j is episode i = k * shard_size + j, ``reset(seed=episode_seed(seed, i))``.
Shards are written atomically, so the same call after an interruption runs only the missing
ones; another request in the same folder is refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from gats_mm.agent.demos import episode_seed, manifest, open_folder, positions_of, shard_done, write_shard
from gats_mm.agent.env import MAX_STEPS, TableEnv
from gats_mm.agent.evaluate import expert_bins, policy_generator, run_agent
from gats_mm.agent.policy import Agent
from gats_mm.core.checkpoint import weights_sha256
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VQ


def relabel(
    checkpoint: str | Path,
    out: str | Path,
    episodes: int,
    seed: int = 1,
    guidance: float = 0.5,
    shard_size: int = 25,
    blocks: int = 4,
    vq: str | Path = DEFAULT_VQ,
    max_steps: int = MAX_STEPS,
    progress: bool = True,
    sample: bool = True,
) -> Path:
    """Run the agent at ``checkpoint`` on ``episodes`` training-split episodes in batches of
    ``shard_size`` environments and record its states with the expert's actions into ``out``
    (module docstring); ``vq``: the tokenizer its demonstrations were recorded with (default the
    shipped one); ``max_steps``: the step limit of an episode; ``sample``: draw the agent's actions
    from its policy, each shard's seeded by its first episode's seed (else its likeliest bins).
    Returns ``out``."""
    if episodes < 1 or shard_size < 1 or seed < 0:
        raise ValueError("episodes and the shard size must be >= 1, the seed >= 0")
    agent = Agent.from_pretrained(checkpoint)
    tokenizer = VQTokenizer.from_pretrained(vq)
    out = Path(out)
    request = manifest(episodes, seed, blocks, agent.cameras, shard_size, max_steps, vq)
    open_folder(out, request | {"policy": weights_sha256(checkpoint), "guidance": guidance, "sample": sample})
    envs = [TableEnv(blocks=blocks, size=tokenizer.config.image_size, max_steps=max_steps, cameras=agent.cameras)
            for _ in range(min(shard_size, episodes))]  # fmt: skip
    shards = range(-(-episodes // shard_size))
    todo = [k for k in shards if not shard_done(out, k)]
    with tqdm(total=len(shards), initial=len(shards) - len(todo), unit="shard", disable=not progress) as bar:
        try:
            for k in todo:
                indices = range(k * shard_size, min(episodes, (k + 1) * shard_size))
                _relabel_shard(agent, tokenizer, envs[: len(indices)], out, k, indices, seed, guidance, sample)
                bar.update(1)
        finally:
            for env in envs:
                env.close()
    return out


def _relabel_shard(
    agent, tokenizer, envs, out: Path, k: int, indices: range, seed: int, guidance: float, sample: bool
) -> None:
    family = envs[0].families[k % len(envs[0].families)]
    frames: list[list] = [[] for _ in envs]  # per environment, per step: (codes [C, 256], info)

    def observe(i: int, codes: dict, info: dict) -> None:
        frames[i].append((np.stack([codes[c].cpu().numpy() for c in agent.cameras]), info))

    seeds = [episode_seed(seed, i) for i in indices]
    generator = policy_generator(agent, seeds[0], sample)
    outcomes = run_agent(agent, tokenizer, envs, seeds, family, guidance, observe, generator)
    codes, actions, effector, positions, episodes = [], [], [], [], []
    for steps, outcome in zip(frames, outcomes, strict=True):
        episodes.append({"seed": outcome["seed"], "family": family, "instruction": steps[0][1]["instruction"],
                         "start": len(actions), "length": len(steps), "success": outcome["success"],
                         "relabelled": True})  # fmt: skip
        for frame, info in steps:
            codes.append(frame)
            actions.append(expert_bins(info))
            effector.append(info["effector"])
            positions.append(positions_of(info))
    write_shard(out, k, episodes, np.stack(codes).astype(np.uint16), actions, effector, positions)
