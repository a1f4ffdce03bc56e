"""The scene detector: reads renders (sharp and blurred) back into their descriptions."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image, ImageFilter

from gats_mm.world.description import Block, Scene
from gats_mm.world.detector import components, detect, evaluate_detector, match_blocks
from gats_mm.world.scene import render
from gats_mm.world.splits import split_scene


def test_detector_meets_its_bars_on_held_out_renders():
    """A cheap version of ``gats-mm eval detector`` (bars: 0.99 colour+cell, 0.95 shape)."""
    result = evaluate_detector(30, seed=0)
    assert result["n"] == 30 and result["blocks"] > 30
    assert result["color_cell_accuracy"] >= 0.99
    assert result["shape_accuracy"] >= 0.95
    assert result["extra_detections"] == 0


def test_detector_reads_larger_and_blurred_images():
    """128 x 128 renders, and 64 x 64 ones blurred like a decoder's output, still read right."""
    scenes = [split_scene("test", 4, i) for i in range(15)]
    for scene in scenes:
        assert detect(render(scene, 128)).summary() == scene.summary()
    hits = total = 0
    for scene in scenes:
        blurred = np.asarray(Image.fromarray(render(scene)).filter(ImageFilter.GaussianBlur(1.0)))
        pairs = match_blocks(scene, detect(blurred))
        hits += sum(f is not None and f.shape == t.shape and f.cell == t.cell for t, f in pairs)
        total += len(pairs)
    assert hits / total >= 0.95


def test_positions_are_accurate():
    scene = split_scene("test", 0, 5, max_blocks=8)
    for t, f in match_blocks(scene, detect(render(scene))):
        assert f is not None and abs(f.x - t.x) < 0.03 and abs(f.y - t.y) < 0.03  # under a pixel


def test_empty_table_and_specks_are_no_blocks():
    empty = render(Scene())
    assert detect(empty).blocks == ()
    speckled = empty.copy()
    speckled[10:12, 10:12] = (217, 26, 26)  # a 2 x 2 red speck: noise, not a block
    speckled[40, 50] = (26, 64, 230)
    assert detect(speckled).blocks == ()
    assert detect(np.full((64, 64, 3), 255, dtype=np.uint8)).blocks == ()  # no palette colour at all


def test_bad_images_raise():
    with pytest.raises(ValueError, match="square uint8 RGB"):
        detect(np.zeros((64, 32, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="square uint8 RGB"):
        detect(np.zeros((64, 64, 3), dtype=np.float32))


def test_components_are_8_connected_per_label():
    labels = np.array(
        [
            [1, 0, 0, 2],
            [0, 1, 0, 2],
            [0, 0, 2, 0],
            [1, 1, 0, 0],
        ]
    )
    found = sorted((label, sorted(zip(r.tolist(), c.tolist(), strict=True))) for label, r, c in components(labels))
    assert found == [
        (1, [(0, 0), (1, 1)]),
        (1, [(3, 0), (3, 1)]),
        (2, [(0, 3), (1, 3), (2, 2)]),
    ]


def test_match_blocks_pairs_by_colour_and_distance():
    truth = Scene((Block("red", "cube", 0.0, 0.0), Block("red", "star", 0.6, 0.0), Block("blue", "moon", -0.6, 0.5)))
    found = Scene(
        (Block("red", "star", 0.55, 0.02), Block("red", "cube", 0.05, 0.0), Block("green", "moon", -0.6, 0.5))
    )
    pairs = match_blocks(truth, found)
    assert [f for _, f in pairs] == [found.blocks[1], found.blocks[0], None]
