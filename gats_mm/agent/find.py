"""Finding the named block: a perception target for training the agent (section 4.2).

To act, the agent must find in its frame the block its instruction names (by colour and shape)
and read where it is; behaviour cloning alone teaches that search slowly once four blocks share
the table (``docs/agent.md``). This target supervises it directly and densely: from the camera
stream's activations as the last GATS layer gathers them, one logit per patch, trained with
cross-entropy against the patches the named block covers (its position from the simulator,
``Demos.named``); and from the action stream's final states, the block's position bins. The
last GATS layer's action queries then only need to find patches the layers below have marked, a
fixed query like the one that reads the effector. With ``goal`` (``train agent --find-goal``)
the action stream also reads out the position bins of where the block is to go (``Demos.goal``,
the expert's target point): the cell, the direction or the side of the reference block the
instruction names, turned into a point of the table. With ``reference`` (``--find-reference``)
it finds the instruction's second block as well, the reference of block2block,
block2block_relative_location and separate_blocks instructions (``Demos.reference``; NaN, and
not trained on, where the instruction names one block): patches and position bins, as for the
named block. A training aid, not the paper's recipe: its weight (``train agent --find-weight``)
is 0 by default.

The keypoint (``train agent --keypoint``) makes the patch read-out part of the policy: where it
marks the block, a soft-argmax of the patches round the likeliest one (:func:`keypoint`), is fed
to the action stream (:class:`gats_mm.agent.policy.Agent`). The marked patches locate the block
far more precisely than the action stream's own read of them (``benchmarks/agent_perception.py``).

Geometry: the top camera is orthographic over the table [-1, 1]^2 (``docs/world.md``); patch
(r, c) of a G x G frame (row-major, row 0 at y = +1) is centred at x = (2c + 1) / G - 1,
y = 1 - (2r + 1) / G.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gats_mm.world.scene import EFFECTOR_RADIUS

RADIUS = 0.2  # table units: every block fits in a circle of this radius (docs/world.md)
KEYPOINT_RADIUS = 0.3  # a block's radius and about one patch (2 / 16) beyond it: docs/history.md, "The finder"


def patch_centres(grid: int) -> Tensor:
    """(x, y) of the centres of a ``grid`` x ``grid`` frame's patches, row-major: [grid^2, 2]."""
    centre = (2 * torch.arange(grid, dtype=torch.float32) + 1) / grid
    y, x = torch.meshgrid(1 - centre, centre - 1, indexing="ij")
    return torch.stack([x, y], dim=-1).flatten(0, 1)


def find_target(named: Tensor, grid: int, radius: float = RADIUS) -> Tensor:
    """named [..., 2] block positions -> [..., grid^2]: uniform over the patches whose centre lies
    within ``radius`` of the block's, and always on the nearest patch (a block at the edge)."""
    distance = torch.cdist(named.reshape(-1, 2).float(), patch_centres(grid).to(named.device))  # [n, G^2]
    covered = distance < radius
    covered[torch.arange(len(distance)), distance.argmin(dim=1)] = True
    target = covered.float()
    return (target / target.sum(dim=1, keepdim=True)).view(*named.shape[:-1], grid * grid)


def find_hits(logits: Tensor, named: Tensor, keep: Tensor) -> Tensor:
    """How many of the frames ``keep`` [B, W] selects have their likeliest patch (logits
    [B, W, N]) on the block at ``named`` [B, W, 2] (:func:`find_target`): an int64 scalar."""
    target = find_target(named[keep], round(logits.shape[-1] ** 0.5))
    return (target.gather(1, logits[keep].argmax(-1, keepdim=True)) > 0).sum()


def find_loss(logits: Tensor, named: Tensor, keep: Tensor, reduction: str = "mean") -> Tensor:
    """Cross-entropy of the patch distribution softmax(logits) against :func:`find_target`,
    mean (or, ``reduction="sum"``, sum) over the frames ``keep`` selects; 0 when it selects none.
    logits [B, W, N] (N = G^2 patches), named [B, W, 2], keep [B, W] bool (valid steps whose
    instruction was not dropped)."""
    target = find_target(named[keep], round(logits.shape[-1] ** 0.5))
    total = -(target * F.log_softmax(logits[keep].float(), dim=-1)).sum()
    return total if reduction == "sum" else total / max(len(target), 1)


def covered_by_effector(effector: Tensor, grid: int) -> Tensor:
    """effector [..., 2] table (x, y) -> bool [..., grid^2]: the patches of a ``grid`` x ``grid``
    frame that the effector's disc may overlap, those whose centre lies within its radius and
    half a patch's diagonal of its centre."""
    reach = EFFECTOR_RADIUS + 2**0.5 / grid
    centres = patch_centres(grid).to(effector.device)
    return (effector.float()[..., None, :] - centres).square().sum(-1) < reach**2


def keypoint(logits: Tensor, radius: float = KEYPOINT_RADIUS, exclude: Tensor | None = None) -> Tensor:
    """Where the patch logits [..., G^2] mark their block: [..., 2] table (x, y), the mean of the
    patch centres weighted by softmax(logits) over the patches within ``radius`` of the likeliest
    one (a spatial soft-argmax, Levine et al. 2016, kept to one block: the mass the softmax
    leaves on other blocks would pull a plain soft-argmax towards them). Differentiable in the
    weights; which patches count is not. ``exclude`` (bool [..., G^2], e.g.
    :func:`covered_by_effector`) takes patches out of the search; at least one must stay."""
    if exclude is not None:
        logits = logits.masked_fill(exclude, float("-inf"))
    centres = patch_centres(round(logits.shape[-1] ** 0.5)).to(logits.device)  # [G^2, 2]
    near = (centres[logits.argmax(-1)][..., None, :] - centres).square().sum(-1) < radius**2  # [..., G^2]
    weights = logits.float().masked_fill(~near, float("-inf")).softmax(-1)
    return (weights @ centres).to(logits.dtype)


def position_bins(named: Tensor, bins: int) -> Tensor:
    """named [..., 2] table positions -> int64 [..., 2]: ``bins`` equal bins per axis over [-1, 1]."""
    return ((named + 1) / 2 * (bins - 1)).round().clamp(0, bins - 1).long()


def locate_loss(logits: Tensor, position: Tensor, keep: Tensor, reduction: str = "mean") -> Tensor:
    """Cross-entropy of one read-out's position bins, mean (or, ``reduction="sum"``, sum) over
    both axes of the frames ``keep`` selects; 0 when it selects none. logits [B, W, 2, bins],
    position [B, W, 2] (the named block's or its goal's), keep [B, W] bool."""
    bins = position_bins(position[keep], logits.shape[-1]).flatten()
    total = F.cross_entropy(logits[keep].flatten(0, 1).float(), bins, reduction="sum")
    return total if reduction == "sum" else total / max(len(bins), 1)


class Found(NamedTuple):
    """The finder's logits: patches [B, W, G^2]; located and aimed (None without a goal
    read-out) [B, W, 2, bins], the named block's and its goal's position bins; reference_patches
    [B, W, G^2] and reference_located [B, W, 2, bins] (None without reference read-outs), the
    instruction's second block's."""

    patches: Tensor
    located: Tensor
    aimed: Tensor | None = None
    reference_patches: Tensor | None = None
    reference_located: Tensor | None = None


class Finder(nn.Module):
    """The read-outs of the named block: ``patches`` (vision width -> 1), a logit per patch of
    the top camera's activations as the last GATS layer gathers them; ``locate`` (action width
    -> 2 x bins), its position bins from the mean of the step's final action states, the input
    of the action head: the action stream must hold where the block is, not only GATS's vision
    side; with ``goal``, ``aim`` (action width -> 2 x bins), the bins of its goal's position;
    with ``reference``, ``reference_patches`` and ``reference_locate``, shaped as ``patches`` and
    ``locate``, for the instruction's second block.

    The patch read-outs' biases are not trained: one bias shifts every patch's logit alike, which
    the softmax over the patches ignores, so its gradient is zero up to rounding, and Adam, which
    divides a gradient by its own scale, would step it by the learning rate on that rounding alone.
    """

    def __init__(self, vision_width: int, action_width: int, bins: int, goal: bool = False, reference: bool = False):
        super().__init__()
        if bins < 2:
            raise ValueError(f"the finder's position bins must be >= 2 per axis, got {bins}")
        self.patches = _patch_logits(vision_width)
        self.locate = nn.Linear(action_width, 2 * bins)
        self.aim: nn.Linear | None = None
        self.reference_patches: nn.Linear | None = None
        self.reference_locate: nn.Linear | None = None
        if goal:
            self.add_goal()
        if reference:
            self.add_reference()

    @property
    def bins(self) -> int:
        """Position bins per axis of the read-outs."""
        return self.locate.out_features // 2

    def add_goal(self) -> None:
        """Give the finder a fresh goal read-out (``aim``), shaped as ``locate``."""
        self.aim = nn.Linear(self.locate.in_features, self.locate.out_features)

    def add_reference(self) -> None:
        """Give the finder fresh read-outs of the reference block, shaped as ``patches`` and ``locate``."""
        self.reference_patches = _patch_logits(self.patches.in_features)
        self.reference_locate = nn.Linear(self.locate.in_features, self.locate.out_features)

    def forward(self, patches: Tensor, states: Tensor) -> Found:
        """patches [B, W, G^2, vision width]: the top camera's activations as the last GATS layer
        gathers them; states [B, W, action width]: the step's mean final action states."""
        bins = self.bins
        found = Found(self.patches(patches).squeeze(-1), self.locate(states).unflatten(-1, (2, bins)))
        if self.aim is not None:
            found = found._replace(aimed=self.aim(states).unflatten(-1, (2, bins)))
        if self.reference_patches is not None:
            found = found._replace(
                reference_patches=self.reference_patches(patches).squeeze(-1),
                reference_located=self.reference_locate(states).unflatten(-1, (2, bins)),
            )
        return found


def _patch_logits(width: int) -> nn.Linear:
    """width -> 1 logit per patch, its bias frozen (:class:`Finder`)."""
    linear = nn.Linear(width, 1)
    linear.bias.requires_grad_(False)
    return linear
