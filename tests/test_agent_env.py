"""The agent's environment (paper section 4.1): action bins, success checks, the end effector,
determinism, the scripted expert and demonstration recording."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from gats_mm.agent.actions import BIN_WIDTH, BINS, MAX_DELTA, from_bins, to_bins
from gats_mm.agent.demos import Demos, episode_seed, record
from gats_mm.agent.env import TableEnv
from gats_mm.agent.expert import act
from gats_mm.agent.tasks import success
from gats_mm.models.vq import VQTokenizer
from gats_mm.world.description import Block, Scene
from gats_mm.world.language import FAMILIES, Goal
from gats_mm.world.scene import EFFECTOR_RADIUS, World

RED, BLUE, GREEN = ("red", "cube"), ("blue", "moon"), ("green", "star")


def _scene(*blocks: tuple[tuple[str, str], float, float]) -> Scene:
    return Scene(tuple(Block(c, s, x, y) for (c, s), x, y in blocks))


def test_bins_round_trip():
    bins = np.stack(np.meshgrid(np.arange(BINS), np.arange(BINS)), -1).reshape(-1, 2)
    assert np.array_equal(to_bins(from_bins(bins)), bins)
    assert to_bins(np.zeros(2)).tolist() == [BINS // 2] * 2
    assert to_bins(np.array([[10.0, -10.0]])).tolist() == [[BINS - 1, 0]]  # clipped
    deltas = np.random.default_rng(0).uniform(-MAX_DELTA, MAX_DELTA, size=(1000, 2))
    assert np.abs(from_bins(to_bins(deltas)) - deltas).max() <= BIN_WIDTH / 2 + 1e-12
    with pytest.raises(ValueError, match="action bins"):
        from_bins(np.array([BINS, 0]))


B2B = Goal("block2block", (RED, BLUE))
CORNER = Goal("block2absolutelocation", (RED,), "top left")
LEFT = Goal("block2relativelocation", (RED,), "left")
UP_RIGHT = Goal("block2relativelocation", (RED,), "up right")
LEFT_OF = Goal("block2block_relative_location", (RED, BLUE), "left")
APART = Goal("separate_blocks", (RED, BLUE))
S = _scene


@pytest.mark.parametrize(
    ("goal", "start", "now", "expected"),
    [
        (B2B, S((RED, -0.5, 0), (BLUE, 0.5, 0)), S((RED, 0.05, 0), (BLUE, 0.5, 0)), True),
        (B2B, S((RED, -0.5, 0), (BLUE, 0.5, 0)), S((RED, -0.1, 0), (BLUE, 0.5, 0)), False),
        (CORNER, S((RED, 0, 0)), S((RED, -0.55, 0.6)), True),
        (CORNER, S((RED, 0, 0)), S((RED, -0.4, 0.4)), False),
        (LEFT, S((RED, 0, 0)), S((RED, -0.6, 0.1)), True),
        (LEFT, S((RED, 0, 0)), S((RED, -0.3, 0)), False),  # not far enough
        (LEFT, S((RED, 0, 0)), S((RED, -0.6, 0.3)), False),  # drifted sideways
        (UP_RIGHT, S((RED, 0.5, 0)), S((RED, 0.75, 0.6)), True),  # the target is clipped to the table
        (LEFT_OF, S((RED, 0.5, 0.5), (BLUE, 0, 0)), S((RED, -0.45, 0.05), (BLUE, 0, 0)), True),
        (LEFT_OF, S((RED, 0.5, 0.5), (BLUE, 0, 0)), S((RED, 0.45, 0.0), (BLUE, 0, 0)), False),  # the wrong side
        (LEFT_OF, S((RED, 0.5, 0.5), (BLUE, 0.3, 0)), S((RED, -0.45, 0.0), (BLUE, 0, 0)), False),  # blue dragged
        (APART, S((RED, 0, 0), (BLUE, 0.5, 0)), S((RED, -0.45, 0), (BLUE, 0.5, 0)), True),
        (APART, S((RED, 0, 0), (BLUE, 0.5, 0)), S((RED, -0.3, 0), (BLUE, 0.5, 0)), False),
        (
            B2B,
            S((RED, -0.5, 0), (BLUE, 0.5, 0), (GREEN, 0, 0)),
            S((RED, 0.05, 0), (BLUE, 0.5, 0), (GREEN, 0, 1.1)),
            False,
        ),
    ],
)
def test_success_on_hand_built_states(goal, start, now, expected):
    assert success(goal, start, now) is expected


def test_effector_pushes_a_block_and_leaves_renders_of_scenes_alone():
    world = World(64, max_blocks=2)
    scene = _scene((RED, 0.0, 0.0))
    world.set_scene(scene)
    alone = world.render()
    assert not (alone == 255).all(-1).any()  # the effector is parked out of view
    world.place_effector(-0.5, 0.0)
    image = world.render()
    row, column = 32, int((-0.5 + 1) / 2 * 64)
    assert (image[row, column] == 255).all() and not np.array_equal(image, alone)
    for k in range(1, 9):
        world.move_effector(-0.5 + 0.1 * k, 0.0)
        world.step(100)
    block = world.scene().blocks[0]
    assert world.effector() == pytest.approx((0.3, 0.0), abs=0.01)
    assert block.x > 0.3 and abs(block.y) < 0.15  # pushed ahead of the effector
    world.set_scene(scene)
    assert np.array_equal(world.render(), alone)
    world.close()


def test_actions_move_the_effector_within_the_table():
    env = TableEnv(blocks=1, split="val")
    _, info = env.reset(seed=0)
    start = np.array(info["effector"])
    _, _, _, _, info = env.step(np.array([0.05, -0.03]))
    assert np.array(info["effector"]) == pytest.approx(start + np.array([0.05, -0.03]), abs=0.01)
    _, _, _, _, info = env.step(np.array([1.0, 0.0]))  # clipped to MAX_DELTA
    assert info["effector"][0] == pytest.approx(start[0] + 0.05 + MAX_DELTA, abs=0.01)
    for _ in range(20):
        _, _, terminated, _, info = env.step_bins(np.array([BINS - 1, 0]))
        assert info["effector"][0] <= 1 + 1e-2 and info["effector"][1] >= -1 - 1e-2  # on the table
        if terminated:
            break
    env.close()


def test_two_cameras_and_the_effector_in_view():
    env = TableEnv(cameras=("top", "side"), split="val")
    obs, info = env.reset(seed=1)
    assert set(obs) == {"top", "side"}
    assert all(o.shape == (64, 64, 3) and o.dtype == np.uint8 for o in obs.values())
    assert not np.array_equal(obs["top"], obs["side"])
    x, y = info["effector"]
    centre = obs["top"][int((1 - y) / 2 * 64), int((x + 1) / 2 * 64)]
    assert (centre == 255).all()  # white disc of EFFECTOR_RADIUS, 5 px across
    assert 2 * EFFECTOR_RADIUS * 32 >= 4
    assert (obs["side"] == 255).all(-1).sum() >= 4  # the effector is seen from the side too
    env.close()


def test_an_episode_without_cameras_has_the_same_physics(tmp_path):
    actions = np.random.default_rng(1).integers(0, BINS, size=(6, 2))
    runs = []
    for cameras in (("top",), ()):
        env = TableEnv(split="val", cameras=cameras)
        obs, info = env.reset(seed=3)
        assert set(obs) == set(cameras)
        for a in actions:
            obs, _, _, _, info = env.step_bins(a)
        runs.append((info["scene"], info["effector"]))
        env.close()
    assert runs[0][0] == runs[1][0] and runs[0][1] == runs[1][1]  # bit for bit
    with pytest.raises(ValueError, match="distinct names"):
        TableEnv(cameras=("top", "top"))
    with pytest.raises(ValueError, match="at least one camera"):
        record(tmp_path, episodes=1, cameras=())


def test_episodes_are_deterministic_for_a_seed():
    actions = np.random.default_rng(0).integers(0, BINS, size=(8, 2))
    runs = []
    for _ in range(2):
        env = TableEnv(split="val")
        obs, info = env.reset(seed=7)
        frames, scenes = [obs["top"]], [info["scene"]]
        for a in actions:
            obs, _, _, _, info = env.step_bins(a)
            frames.append(obs["top"])
            scenes.append(info["scene"])
        runs.append((info["instruction"], np.stack(frames), scenes))
        env.close()
    assert runs[0][0] == runs[1][0]
    assert np.array_equal(runs[0][1], runs[1][1])
    assert runs[0][2] == runs[1][2]  # every block's pose, bit for bit
    assert runs[0][2][0] != runs[0][2][-1]  # and something moved


def test_reset_options():
    env = TableEnv(split="val")
    seen = {env.reset(seed=s)[1]["family"] for s in range(30)}
    assert seen == set(FAMILIES)
    _, info = env.reset(seed=3, options={"family": "separate_blocks"})
    assert info["family"] == info["goal"].family == "separate_blocks"
    _, info = env.reset(seed=3, options={"instruction": "push the red star to the top left corner"})
    assert info["goal"] == Goal("block2absolutelocation", (("red", "star"),), "top left")
    star = next(b for b in info["scene"].blocks if (b.color, b.shape) == ("red", "star"))
    assert star.cell != "top left"
    with pytest.raises(ValueError, match="not one of"):
        TableEnv(blocks=1).reset(seed=0, options={"family": "block2block"})
    env.close()


def test_episode_is_what_reset_starts():
    env = TableEnv(split="val")
    for seed, options in ((5, None), (5, {"family": "block2block"}), (2, {"instruction": "push the blue moon left"})):
        instr, scene, family, start = env.episode(seed, options)
        _, info = env.reset(seed=seed, options=options)
        assert (instr.text, instr.goal, scene, family) == (
            info["instruction"],
            info["goal"],
            info["start_scene"],
            info["family"],
        )
        assert np.allclose(start, info["effector"], atol=1e-6)
    env.close()


@pytest.mark.parametrize("family", FAMILIES)
def test_expert_solves_seeded_episodes(family):
    env = TableEnv(split="val")
    for seed in (0, 1):
        _, info = env.reset(seed=seed, options={"family": family})
        terminated = truncated = False
        while not (terminated or truncated):
            bins = act(info["goal"], info["start_scene"], info["scene"], info["effector"])
            assert bins.dtype == np.int64 and bins.shape == (2,)
            _, reward, terminated, truncated, info = env.step_bins(bins)
        assert terminated and reward == 1.0 and info["success"], (family, seed, info["step"])
    env.close()


def test_record_writes_resumes_and_refuses(tmp_path):
    out = record(tmp_path / "demos", 3, seed=0, workers=1, shard_size=2, progress=False)
    request = json.loads((out / "demos.json").read_text())
    assert request["episodes"] == 3 and request["cameras"] == ["top"]
    demos = Demos(out)
    frames = sum(e["length"] for e in demos.episodes)
    assert demos.codes.shape == (frames, 1, 256) and demos.codes.dtype == np.uint16
    assert demos.actions.shape == (frames, 2) and demos.actions.dtype == np.int64
    assert demos.effector.shape == (frames, 2) and demos.effector.dtype == np.float32
    assert [e["start"] for e in demos.episodes] == [0, *np.cumsum([e["length"] for e in demos.episodes])[:-1]]
    assert [e["seed"] for e in demos.episodes] == [episode_seed(0, i) for i in range(3)]
    assert [e["family"] for e in demos.episodes] == list(FAMILIES[:3])
    shard1 = json.loads((out / "episodes-00001.json").read_text())
    assert [e["start"] for e in shard1] == [0]  # shard-local

    # Replaying episode 0 from its seed with its actions gives its frames' codes and effector.
    first = demos.episodes[0]
    env = TableEnv(split="train")
    obs, info = env.reset(seed=first["seed"], options={"family": first["family"]})
    assert info["instruction"] == first["instruction"]
    frames_0 = []
    for t, bins in enumerate(demos.actions[: first["length"]]):
        assert np.array_equal(bins, act(info["goal"], info["start_scene"], info["scene"], info["effector"]))
        assert np.allclose(demos.effector[t], info["effector"], atol=1e-6)
        frames_0.append(obs["top"])
        obs, _, terminated, _, info = env.step_bins(bins)
    assert terminated == first["success"]
    codes = VQTokenizer.from_pretrained().encode(torch.from_numpy(np.stack(frames_0))).reshape(len(frames_0), -1)
    assert np.array_equal(codes.numpy(), demos.codes[: first["length"], 0])
    env.close()

    # A removed shard is recorded again, and only it; the result is the same.
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()}
    (out / "codes-00001.npy").unlink()
    record(out, 3, seed=0, workers=1, shard_size=2, progress=False)
    after = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()}
    assert after.keys() == before.keys()
    for name in after:
        assert after[name][1] == before[name][1]
        assert (after[name][0] == before[name][0]) == ("00001" not in name)  # only shard 1 rewritten
    with pytest.raises(ValueError, match="holds other demonstrations"):
        record(out, 4, seed=0, workers=1, shard_size=2, progress=False)


def test_episode_seeds_do_not_depend_on_sharding():
    assert episode_seed(0, 5) == episode_seed(0, 5) != episode_seed(1, 5)
    assert len({episode_seed(0, i) for i in range(1000)}) == 1000
    assert math.isfinite(episode_seed(3, 2))
