"""Evaluation in simulation (paper section 4.1: success over 100 episodes per task family).

Episodes are held out, from one of two splits that no demonstration draws from:

- ``val``, where recipes and checkpoints are chosen: the training colour x shape combinations;
  episode i of every family starts from environment seed ``1_000_000 * seed + i``, so each
  family is scored on the same scenes.
- ``test``, sealed: run once per shipped model. Every episode has its own scene (episode i of
  the f-th family starts from seed ``1_000_000 * seed + 100_000 * f + i``), its blocks drawn
  from all 36 combinations, so about half of the scenes hold a combination no training image
  holds; those are scored apart (``held_out_combination``).

The scripted expert on the same episodes is the baseline. The agent acts through
:meth:`gats_mm.agent.policy.Agent.rollout` (a session: language cached, one frame and the action
tokens per step) on a batch of environments stepped in lockstep; a finished episode leaves the
batch's actions unused.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from gats_mm.agent import expert as scripted
from gats_mm.agent import privileged as told
from gats_mm.agent.demos import Demos, positions_of
from gats_mm.agent.env import TableEnv
from gats_mm.agent.find import RADIUS
from gats_mm.agent.policy import Agent
from gats_mm.agent.train import Episodes, trainable, validation
from gats_mm.models.vq import VQTokenizer
from gats_mm.world.splits import has_heldout

EVAL_SPLIT = "val"
EVAL_SPLITS = ("val", "test")
MAX_TEST_EPISODES = 100_000  # per family: the test split's families take disjoint seed ranges


def held_out_seed(seed: int, index: int, split: str = EVAL_SPLIT, family_index: int = 0) -> int:
    """The environment seed of held-out episode ``index`` of an evaluation with ``seed``: on
    ``val`` the same for every family, on ``test`` each family's own."""
    if split == "test":
        return 1_000_000 * seed + MAX_TEST_EPISODES * family_index + index
    return 1_000_000 * seed + index


def frame_codes(vq: VQTokenizer, frames: Sequence[np.ndarray], device: torch.device | str = "cpu") -> torch.Tensor:
    """uint8 frames [H, W, 3] each -> VQ codes [B, h * w]."""
    images = torch.from_numpy(np.stack(frames)).to(device)
    return vq.encode(images).flatten(1)


def proprioception(effector: Sequence[tuple[float, float]], device: torch.device | str = "cpu") -> torch.Tensor:
    """The effector's (x, y) of each environment (``info["effector"]``) -> float [B, 2]."""
    return torch.tensor(effector, dtype=torch.float32, device=device)


def privileged_state(agent: Agent, infos: Sequence[dict], device: torch.device | str = "cpu") -> torch.Tensor | None:
    """What an agent built with ``privileged`` parts is told of each environment's state (``info``)
    -> float [B, P] (:mod:`gats_mm.agent.privileged`); None for an agent told nothing, and for
    one with a goal estimator, which its rollout tells instead (:mod:`gats_mm.agent.goal`)."""
    if not agent.privileged_parts or agent.goal_estimator is not None:
        return None
    return told.from_infos(agent.privileged_parts, infos, device)


def policy_generator(agent: Agent, seed: int, sample: bool = True) -> torch.Generator | None:
    """What draws a batch's actions from the policy, seeded by ``seed``; None (the likeliest
    bins) when not ``sample``."""
    return torch.Generator(next(agent.parameters()).device).manual_seed(seed) if sample else None


def run_agent(
    agent: Agent,
    vq: VQTokenizer,
    envs: Sequence[TableEnv],
    seeds: Sequence[int],
    family: str,
    guidance: float,
    observe: Callable[[int, dict[str, torch.Tensor], dict], None] | None = None,
    generator: torch.Generator | None = None,
) -> list[dict]:
    """One batch of episodes, env i from seed ``seeds[i]``: [{success, steps, seed, goal,
    start_scene, scene, marked}] per episode (``scene``: the blocks at its end; ``marked``: at
    how many of its steps the named block's position the rollout perceived and told the policy,
    ``Rollout.named``, lay on the block, within ``RADIUS`` of its centre in the simulator;
    None for an agent that perceives no named block). ``observe(i, codes,
    info)``, when given, is called at every step for each environment still running, before it
    acts: codes {camera: [frame_tokens]} the agent reads, ``info`` the state it acts in
    (:mod:`gats_mm.agent.dagger` records them). With a ``generator`` each action is sampled from
    the policy, else its most likely bins are taken."""
    device = next(agent.parameters()).device
    starts = [env.reset(seed=s, options={"family": family}) for env, s in zip(envs, seeds, strict=True)]
    observations = [obs for obs, _ in starts]
    infos = [info for _, info in starts]
    text, mask = agent.tokenize([info["instruction"] for info in infos])
    rollout = agent.rollout(text.to(device), mask.to(device), guidance)
    done = [None] * len(observations)
    marked = [0] * len(observations)
    while not all(done):
        frames = {c: frame_codes(vq, [o[c] for o in observations], device) for c in agent.cameras}
        if observe is not None:
            for i in (i for i, d in enumerate(done) if d is None):
                observe(i, {c: codes[i] for c, codes in frames.items()}, infos[i])
        effector = proprioception([info["effector"] for info in infos], device)
        bins = rollout.act(frames, effector, generator, privileged_state(agent, infos, device)).cpu().numpy()
        perceived = None if rollout.named is None else rollout.named.cpu().numpy()
        for i, env in enumerate(envs):
            if done[i] is None:
                if perceived is not None:
                    marked[i] += bool(np.hypot(*(perceived[i] - positions_of(infos[i])[0])) < RADIUS)
                observations[i], _, terminated, truncated, info = env.step_bins(bins[i])
                infos[i] = info
                if terminated or truncated:
                    done[i] = {"success": bool(info["success"]), "steps": info["step"], "seed": info["seed"]}
                    done[i] |= {key: info[key] for key in ("goal", "start_scene", "scene")}
                    done[i]["marked"] = marked[i] if perceived is not None else None
    return done


def run_state_policy(
    envs: Sequence[TableEnv], seeds: Sequence[int], family: str, act: Callable[[dict], np.ndarray]
) -> list[dict]:
    """A policy of the simulator's state, ``act(info) -> bins int [2]``, on the same episodes as
    :func:`run_agent` (outcomes as its); the environments are stepped one after the other."""
    results = []
    for env, s in zip(envs, seeds, strict=True):
        _, info = env.reset(seed=s, options={"family": family})
        while True:
            _, _, terminated, truncated, info = env.step_bins(act(info))
            if terminated or truncated:
                results.append({"success": bool(info["success"]), "steps": info["step"], "seed": s})
                results[-1] |= {key: info[key] for key in ("goal", "start_scene", "scene")}
                break
    return results


def run_expert(envs: Sequence[TableEnv], seeds: Sequence[int], family: str) -> list[dict]:
    """The scripted expert on the same episodes (outcomes as :func:`run_agent`'s)."""
    return run_state_policy(envs, seeds, family, expert_bins)


def expert_bins(info: dict) -> np.ndarray:
    """The scripted expert's next action for an environment's ``info``: bins int [2]."""
    return scripted.act(info["goal"], info["start_scene"], info["scene"], info["effector"])


def evaluate_agent(
    agent: Agent,
    vq: VQTokenizer,
    episodes_per_family: int = 100,
    guidance: float = 0.5,
    seed: int = 0,
    batch_size: int = 25,
    expert: bool = True,
    families: Sequence[str] | None = None,
    progress: bool = True,
    blocks: int = 4,
    sample: bool = True,
    split: str = EVAL_SPLIT,
) -> dict:
    """Success per family and its mean for ``agent`` (and the expert on the same episodes) on
    ``split`` (``val`` or ``test``, see the module's docstring).
    ``sample``: draw each action from the policy π = softmax(l_c + λ (l_c - l_u)) (section 4.2),
    seeded by each batch's first episode; False takes its most likely bins instead.

    Returns ``mean_success``, its ``standard_error`` (of a mean of independent episodes; on
    ``val`` the families share their scenes, so it understates the spread there), ``per_family``,
    ``episodes``, ``held_out_combination`` and ``training_combinations`` (``{"episodes",
    "success"}`` over the episodes whose start holds a held-out combination, and the rest),
    ``expert_mean_success`` (None without ``expert``), with ``guidance``, ``sample``, ``seed``,
    ``split``, ``mean_steps``, ``blocks`` (per scene), ``expert_per_family`` and, for an agent
    that perceives the named block at every step, ``named_marked`` (the fraction of all
    episodes' steps at which its mark lay on the block, :func:`run_agent`) and
    ``named_marked_per_family`` (else None), and ``mask_effector`` (whether its marks skip the
    effector's patches, :class:`gats_mm.agent.policy.Agent`).
    """
    if episodes_per_family < 1 or batch_size < 1:
        raise ValueError("--episodes-per-family and --batch-size must be >= 1")
    if split not in EVAL_SPLITS:
        raise ValueError(f"the agent is evaluated on {' or '.join(EVAL_SPLITS)}, not {split!r}")
    if split == "test" and episodes_per_family > MAX_TEST_EPISODES:
        raise ValueError(f"--episodes-per-family is at most {MAX_TEST_EPISODES} on the test split")
    agent.eval()
    count = min(batch_size, episodes_per_family)
    envs = [TableEnv(blocks=blocks, cameras=agent.cameras, split=split) for _ in range(count)]
    every_family = envs[0].families
    families = tuple(families or every_family)
    per_family, expert_per_family, steps, marked, episodes = {}, {}, [], {}, []
    bar = tqdm(total=len(families) * episodes_per_family, unit="episode", disable=not progress)
    try:
        for family in families:
            outcomes, baseline = [], []
            for first in range(0, episodes_per_family, len(envs)):
                indices = range(first, min(first + len(envs), episodes_per_family))
                seeds = [held_out_seed(seed, i, split, every_family.index(family)) for i in indices]
                generator = policy_generator(agent, seeds[0], sample)
                batch = run_agent(agent, vq, envs[: len(seeds)], seeds, family, guidance, generator=generator)
                outcomes += batch
                if expert:
                    baseline += run_expert(envs[: len(seeds)], seeds, family)
                bar.update(len(seeds))
            per_family[family] = _rate(outcomes)
            episodes += outcomes
            if outcomes[0]["marked"] is not None:
                marked[family] = (sum(o["marked"] for o in outcomes), sum(o["steps"] for o in outcomes))
            steps += [o["steps"] for o in outcomes]
            if expert:
                expert_per_family[family] = _rate(baseline)
    finally:
        bar.close()
        for env in envs:
            env.close()
    mean = float(np.mean(list(per_family.values())))
    held_out = [has_heldout(o["start_scene"]) for o in episodes]
    return {
        "mean_success": mean,
        "standard_error": float(np.sqrt(mean * (1 - mean) / len(episodes))),
        "per_family": per_family,
        "episodes": len(episodes),
        "held_out_combination": _subset(episodes, held_out, True),
        "training_combinations": _subset(episodes, held_out, False),
        "expert_mean_success": float(np.mean(list(expert_per_family.values()))) if expert else None,
        "expert_per_family": expert_per_family if expert else None,
        "guidance": guidance,
        "sample": sample,
        "seed": seed,
        "split": split,
        "blocks": blocks,
        "mean_steps": float(np.mean(steps)),
        "named_marked": sum(h for h, _ in marked.values()) / sum(n for _, n in marked.values()) if marked else None,
        "named_marked_per_family": {f: h / n for f, (h, n) in marked.items()} if marked else None,
        "mask_effector": agent.mask_effector,
    }


def _rate(outcomes: list[dict]) -> float:
    return sum(o["success"] for o in outcomes) / len(outcomes)


def _subset(outcomes: list[dict], flags: list[bool], flag: bool) -> dict:
    """{"episodes", "success"} over the outcomes whose flag is ``flag`` (success None if none)."""
    chosen = [o for o, f in zip(outcomes, flags, strict=True) if f == flag]
    return {"episodes": len(chosen), "success": _rate(chosen) if chosen else None}


def finder_hits(agent: Agent, folder: str | Path, last: int | None = None, batch_size: int = 64) -> dict:
    """The finder on recorded frames: how often its likeliest patch lies on the named block
    (``named_hit``) and on the reference block (``reference_hit``, over the frames whose
    instruction names one; None without that read-out) in the frames of a demonstrations or
    views folder (:mod:`gats_mm.agent.views`), each frame alone and, for an agent told a state,
    told zeros, as :meth:`Agent.perceive` runs it. ``last``: only the folder's last episodes that
    training would use (successful or relabelled; None: all of them). Also ``frames`` and
    ``episodes``, the counts scored."""
    if agent.finder is None:
        raise ValueError("this agent has no finder to score (train it with --find-weight)")
    demos = Demos(folder)
    episodes = [e for e in demos.episodes if trainable(e)]
    if last is not None:
        if last < 1:
            raise ValueError(f"--last must be >= 1, got {last}")
        episodes = episodes[-last:]
    if not episodes:
        raise ValueError(f"{folder} holds no successful or relabelled episodes to score")
    chunks = Episodes(demos, episodes, agent.cameras, 1, agent.tokenize).chunks(batch_size)
    hits = validation(agent, chunks, find=True, untold=agent.privileged is not None)
    prefix = "val_untold_" if agent.privileged is not None else "val_"
    agent.eval()  # validation leaves it training
    return {
        "named_hit": hits[prefix + "find_hit"],
        "reference_hit": hits.get(prefix + "reference_find_hit"),
        "frames": sum(int(c.valid.sum()) for c in chunks),
        "episodes": len(episodes),
    }
