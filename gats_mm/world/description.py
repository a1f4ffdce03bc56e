"""A scene's ground truth: which blocks lie where on the table (no rendering, no MuJoCo).

Table coordinates: the table is the square [-1, 1] x [-1, 1] in *table units*; x grows to the
right of the top-down image and y towards its top. The 3 x 3 grid of cells splits each axis in
thirds. Block centres in sampled scenes keep ``CELL_MARGIN`` away from every cell boundary, so
a block's cell is never ambiguous in an image.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np

COLORS = {  # name -> RGB in [0, 1], hues far apart so a colour survives compression
    "red": (0.85, 0.10, 0.10),
    "orange": (0.95, 0.50, 0.05),
    "yellow": (0.92, 0.85, 0.10),
    "green": (0.10, 0.65, 0.15),
    "blue": (0.10, 0.25, 0.90),
    "purple": (0.55, 0.15, 0.75),
}
SHAPES = ("cube", "star", "moon", "pentagon", "triangle", "circle")
CELLS = (
    ("top left", "top center", "top right"),
    ("middle left", "center", "middle right"),
    ("bottom left", "bottom center", "bottom right"),
)
CELL_NAMES = tuple(name for row in CELLS for name in row)
BLOCK_RADIUS = 0.2  # table units: a block fits in a circle of this radius (~13 px across at 64 x 64)
CELL_MARGIN = 0.06  # table units between a sampled block centre and any cell boundary
MAX_BLOCKS = 8


def cell_of(x: float, y: float) -> str:
    """The 3 x 3 grid cell of a table point (x right, y up, both in [-1, 1])."""
    column = min(2, max(0, int((x + 1) * 1.5)))
    row = min(2, max(0, int((1 - y) * 1.5)))
    return CELLS[row][column]


@dataclass(frozen=True)
class Block:
    """One block: colour and shape names, centre (x, y) in table units, yaw in radians."""

    color: str
    shape: str
    x: float
    y: float
    yaw: float = 0.0

    def __post_init__(self):
        if self.color not in COLORS:
            raise ValueError(f"unknown colour {self.color!r}; known: {', '.join(COLORS)}")
        if self.shape not in SHAPES:
            raise ValueError(f"unknown shape {self.shape!r}; known: {', '.join(SHAPES)}")

    @property
    def cell(self) -> str:
        return cell_of(self.x, self.y)


@dataclass(frozen=True)
class Scene:
    """The blocks on the table, in no particular order."""

    blocks: tuple[Block, ...] = field(default_factory=tuple)

    def to_json(self) -> dict:
        return {"blocks": [asdict(b) | {"cell": b.cell} for b in self.blocks]}

    @staticmethod
    def from_json(data: dict | str) -> Scene:
        data = json.loads(data) if isinstance(data, str) else data
        return Scene(tuple(Block(b["color"], b["shape"], b["x"], b["y"], b.get("yaw", 0.0)) for b in data["blocks"]))

    def summary(self) -> list[tuple[str, str, str]]:
        """What an image or caption can tell: sorted (colour, shape, cell) triples."""
        return sorted((b.color, b.shape, b.cell) for b in self.blocks)


def _clear_of_boundaries(v: float) -> bool:
    return all(abs(v - edge) >= CELL_MARGIN for edge in (-1 / 3, 1 / 3))


def sample_scene(
    rng: np.random.Generator, n_blocks: int, combos: list[tuple[str, str]], max_tries: int = 10_000
) -> Scene:
    """A random scene of ``n_blocks`` distinct (colour, shape) blocks drawn from ``combos``,
    placed on the table without overlap (centres 2 * BLOCK_RADIUS apart, inside the table by
    BLOCK_RADIUS) and clear of cell boundaries."""
    if not 1 <= n_blocks <= MAX_BLOCKS:
        raise ValueError(f"a scene holds 1 to {MAX_BLOCKS} blocks, got {n_blocks}")
    if n_blocks > len(combos):
        raise ValueError(f"cannot draw {n_blocks} distinct blocks from {len(combos)} colour-shape combinations")
    chosen = [combos[i] for i in rng.choice(len(combos), size=n_blocks, replace=False)]
    limit = 1 - BLOCK_RADIUS
    placed: list[tuple[float, float]] = []
    for _ in range(max_tries):
        x, y = rng.uniform(-limit, limit, size=2)
        if not (_clear_of_boundaries(x) and _clear_of_boundaries(y)):
            continue
        if all(math.hypot(x - px, y - py) >= 2 * BLOCK_RADIUS for px, py in placed):
            placed.append((float(x), float(y)))
            if len(placed) == n_blocks:
                break
    else:
        raise RuntimeError(f"could not place {n_blocks} blocks without overlap in {max_tries} tries")
    yaws = rng.uniform(0, 2 * math.pi, size=n_blocks)
    return Scene(tuple(Block(c, s, x, y, float(a)) for (c, s), (x, y), a in zip(chosen, placed, yaws, strict=True)))
