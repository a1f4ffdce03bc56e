"""Estimating the goal: where the instruction sends the named block.

Told the expert's goal point and the named block's position, the agent learns as fast as told
the whole state; told where the blocks are but not the goal, hardly faster than told nothing
(``docs/history.md``, "The finder"). What the behaviour-cloned agent fails to read is the
goal: a cell of the table, a direction from where the block started, a side of a second block,
a touch or a separation, each turned into a point. The :class:`GoalEstimator` computes that
point from what the agent has: the instruction, as the frozen language model reads it, and
where the two blocks it names stand at the episode's first step, as the agent's own finder
marks them (:func:`gats_mm.agent.find.keypoint`). An agent built with it is told that
estimate, held for the episode, where a privileged agent is told the simulator's goal
(:meth:`gats_mm.agent.policy.Agent.estimate_goal`, :class:`gats_mm.agent.policy.Rollout`).

A module of our own, not the paper's recipe, trained apart from the policy by regression
(:func:`train_goal`): inputs the simulator's positions of the two blocks at the first step,
target the expert's goal there (:func:`gats_mm.agent.demos.positions_of`). Its training starts
are drawn from the training split's episodes, as many as wanted, since a start costs a reset of
the physics and no frame (:meth:`Starts.drawn`); it is checked on a demonstrations folder's
first frames, through the finder (:func:`goal_errors`). The expert's goal moves little within an
episode: a cell, and the side of a reference block that stays put, do not move, a direction is
taken from the start, and a separation's target moves along the push.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

FREQUENCIES = (1.0, 2.0, 4.0, 8.0)  # of the positions' Fourier features, in cycles per table width (2)


def pooled(states: Tensor, mask: Tensor) -> Tensor:
    """The instruction's language-model states [B, L, D] and mask [B, L] -> [B, 2D]: their mean
    over the real tokens beside the last real token's (a causal model's summary)."""
    weights = mask.to(states.dtype)[..., None]
    mean = (states * weights).sum(1) / weights.sum(1).clamp(min=1)
    last = states[torch.arange(len(states), device=states.device), mask.long().cumsum(1).argmax(1)]
    return torch.cat([mean, last], dim=-1)


def geometry(named: Tensor, reference: Tensor) -> Tensor:
    """The two blocks' positions [B, 2] each -> features [B, 4 (2 len(FREQUENCIES) + 1) + 5]:
    both positions with their Fourier features, their difference, and the difference's
    length and direction (what touching, sides and separating are made of)."""
    difference = named - reference
    length = difference.norm(dim=-1, keepdim=True)
    points = torch.cat([named, reference], dim=-1)
    angles = math.pi * points[..., None] * points.new_tensor(FREQUENCIES)
    return torch.cat(
        [
            points,
            difference,
            angles.sin().flatten(-2),
            angles.cos().flatten(-2),
            length,
            difference / length.clamp(min=1e-3),
        ],
        dim=-1,
    )


class GoalEstimator(nn.Module):
    """(instruction, named block, reference block) -> the goal point (x, y) on the table.

    Args:
        text_width: the language model's width D. width: the hidden width of the MLP.
    """

    def __init__(self, text_width: int, width: int = 256):
        super().__init__()
        self.width = width
        features = geometry(torch.zeros(1, 2), torch.ones(1, 2)).shape[-1]
        self.text = nn.Linear(2 * text_width, width)
        self.mlp = nn.Sequential(
            nn.Linear(width + features, width), nn.GELU(), nn.Linear(width, width), nn.GELU(), nn.Linear(width, 2)
        )

    def forward(self, summary: Tensor, named: Tensor, reference: Tensor) -> Tensor:
        """summary [B, 2D]: :func:`pooled` over the frozen LM's final states over the instruction;
        named, reference [B, 2] where the blocks the instruction names stand (a reference is read
        and ignored where the instruction names one block) -> goal [B, 2]."""
        text = nn.functional.gelu(self.text(summary))
        return self.mlp(torch.cat([text, geometry(named, reference)], dim=-1))


class Starts:
    """Episodes' first steps, as :func:`train_goal` learns from them: ``texts`` (the
    instructions), ``families``, and float [E, 2] the ``named`` block, the ``reference`` block
    (NaN where there is none) and the expert's ``goal``; from a demonstrations folder also
    ``codes`` int64 [E, cameras, frame_tokens] the first frames and the ``effector`` [E, 2]."""

    def __init__(self, texts, families, named, reference, goal, codes=None, effector=None):
        self.texts, self.families = list(texts), list(families)
        self.named, self.reference, self.goal = named, reference, goal
        self.codes, self.effector = codes, effector

    @classmethod
    def recorded(cls, demos, episodes: Sequence[dict]) -> Starts:
        """The first steps of ``episodes`` of a :class:`gats_mm.agent.demos.Demos`."""
        if demos.goal is None:
            raise ValueError("the goal estimator is checked on recorded positions; run `gats-mm agent add-positions`")
        rows = np.array([e["start"] for e in episodes])
        named, reference, goal, effector = (torch.from_numpy(a[rows]) for a in (demos.named, demos.reference,
                                            demos.goal, demos.effector))  # fmt: skip
        codes = torch.from_numpy(np.asarray(demos.codes[rows], dtype=np.int64))
        return cls([e["instruction"] for e in episodes], [e["family"] for e in episodes], named, reference, goal,
                   codes, effector)  # fmt: skip

    @classmethod
    def drawn(cls, n: int, seed: int, blocks: int = 4) -> Starts:
        """The first steps of ``n`` training-split episodes, the families taking turns, as
        ``gats-mm agent demos`` would start them with ``seed`` (no frames rendered)."""
        from gats_mm.agent.demos import episode_seed, positions_of
        from gats_mm.agent.env import TableEnv
        from gats_mm.world.language import FAMILIES

        env = TableEnv(blocks=blocks, cameras=(), split="train")
        texts, families, rows = [], [], []
        for i in range(n):
            _, info = env.reset(seed=episode_seed(seed, i), options={"family": FAMILIES[i % len(FAMILIES)]})
            texts.append(info["instruction"])
            families.append(info["family"])
            rows.append(positions_of(info))
        named, goal, reference = (torch.tensor(np.asarray(a, dtype=np.float32)) for a in zip(*rows, strict=True))
        return cls(texts, families, named, reference, goal)


@torch.no_grad()
def read_instructions(agent, texts: Sequence[str], batch_size: int = 256) -> Tensor:
    """The frozen LM's summaries of ``texts`` (:meth:`gats_mm.agent.policy.Agent.instruction_summary`): [E, 2D]."""
    batches = (agent.tokenize(list(texts[i : i + batch_size])) for i in range(0, len(texts), batch_size))
    return torch.cat([agent.instruction_summary(ids, mask) for ids, mask in batches])


def stand_ins(reference: Tensor, generator: torch.Generator) -> Tensor:
    """A reference [E, 2] with NaN rows (one-block instructions) replaced by uniform points of
    the table: at acting time the finder marks some block even there, so the estimator learns to
    ignore it from the instruction, not from a missing value."""
    drawn = torch.rand(reference.shape, generator=generator) * 2 - 1
    return torch.where(reference.isnan(), drawn, reference)


def train_goal(
    agent, starts: Starts, steps: int = 10000, batch_size: int = 256, lr: float = 1e-3, noise: float = 0.02,
    seed: int = 0, width: int = 256,
) -> GoalEstimator:  # fmt: skip
    """Give ``agent`` a fresh goal estimator (:meth:`gats_mm.agent.policy.Agent.add_goal_estimator`)
    and fit it to ``starts``: Adam on the squared distance to the expert's goal, ``lr``
    cosine-decayed over ``steps``, the positions jittered by Gaussian ``noise`` (table units;
    the finder's keypoints are about that far off, ``docs/history.md``, "The finder")."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    agent.add_goal_estimator(width)
    estimator = agent.goal_estimator.train()
    summaries = read_instructions(agent, starts.texts)
    optimizer = torch.optim.Adam(estimator.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    for _ in range(steps):
        rows = torch.randint(len(summaries), (batch_size,), generator=generator)
        named, reference = starts.named[rows], stand_ins(starts.reference[rows], generator)
        named, reference = (x + noise * torch.randn(x.shape, generator=generator) for x in (named, reference))
        loss = (estimator(summaries[rows], named, reference) - starts.goal[rows]).square().sum(-1).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
    return estimator.eval()


@torch.no_grad()
def goal_errors(agent, starts: Starts, cameras: Sequence[str], perceived: bool, batch_size: int = 64) -> Tensor:
    """Distances [E] from the agent's estimated goals to the expert's at the first steps of
    ``starts``: from their recorded positions, or, ``perceived``, from their first frames
    (recorded with ``cameras``) as acting estimates them (:meth:`gats_mm.agent.policy.Agent.estimate_goal`)."""
    estimates = []
    for i in range(0, len(starts.texts), batch_size):
        rows = slice(i, i + batch_size)
        if perceived:
            ids, mask = agent.tokenize(starts.texts[rows])
            frames = {c: starts.codes[rows, cameras.index(c)] for c in agent.cameras}
            effector = starts.effector[rows] if agent.proprioception is not None else None
            estimates.append(agent.estimate_goal(ids, mask, frames, effector)[0])
        else:
            reference = torch.nan_to_num(starts.reference[rows], nan=0.0)
            summary = read_instructions(agent, starts.texts[rows])
            estimates.append(agent.goal_estimator(summary, starts.named[rows], reference))
    return (torch.cat(estimates) - starts.goal).norm(dim=-1)


def summarize(errors: Tensor, families: Sequence[str]) -> dict:
    """Distances [E] -> their ``median``, ``mean`` and share ``within_0.1`` (well inside every
    family's tolerance), over all and ``per_family``, and the number of ``episodes``."""

    def stats(e: Tensor) -> dict:
        return {"median": e.median().item(), "mean": e.mean().item(), "within_0.1": (e < 0.1).float().mean().item()}

    per_family = {f: stats(errors[[g == f for g in families]]) for f in sorted(set(families))}
    return stats(errors) | {"per_family": per_family, "episodes": len(errors)}


def fit_goal_estimator(
    checkpoint: str | Path, demos: str | Path, out: str | Path, starts: int = 100_000, steps: int = 10000,
    batch_size: int = 256, seed: int = 1, held_out: int = 500,
) -> dict:  # fmt: skip
    """``gats-mm train goal``: load the agent at ``checkpoint`` (told the goal, or the named block
    and the goal, with the reference block's read-outs), fit a goal estimator on ``starts``
    first steps drawn with ``seed`` (:meth:`Starts.drawn`; the demonstrations are recorded with
    seed 0), save the agent with it at ``out``, and return its distances on the first steps of
    the last ``held_out`` successful episodes of ``demos`` (:func:`summarize`): from their
    recorded positions (``recorded``) and from their first frames as acting perceives them
    (``perceived``); with the settings."""
    from gats_mm.agent.demos import Demos
    from gats_mm.agent.policy import Agent

    if min(starts, steps, batch_size, held_out) < 1:
        raise ValueError("--starts, --steps, --batch-size and --held-out must be >= 1")
    agent = Agent.from_pretrained(checkpoint)
    agent.add_goal_estimator()  # refuses an agent it cannot stand in for, before the starts are drawn
    recorded = Demos(demos)
    held = Starts.recorded(recorded, [e for e in recorded.episodes if e["success"]][-held_out:])
    train_goal(agent, Starts.drawn(starts, seed, recorded.request["blocks"]), steps, batch_size, seed=seed)
    report = {
        name: summarize(goal_errors(agent, held, recorded.cameras, perceived), held.families)
        for name, perceived in (("recorded", False), ("perceived", True))
    }
    agent.save_pretrained(out)
    settings = {"checkpoint": str(checkpoint), "demos": str(demos), "starts": starts, "steps": steps, "seed": seed}
    return report | settings | {"batch_size": batch_size}
