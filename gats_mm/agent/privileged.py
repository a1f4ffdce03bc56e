"""Privileged state: what the simulator knows and the agent must otherwise read.

A diagnostic, not the paper's recipe. An agent built with ``privileged`` parts gets at every step
a linear map of them added to each of its action-input tokens, as proprioception is
(:meth:`gats_mm.agent.policy.Agent.action_inputs`). In training they come from the
demonstrations' recorded positions (``gats-mm agent add-positions``), in a rollout from the
simulator's state (``info``). So the agent is told part by part what it would otherwise have to
perceive, and the closed loop says how much each part is worth:

- ``named``: the (x, y) of the block the instruction names first;
- ``goal``: where the expert takes it (:func:`gats_mm.agent.expert.goal_point`);
- ``reference``: the (x, y) of the block it names second (zeros when it names one);
- ``family``: the instruction's family, one-hot over :data:`gats_mm.world.language.FAMILIES`.

:class:`StateHead` is a second way in for the told state: an MLP of it and the effector's
position whose action logits are added to the action head's, for a policy that must turn exact
positions into exact pushes (``gats-mm train agent --state-head``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gats_mm.agent.demos import positions_of
from gats_mm.world.language import FAMILIES

PARTS = ("named", "goal", "reference", "family")
WIDTHS = {"named": 2, "goal": 2, "reference": 2, "family": len(FAMILIES)}
POINTS = ("named", "goal", "reference")  # the parts that are (x, y) points on the table


def check(parts: Sequence[str]) -> tuple[str, ...]:
    """``parts`` in :data:`PARTS` order; an unknown or repeated name is an error."""
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        raise ValueError(f"unknown privileged parts {unknown}; choose from {list(PARTS)}")
    if len(set(parts)) != len(parts):
        raise ValueError(f"privileged parts repeat: {list(parts)}")
    return tuple(p for p in PARTS if p in parts)


def width(parts: Sequence[str]) -> int:
    """The width of :func:`encode`'s output for ``parts``."""
    return sum(WIDTHS[p] for p in check(parts))


def encode(parts: Sequence[str], named: Tensor, goal: Tensor, reference: Tensor, family: Tensor) -> Tensor:
    """named, goal, reference: float [..., 2] (reference NaN where the instruction names one
    block); family: long [...] indices into FAMILIES -> float [..., width(parts)], the told parts
    concatenated in :data:`PARTS` order."""
    values = {
        "named": named,
        "goal": goal,
        "reference": torch.nan_to_num(reference, nan=0.0),
        "family": F.one_hot(family, len(FAMILIES)).to(named.dtype),
    }
    return torch.cat([values[p] for p in check(parts)], dim=-1)


def from_infos(parts: Sequence[str], infos: Sequence[dict], device: torch.device | str = "cpu") -> Tensor:
    """The told parts of each environment's state (``TableEnv``'s ``info``) -> float [B, width]."""
    named, goal, reference = (
        torch.tensor(np.asarray(rows, dtype=np.float32), device=device)
        for rows in zip(*map(positions_of, infos), strict=True)
    )
    family = torch.tensor([FAMILIES.index(info["family"]) for info in infos], device=device)
    return encode(parts, named, goal, reference, family)


class StateHead(nn.Module):
    """Action logits from a step's told state and effector position alone (not the paper's
    recipe): an MLP (two hidden layers of ``hidden``, GELU) of the told parts, the effector's
    (x, y) and the offsets a push is planned from, each told point less the effector's position
    and the goal less the named block's. Its last layer starts at zero, so a fresh head changes
    no logits until trained. The agent adds its logits to the action head's in both of guidance's
    passes, so guidance leaves them as they are (:class:`gats_mm.agent.policy.Agent`).

    Args:
        parts: the told parts (:data:`PARTS`). effector: whether it reads the effector's position
            (the agent's proprioception). hidden: hidden width. bins: action bins per axis.
    """

    def __init__(self, parts: Sequence[str], effector: bool, hidden: int, bins: int):
        super().__init__()
        self.parts, self.hidden, self.bins = check(parts), hidden, bins
        points = [p for p in POINTS if p in self.parts]
        offsets = len(points) * effector + ("named" in points and "goal" in points)
        inputs = 2 * effector + width(self.parts) + 2 * offsets
        if not inputs:
            raise ValueError("a state head reads the told state or the effector's position: it has neither")
        self.mlp = nn.Sequential(
            nn.Linear(inputs, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, 2 * bins)
        )
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def features(self, effector: Tensor | None, state: Tensor | None) -> Tensor:
        """effector [..., 2] (None without), state [..., width(parts)] (None without) -> the
        MLP's inputs [..., F]."""
        values = [] if effector is None else [effector]
        if state is not None:
            values.append(state)
            at = dict(zip(self.parts, state.split([WIDTHS[p] for p in self.parts], dim=-1), strict=True))
            if effector is not None:
                values += [at[p] - effector for p in POINTS if p in at]
            if "named" in at and "goal" in at:
                values.append(at["goal"] - at["named"])
        return torch.cat(values, dim=-1)

    def forward(self, effector: Tensor | None, state: Tensor | None) -> Tensor:
        """effector [..., 2], state [..., P] (as :meth:`features`) -> logits [..., 2, bins]."""
        return self.mlp(self.features(effector, state)).unflatten(-1, (2, self.bins))
