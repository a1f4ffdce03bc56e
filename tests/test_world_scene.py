"""The MuJoCo tabletop: renders (shape, determinism, geometry) and physics (round trip, rest)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gats_mm.world.description import BLOCK_RADIUS, COLORS, SHAPES, Block, Scene
from gats_mm.world.scene import BLOCK_HEIGHT, METRES_PER_UNIT, TABLE_RGB, World, outline, render
from gats_mm.world.splits import split_scene

ALL_SHAPES = Scene(
    tuple(
        Block(color, shape, -2 / 3 + 2 / 3 * (i % 3), 0.5 - (i // 3), 0.4 * i)
        for i, (color, shape) in enumerate(zip(COLORS, SHAPES, strict=True))
    )
)


@pytest.fixture(scope="module")
def world():
    w = World(64)
    yield w
    w.close()


def _signed_margin(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance of each point [n, 2] to a polygon's boundary [K, 2], positive inside."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    ab = b - a
    t = np.clip(((points[:, None] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    distance = np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=-1).min(1)
    px, py = points[:, 0:1], points[:, 1:2]
    crosses = (a[:, 1] > py) != (b[:, 1] > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        inside = (crosses & (px < a[:, 0] + (py - a[:, 1]) * ab[:, 0] / ab[:, 1])).sum(1) % 2 == 1
    return np.where(inside, distance, -distance)


def test_outlines_fill_the_block_circle():
    for shape in SHAPES:
        points = outline(shape)
        assert np.linalg.norm(points, axis=1).max() == pytest.approx(BLOCK_RADIUS)
        x, y = points[:, 0], points[:, 1]
        cross = x * np.roll(y, -1) - np.roll(x, -1) * y
        assert cross.sum() > 0  # counter-clockwise
        assert abs((x + np.roll(x, -1)) @ cross) < 1e-12 and abs((y + np.roll(y, -1)) @ cross) < 1e-12  # centroid 0


def test_image_shape_dtype_and_sizes(world):
    world.set_scene(split_scene("test", 0, 0))
    image = world.render()
    assert image.shape == (64, 64, 3) and image.dtype == np.uint8
    assert render(split_scene("test", 0, 0), size=128).shape == (128, 128, 3)


def test_bad_sizes_raise():
    for bad in (300, 8, 64.0):
        with pytest.raises(ValueError, match="image size must be an integer from 16 to 256"):
            World(bad)
    with pytest.raises(ValueError, match="from 16 to 256 pixels, got 300"):
        render(Scene(), size=300)
    with pytest.raises(ValueError, match="at most 2 blocks"):
        World(64, max_blocks=2).set_scene(ALL_SHAPES)


def test_rendering_is_deterministic(world):
    scene = split_scene("test", 3, 7)
    world.set_scene(scene)
    first = world.render()
    world.set_scene(ALL_SHAPES)
    world.render()
    world.set_scene(scene)
    assert np.array_equal(first, world.render())
    assert np.array_equal(first, render(scene))


@pytest.mark.parametrize("size", [64, 128])
def test_blocks_appear_where_the_description_says(size):
    """Pixels a pixel or more inside a block's outline show its colour exactly (flat lighting),
    pixels a pixel or more outside every outline show the table: the camera maps table units to
    pixels as documented and the meshes are the outlines."""
    pixel = 2 / size
    centres = (np.arange(size) + 0.5) * pixel - 1
    points = np.stack(np.meshgrid(centres, -centres), axis=-1).reshape(-1, 2)  # row 0 at y = +1
    for scene in (ALL_SHAPES, *(split_scene("test", 1, i) for i in range(4))):
        image = render(scene, size).reshape(-1, 3).astype(int)
        outside = np.ones(len(points), dtype=bool)
        for block in scene.blocks:
            c, s = math.cos(block.yaw), math.sin(block.yaw)
            polygon = outline(block.shape) @ np.array([[c, s], [-s, c]]) + (block.x, block.y)
            margin = _signed_margin(points, polygon)
            inside = margin > pixel
            assert inside.sum() >= 10  # not vacuous, even for the thin moon at 64 x 64
            assert np.abs(image[inside] - np.round(np.array(COLORS[block.color]) * 255)).max() <= 1
            outside &= margin < -pixel
        assert np.abs(image[outside] - np.round(np.array(TABLE_RGB) * 255)).max() <= 1


def test_scene_round_trip(world):
    for i in range(5):
        scene = split_scene("test", 2, i, max_blocks=8)
        world.set_scene(scene)
        back = world.scene()
        assert [(b.color, b.shape) for b in back.blocks] == [(b.color, b.shape) for b in scene.blocks]
        for b, a in zip(back.blocks, scene.blocks, strict=True):
            assert (b.x, b.y, b.yaw) == pytest.approx((a.x, a.y, a.yaw), abs=1e-9)


def test_resting_blocks_stay_put(world):
    """One simulated second: every shape rests on the table, neither sliding, spinning nor sinking."""
    world.set_scene(ALL_SHAPES)
    world.step(500)
    for b, a in zip(world.scene().blocks, ALL_SHAPES.blocks, strict=True):
        assert math.hypot(b.x - a.x, b.y - a.y) < 1e-3
        assert abs((b.yaw - a.yaw + math.pi) % (2 * math.pi) - math.pi) < 1e-3
    for i in range(len(ALL_SHAPES.blocks)):
        assert world.data.body(f"block{i}").xpos[2] == pytest.approx(BLOCK_HEIGHT / 2, abs=1e-3)
    assert np.abs(world.data.qvel).max() < 1e-2


def test_a_pushed_block_slides_and_stops(world):
    """A block sent off at 0.5 m/s slides a few centimetres on friction, stays upright and stops."""
    world.set_scene(Scene((Block("red", "cube", -0.5, 0.0),)))
    world.data.qvel[0] = 0.5  # m/s along +x (the first block's free joint comes first)
    world.step(1000)
    block = world.scene().blocks[0]
    travelled = (block.x + 0.5) * METRES_PER_UNIT
    assert 0.005 < travelled < 0.2 and abs(block.y) < 1e-3
    assert world.data.body("block0").xpos[2] == pytest.approx(BLOCK_HEIGHT / 2, abs=1e-3)
    assert np.abs(world.data.qvel[:6]).max() < 1e-2
