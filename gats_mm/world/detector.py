"""Scene detector: the blocks in a top-down tabletop image, from its RGB pixels alone
(an evaluation tool: generated and decoded images are scored with it, paper section 4.1).

Method. (1) Every pixel takes the nearest colour of the palette (``COLORS`` plus the table's grey)
in RGB; a pixel on the line between a block colour and the table flips at the midpoint, so a
block's mask is its >= 50 %-coverage region whatever the anti-aliasing or blur, and a pixel far
from every palette colour counts as background. (2) Pixels of one colour are joined into
8-connected components (row runs + union-find); components smaller than ``MIN_AREA`` blocks are
noise. (3) Each component's shape is the k-nearest-neighbour vote, over rotation-invariant
descriptors (area, solidity, m-fold angular moments), among reference masks of the known
outlines (``scene.outline``) rasterised at random yaws, sub-pixel offsets and Gaussian blurs
(sigma up to ``MAX_BLUR``) at the image's own size, so soft images (a VQ decoder's) still read
right; building them takes about a second per image size, once per process. The camera is
orthographic with the table filling the image, so a block's size in pixels is known and the
area is a descriptor. (4) A block's (x, y) is its component's centroid, which
is the shape's area centroid: the point ``Block`` coordinates name.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from gats_mm.world.description import BLOCK_RADIUS, COLORS, SHAPES, Block, Scene
from gats_mm.world.scene import TABLE_RGB, outline, render
from gats_mm.world.splits import split_scene

MIN_AREA = 0.1  # of a BLOCK_RADIUS disc: smaller components are noise (the moon covers 0.32)
MAX_COLOR_DISTANCE = 0.35  # RGB distance in [0, 1] units beyond which a pixel matches no palette colour
NEIGHBOURS = 7  # k of the k-nearest-neighbour shape vote
REFERENCES = 120  # reference masks per shape and image size
MAX_BLUR = 1.5  # Gaussian sigma, in pixels of a 64 x 64 image, of the softest reference mask
_MOMENTS = (2, 3, 4, 5, 6)  # angular orders: 4 separates the cube, 3 the triangle, 5 star/pentagon, 2 the moon
_PALETTE = np.array([TABLE_RGB, *COLORS.values()], dtype=np.float32)  # row 0 is the table
_NAMES = ("table", *COLORS)


def classify_pixels(image: np.ndarray) -> np.ndarray:
    """Palette index of every pixel: int [H, W], 0 for table or unknown colours, c + 1 for
    colour ``list(COLORS)[c]``. ``image``: uint8 [H, W, 3]."""
    rgb = image.reshape(-1, 3).astype(np.float32) / 255
    # Squared distances |p - c|^2 = |p|^2 - 2 p.c + |c|^2 as one matrix product, [H * W, palette].
    distance = (rgb**2).sum(1, keepdims=True) - 2 * rgb @ _PALETTE.T + (_PALETTE**2).sum(1)
    nearest = distance.argmin(1)
    nearest[distance.min(1) > MAX_COLOR_DISTANCE**2] = 0
    return nearest.reshape(image.shape[:2])


def components(labels: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """The 8-connected regions of equal nonzero label: (label, rows, columns) each, rows and
    columns int [n] of its pixels. ``labels``: int [H, W]. Horizontal runs of one label are
    found with numpy; a union-find joins runs of adjacent rows (a few hundred at most)."""
    h, w = labels.shape
    flat = labels.ravel()
    starts_run = np.r_[True, flat[1:] != flat[:-1]]
    starts_run[::w] = True  # runs end with their row
    run_of_pixel = np.cumsum(starts_run) - 1
    first = np.flatnonzero(starts_run)
    last = np.r_[first[1:], flat.size] - 1
    run_label, run_row, run_start, run_end = flat[first], first // w, first % w, last % w
    parent = list(range(len(first)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    by_row: dict[int, list[int]] = {}
    for i in np.flatnonzero(run_label).tolist():
        row, start, end, label = run_row[i], run_start[i], run_end[i], run_label[i]
        for j in by_row.get(row - 1, ()):  # 8-connected: runs touch if they overlap when widened by one
            if run_label[j] == label and run_start[j] <= end + 1 and run_end[j] >= start - 1:
                parent[root(i)] = root(j)
        by_row.setdefault(row, []).append(i)
    kept = np.flatnonzero(run_label)
    roots = np.array([root(i) for i in kept.tolist()], dtype=int)
    component_of_run = np.full(len(first), -1)
    unique_roots, component_of_run[kept] = np.unique(roots, return_inverse=True)
    component_of_pixel = component_of_run[run_of_pixel].reshape(h, w)
    found = []
    for k, r in enumerate(unique_roots.tolist()):
        rows, columns = np.nonzero(component_of_pixel == k)
        found.append((int(run_label[r]), rows, columns))
    return found


def _hull_area(points: list[tuple[float, float]]) -> float:
    """Area of the convex hull of 2-D points (monotone chain; plain floats are faster than numpy
    for the few hundred corners of a block)."""
    points = sorted(set(points))
    if len(points) < 3:
        return 0.0

    def half(pts):
        chain: list[tuple[float, float]] = []
        for p in pts:
            while len(chain) >= 2:
                (ax, ay), (bx, by) = chain[-2], chain[-1]
                if (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax) > 0:
                    break
                chain.pop()
            chain.append(p)
        return chain[:-1]

    hull = half(points) + half(points[::-1])
    return abs(sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(hull, hull[1:] + hull[:1], strict=True))) / 2


def _row_ends(rows: np.ndarray, columns: np.ndarray) -> list[tuple[float, float]]:
    """Corners of the first and last pixel of each row of a component, as (row, column) points:
    they span the same convex hull as all its pixel squares."""
    order = np.lexsort((columns, rows))
    rows, columns = rows[order], columns[order]
    first = np.r_[True, rows[1:] != rows[:-1]]
    last = np.r_[rows[1:] != rows[:-1], True]
    r = np.r_[rows[first], rows[first] + 1, rows[last], rows[last] + 1]
    c = np.r_[columns[first], columns[first], columns[last] + 1, columns[last] + 1]
    return list(zip(r.tolist(), c.tolist(), strict=True))


def descriptors(rows: np.ndarray, columns: np.ndarray, size: int) -> np.ndarray:
    """Rotation-invariant shape descriptors of one component of a ``size``-pixel-wide image:
    float [2 + len(_MOMENTS)] = area / (pi R^2), area / convex hull area, and for each order m
    |sum z^m| / sum |z|^m over its pixels z (complex, from the centroid): 0 for a disc, large for
    a shape with m-fold symmetry. R is BLOCK_RADIUS in pixels."""
    radius = BLOCK_RADIUS * size / 2
    area = len(rows)
    z = (columns - columns.mean()) + 1j * (rows - rows.mean())
    moments = [abs((z**m).sum()) / max((abs(z) ** m).sum(), 1e-9) for m in _MOMENTS]
    return np.array([area / (math.pi * radius**2), area / _hull_area(_row_ends(rows, columns)), *moments])


def _coverage(polygon: np.ndarray, pad: int, samples: int) -> np.ndarray:
    """The fraction of each pixel that ``polygon`` covers (float [h, w], a patch around it with
    ``pad`` pixels to spare), estimated from ``samples`` x ``samples`` points per pixel.
    ``polygon``: float [K, 2] in pixels, x right, y down, anywhere."""
    low = np.floor(polygon.min(0)).astype(int) - pad
    high = np.ceil(polygon.max(0)).astype(int) + pad
    offsets = (np.arange(samples) + 0.5) / samples
    xs = (np.arange(low[0], high[0])[:, None] + offsets).ravel()
    ys = (np.arange(low[1], high[1])[:, None] + offsets).ravel()
    px, py = np.meshgrid(xs, ys)  # [rows * samples, columns * samples]
    inside = np.zeros(px.shape, dtype=bool)
    for (x0, y0), (x1, y1) in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):  # even-odd rule
        crosses = (y0 > py) != (y1 > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            inside ^= crosses & (px < x0 + (py - y0) * (x1 - x0) / (y1 - y0))
    h, w = high[1] - low[1], high[0] - low[0]
    return inside.reshape(h, samples, w, samples).mean(axis=(1, 3))


def _blur(patch: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of float [h, w] (zero outside), ``sigma`` in pixels."""
    if sigma <= 0:
        return patch
    offsets = np.arange(-math.ceil(3 * sigma), math.ceil(3 * sigma) + 1)
    kernel = np.exp(-(offsets**2) / (2 * sigma**2))
    kernel /= kernel.sum()
    reach = len(offsets) // 2
    padded = np.pad(patch, reach)
    h, w = patch.shape
    along_x = sum(k * padded[:, i : i + w] for i, k in enumerate(kernel))  # [h + 2 reach, w]
    return sum(k * along_x[i : i + h] for i, k in enumerate(kernel))


@functools.cache
def _references(size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference descriptors float [n, d], their shape indices int [n], and the per-descriptor
    scale float [d] that standardises them, for images ``size`` pixels wide (seeded: fixed).
    Each reference is an outline at a random yaw and sub-pixel offset, blurred by a random
    Gaussian of up to ``MAX_BLUR`` (so soft images, e.g. decoded ones, still find their shape),
    thresholded at half coverage like ``classify_pixels`` does."""
    rng = np.random.default_rng(size)
    features, shapes = [], []
    for s, shape in enumerate(SHAPES):
        base = outline(shape) * size / 2 * np.array([1, -1])  # table units -> pixels, y down
        for _ in range(REFERENCES):
            yaw = rng.uniform(0, 2 * math.pi)
            rotation = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
            polygon = base @ rotation.T + rng.uniform(0, 1, size=2)
            sigma = rng.uniform(0, MAX_BLUR) * size / 64
            # Fewer samples per pixel where pixels are small next to the block, for speed.
            coverage = _coverage(polygon, pad=math.ceil(3 * sigma) + 1, samples=max(1, 256 // size))
            rows, columns = np.nonzero(_blur(coverage, sigma) >= 0.5)
            features.append(descriptors(rows, columns, size))
            shapes.append(s)
    features = np.array(features)
    return features, np.array(shapes), features.std(0)


def classify_shape(rows: np.ndarray, columns: np.ndarray, size: int) -> str:
    """The shape name of one component (see ``descriptors``)."""
    features, shapes, scale = _references(size)
    distance = np.linalg.norm((features - descriptors(rows, columns, size)) / scale, axis=1)
    votes = np.bincount(shapes[np.argsort(distance)[:NEIGHBOURS]], minlength=len(SHAPES))
    return SHAPES[int(votes.argmax())]


def detect(image: np.ndarray) -> Scene:
    """The blocks in a top-down render: a Scene of Blocks (colour, shape, centre x, y in table
    units; yaw 0, not estimated). ``image``: uint8 [size, size, 3] covering the whole table."""
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] != image.shape[1] or image.dtype != np.uint8:
        raise ValueError(f"expected a square uint8 RGB image [size, size, 3], got {image.dtype} {image.shape}")
    size = image.shape[0]
    min_pixels = MIN_AREA * math.pi * (BLOCK_RADIUS * size / 2) ** 2
    blocks = []
    for label, rows, columns in components(classify_pixels(image)):
        if len(rows) < min_pixels:
            continue
        x = (columns.mean() + 0.5) / size * 2 - 1
        y = 1 - (rows.mean() + 0.5) / size * 2
        blocks.append(Block(_NAMES[label], classify_shape(rows, columns, size), float(x), float(y)))
    return Scene(tuple(blocks))


def match_blocks(truth: Scene, found: Scene) -> list[tuple[Block, Block | None]]:
    """Pair each true block with at most one found block of its colour whose centre lies within
    BLOCK_RADIUS of it (nearest pairs first; true blocks are >= 2 BLOCK_RADIUS apart, so the
    pairing is unambiguous). Returns (true block, found block or None) in ``truth`` order."""
    pairs = sorted(
        (math.hypot(t.x - f.x, t.y - f.y), i, j)
        for i, t in enumerate(truth.blocks)
        for j, f in enumerate(found.blocks)
        if t.color == f.color
    )
    partner: dict[int, int] = {}
    for distance, i, j in pairs:
        if distance <= BLOCK_RADIUS and i not in partner and j not in partner.values():
            partner[i] = j
    return [(t, found.blocks[partner[i]] if i in partner else None) for i, t in enumerate(truth.blocks)]


def evaluate_detector(n: int, seed: int = 0, size: int = 64) -> dict:
    """Detector accuracy on the first ``n`` held-out test scenes (``split_scene("test", seed, i)``)
    rendered at ``size``: per true block, ``color_cell_accuracy`` counts a matched found block
    (``match_blocks``) in the same cell, ``shape_accuracy`` one of the same shape;
    ``extra_detections`` counts found blocks matched to nothing; ``confusion`` maps true shape ->
    found shape (or "missed") -> count."""
    cell_hits = shape_hits = blocks = extra = 0
    confusion = {s: dict.fromkeys((*SHAPES, "missed"), 0) for s in SHAPES}
    for i in range(n):
        truth = split_scene("test", seed, i)
        found = detect(render(truth, size))
        pairs = match_blocks(truth, found)
        for t, f in pairs:
            blocks += 1
            cell_hits += f is not None and f.cell == t.cell
            shape_hits += f is not None and f.shape == t.shape
            confusion[t.shape]["missed" if f is None else f.shape] += 1
        extra += len(found.blocks) - sum(f is not None for _, f in pairs)
    return {
        "color_cell_accuracy": cell_hits / max(blocks, 1),
        "shape_accuracy": shape_hits / max(blocks, 1),
        "n": n,
        "blocks": blocks,
        "extra_detections": extra,
        "confusion": confusion,
        "size": size,
        "seed": seed,
    }
