"""Privileged state: what the simulator knows and the agent must otherwise read (issue 7).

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
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from gats_mm.agent.demos import positions_of
from gats_mm.world.language import FAMILIES

PARTS = ("named", "goal", "reference", "family")
WIDTHS = {"named": 2, "goal": 2, "reference": 2, "family": len(FAMILIES)}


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
