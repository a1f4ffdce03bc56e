"""Success of the five instruction families, judged from simulator state (paper section 4.1).

Language-Table's rewards (Lynch et al. 2022) compare block positions against distance
thresholds; ours are the same kind, scaled to this table (table units: the table is [-1, 1]^2,
blocks fit in a circle of ``BLOCK_RADIUS`` = 0.2, grid cells are 2/3 wide). For a goal whose
blocks are a (pushed) and b (reference), with start positions a0, b0 and current ones a, b:

- ``block2block``: |a - b| < ``TOUCH`` = 2 * BLOCK_RADIUS + 0.1 = 0.5 (the blocks touch, or
  nearly: shapes smaller than their circle touch from 0.28 on).
- ``block2absolutelocation``: |a - c| < ``LOCATION_TOLERANCE`` = 0.25, c the target cell's
  centre (cell half-width 1/3).
- ``block2relativelocation``: |a - t| < LOCATION_TOLERANCE, t = a0 moved one cell (2/3 along
  each axis the direction names; diagonals move both), clipped to [-0.8, 0.8]^2 so a block
  would stay on the table: "about one cell that way, little sideways drift".
- ``block2block_relative_location``: a within ``SIDE_TOLERANCE`` = 0.2 of the segment from
  b + 0.5 * ``SIDE_OFFSET`` * s to b + 1.1 * SIDE_OFFSET * s, s the unit vector of the side and
  SIDE_OFFSET = 0.5 (Language-Table's 0.5x-1.1x segment around the offset point), and b no
  farther than ``DRAGGED`` = 0.25 from b0 (the reference block was not dragged there).
- ``separate_blocks``: |a - b| >= |a0 - b0| + ``SEPARATION`` = 0.4 (two block radii farther
  apart than at the start).

Every family fails while any block's centre is off the table (outside [-1, 1]^2).
"""

from __future__ import annotations

import numpy as np

from gats_mm.world.description import BLOCK_RADIUS, CELL_NAMES, Scene
from gats_mm.world.language import DIRECTION_STEPS, ROW_COLUMN, Goal

TOUCH = 2 * BLOCK_RADIUS + 0.1
LOCATION_TOLERANCE = 0.25
SIDE_OFFSET = 0.5
SIDE_TOLERANCE = 0.2
DRAGGED = 0.25
SEPARATION = 0.4
CELL_WIDTH = 2 / 3
REACH = 1 - BLOCK_RADIUS  # block centres kept within [-REACH, REACH]^2 by relative targets
SIDES = {"left": (-1.0, 0.0), "right": (1.0, 0.0), "top": (0.0, 1.0), "bottom": (0.0, -1.0)}


def position(scene: Scene, block: tuple[str, str]) -> np.ndarray:
    """The (x, y) of the block with this (colour, shape), float [2]."""
    for b in scene.blocks:
        if (b.color, b.shape) == block:
            return np.array([b.x, b.y])
    raise ValueError(f"no {' '.join(block)} in the scene")


def cell_centre(cell: str) -> np.ndarray:
    """The centre of a grid cell (a name of ``CELL_NAMES``), float [2]."""
    if cell not in CELL_NAMES:
        raise ValueError(f"unknown cell {cell!r}")
    row, column = ROW_COLUMN[cell]
    return np.array([(column - 1) * CELL_WIDTH, (1 - row) * CELL_WIDTH])


def relative_target(direction: str, start: np.ndarray) -> np.ndarray:
    """Where block2relativelocation wants a block that started at ``start`` [2]: one cell on."""
    row, column = DIRECTION_STEPS[direction]
    return np.clip(start + CELL_WIDTH * np.array([column, -row]), -REACH, REACH)


def side_point(side: str, reference: np.ndarray, fraction: float = 1.0) -> np.ndarray:
    """The point ``fraction`` x SIDE_OFFSET from ``reference`` [2] on ``side`` of it."""
    return reference + fraction * SIDE_OFFSET * np.array(SIDES[side])


def on_table(scene: Scene) -> bool:
    return all(abs(b.x) <= 1 and abs(b.y) <= 1 for b in scene.blocks)


def success(goal: Goal, start_scene: Scene, scene: Scene) -> bool:
    """Whether ``scene`` fulfils ``goal`` for an episode that began in ``start_scene``."""
    if not on_table(scene):
        return False
    a = position(scene, goal.blocks[0])
    if goal.family == "block2absolutelocation":
        return bool(np.linalg.norm(a - cell_centre(goal.target)) < LOCATION_TOLERANCE)
    if goal.family == "block2relativelocation":
        target = relative_target(goal.target, position(start_scene, goal.blocks[0]))
        return bool(np.linalg.norm(a - target) < LOCATION_TOLERANCE)
    b = position(scene, goal.blocks[1])
    if goal.family == "block2block":
        return bool(np.linalg.norm(a - b) < TOUCH)
    if goal.family == "separate_blocks":
        start = np.linalg.norm(position(start_scene, goal.blocks[0]) - position(start_scene, goal.blocks[1]))
        return bool(np.linalg.norm(a - b) >= start + SEPARATION)
    if goal.family == "block2block_relative_location":
        near, far = side_point(goal.target, b, 0.5), side_point(goal.target, b, 1.1)
        t = np.clip((a - near) @ (far - near) / ((far - near) @ (far - near)), 0, 1)
        dragged = np.linalg.norm(b - position(start_scene, goal.blocks[1]))
        return bool(np.linalg.norm(a - (near + t * (far - near))) < SIDE_TOLERANCE and dragged <= DRAGGED)
    raise ValueError(f"unknown task family {goal.family!r}")
