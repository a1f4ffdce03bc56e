import itertools
import math

import numpy as np
import pytest

from gats_mm.world.description import BLOCK_RADIUS, CELL_MARGIN, MAX_BLOCKS, cell_of, sample_scene
from gats_mm.world.splits import (
    ALL_COMBOS,
    HELDOUT_COMBOS,
    TRAIN_COMBOS,
    evaluation_scenes,
    has_heldout,
    split_scene,
)


@pytest.mark.parametrize("split", ["train", "val"])
def test_heldout_combinations_never_in_training_splits(split):
    scenes = [split_scene(split, seed, i) for seed in (0, 7) for i in range(1000)]
    assert not any(has_heldout(s) for s in scenes)
    seen = {(b.color, b.shape) for s in scenes for b in s.blocks}
    assert seen == set(TRAIN_COMBOS)  # every training combination does appear


def test_test_split_holds_heldout_combinations_and_no_training_scene():
    test = [split_scene("test", 0, i) for i in range(1000)]
    assert 0.4 < np.mean([has_heldout(s) for s in test]) < 0.7
    assert {(b.color, b.shape) for s in test for b in s.blocks} == set(ALL_COMBOS)
    train = {s for s in (split_scene("train", 0, i) for i in range(1000))}
    assert not train & set(test)


def test_heldout_set_is_a_latin_diagonal():
    assert len(HELDOUT_COMBOS) == 6
    assert len({c for c, _ in HELDOUT_COMBOS}) == len({s for _, s in HELDOUT_COMBOS}) == 6


def test_blocks_never_overlap_and_stay_clear_of_cell_boundaries():
    rng = np.random.default_rng(0)
    for n in range(1, MAX_BLOCKS + 1):
        for _ in range(50):
            scene = sample_scene(rng, n, ALL_COMBOS)
            assert len(scene.blocks) == n == len({(b.color, b.shape) for b in scene.blocks})
            for a, b in itertools.combinations(scene.blocks, 2):
                assert math.hypot(a.x - b.x, a.y - b.y) >= 2 * BLOCK_RADIUS
            for b in scene.blocks:
                assert max(abs(b.x), abs(b.y)) <= 1 - BLOCK_RADIUS
                assert all(abs(v - edge) >= CELL_MARGIN for v in (b.x, b.y) for edge in (-1 / 3, 1 / 3))


def test_cells_and_errors():
    assert cell_of(-0.9, 0.9) == "top left" and cell_of(0, 0) == "center" and cell_of(0.9, -0.9) == "bottom right"
    with pytest.raises(ValueError, match="1 to 8"):
        sample_scene(np.random.default_rng(0), 9, ALL_COMBOS)
    with pytest.raises(ValueError, match="unknown split"):
        split_scene("holdout", 0, 0)


def test_evaluation_sets_are_disjoint_from_training_and_from_each_other():
    """test: new scenes of training combinations; compositional: a held-out combination in every
    scene. Both come from the test split's own stream, so no training or validation scene is one."""
    test, compositional = evaluation_scenes("test", 300, 0), evaluation_scenes("compositional", 300, 0)
    assert not any(has_heldout(scene) for _, scene in test)
    assert all(has_heldout(scene) for _, scene in compositional)
    assert not {i for i, _ in test} & {i for i, _ in compositional}  # indices of one stream
    assert [s for _, s in test] == [split_scene("test", 0, i, 2) for i, _ in test]
    training = [split_scene(split, 0, i, 2) for split in ("train", "val") for i in range(2000)]
    positions = {(b.x, b.y) for scene in training for b in scene.blocks}
    assert not positions & {(b.x, b.y) for _, s in test for b in s.blocks}  # other streams, other scenes
    assert {len(s.blocks) for _, s in test} == {len(s.blocks) for _, s in compositional} == {1, 2}
    with pytest.raises(ValueError, match="unknown evaluation set"):
        evaluation_scenes("train", 1, 0)
