"""Views for the finder (gats_mm.agent.views): expert states with the effector placed apart from
the named block, labelled by the expert, and training on them with their own privileged drop."""

import json

import numpy as np
import pytest
import torch

from gats_mm.agent.demos import POSITIONS, Demos, positions_of
from gats_mm.agent.env import TableEnv
from gats_mm.agent.evaluate import expert_bins, finder_hits, frame_codes
from gats_mm.agent.policy import Agent
from gats_mm.agent.train import Episodes, train_agent
from gats_mm.agent.views import BESIDE, TOUCH, place_effector, record
from gats_mm.cli import main
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VQ
from gats_mm.world.scene import EFFECTOR_RADIUS

SMALL = {"actor": {"width": 16, "depth": 1, "heads": 2}, "gats": {"width": 16, "heads": 2}}
ARGS = {"steps": 2, "batch_size": 4, "window": 1, "context": 1, "val_episodes": 1, "progress": False}


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    """Three views of each of three expert episodes, two shards; read only."""
    return record(tmp_path_factory.mktemp("views") / "views", 3, per_episode=3, workers=1, shard_size=2,
                  progress=False)  # fmt: skip


def test_the_effector_is_placed_clear_of_the_blocks_and_often_beside_another():
    _, scene, _, _ = TableEnv(cameras=()).episode(0)
    centres = np.array([(b.x, b.y) for b in scene.blocks])
    rng = np.random.default_rng(0)
    places = np.array([place_effector(scene, 0, rng) for _ in range(400)])
    distances = np.linalg.norm(places[:, None] - centres, axis=-1)  # [400, blocks]
    assert (distances >= TOUCH).all() and (np.abs(places) <= 1 - EFFECTOR_RADIUS).all()
    beside_other = (distances[:, 1:] <= TOUCH + BESIDE).any(axis=1)
    assert 0.5 <= beside_other.mean() <= 0.75  # half placed beside one, and some uniform ones land there
    assert (distances[:, 0] <= TOUCH + BESIDE).mean() < 0.2  # the named block: only by the uniform draw


def test_a_view_is_its_episodes_state_with_the_effector_moved_labelled_by_the_expert(views):
    folder = Demos(views)
    assert len(folder) == 9 and all(e["length"] == 1 and e["relabelled"] for e in folder.episodes)
    vq, env = VQTokenizer.from_pretrained(DEFAULT_VQ), TableEnv(cameras=("top",))
    for e in folder.episodes:  # replay the episode to the view's step, then move the effector
        _, info = env.reset(seed=e["seed"], options={"family": e["family"]})
        for _ in range(e["step"]):
            _, _, _, _, info = env.step_bins(expert_bins(info))
        row = e["start"]
        assert info["instruction"] == e["instruction"]
        env.world.set_scene(info["scene"])
        env.world.place_effector(*folder.effector[row])
        moved = info | {"effector": env.world.effector()}
        assert np.allclose(moved["effector"], folder.effector[row], atol=1e-6)
        assert np.array_equal(folder.actions[row], expert_bins(moved))
        for name, recorded in zip(POSITIONS, positions_of(moved), strict=True):
            assert np.allclose(getattr(folder, name)[row], recorded, equal_nan=True), name
        assert np.array_equal(folder.codes[row, 0], frame_codes(vq, [env.world.render("top")])[0].numpy())
        centres = np.array([(b.x, b.y) for b in info["scene"].blocks])
        assert np.linalg.norm(centres - folder.effector[row], axis=1).min() >= TOUCH
    env.close()
    assert len({(e["seed"], e["step"]) for e in folder.episodes}) > 3  # views of several states


def test_an_interrupted_recording_resumes_to_the_same_views(views, tmp_path):
    out = tmp_path / "views"
    record(out, 3, per_episode=3, workers=1, shard_size=2, progress=False)
    (out / "codes-00001.npy").unlink()
    assert main(["agent", "views", "--episodes", "3", "--out", str(out)]) == 2  # another request: refused
    record(out, 3, per_episode=3, workers=1, shard_size=2, progress=False)
    again, first = Demos(out), Demos(views)
    assert np.array_equal(again.codes, first.codes) and np.array_equal(again.effector, first.effector)


def test_each_folder_has_its_own_privileged_drop(demos, views, tmp_path):
    log = tmp_path / "split.jsonl"
    agent = train_agent([demos, views], tmp_path / "split", log=log, privileged=("named", "goal"),
                        privileged_drop=[0.0, 1.0], perception_split=True, find_weight=1.0, **ARGS,
                        **SMALL)  # fmt: skip
    assert "val_untold_find_hit" in log.read_text()
    recorded = Demos.concatenate([Demos(demos), Demos(views)])
    episodes = [e for e in recorded.episodes if e["success"] or e.get("relabelled")]
    from_views = np.array([e.get("relabelled", False) for e in episodes], dtype=float)  # the drops [0, 1]

    def untold(weights: np.ndarray) -> torch.Tensor:  # 64 windows drawn with these weights
        windows = Episodes(recorded, episodes, ("top",), 1, agent.tokenize, weights / weights.sum(), from_views)
        return windows.sample(np.random.default_rng(0), 64, 0.02).untold

    assert untold(from_views).all() and not untold(1 - from_views).any()
    assert 0 < untold(np.ones_like(from_views)).float().mean() < 1
    with pytest.raises(ValueError, match="one per --demos folder"):
        train_agent([demos, views], tmp_path / "x", log=tmp_path / "x.jsonl", privileged=("named", "goal"),
                    privileged_drop=[0.3, 1.0, 1.0], **ARGS)  # fmt: skip
    with pytest.raises(ValueError, match="--perception-split shares the windows"):
        train_agent([demos, views], tmp_path / "x", log=tmp_path / "x.jsonl", privileged=("named", "goal"),
                    privileged_drop=[1.0, 1.0], perception_split=True, find_weight=1.0, **ARGS)  # fmt: skip


def test_the_finders_hits_on_a_folder_are_the_training_validations(demos, views, tmp_path, capsys):
    log = tmp_path / "log.jsonl"
    train_agent([demos, views], tmp_path / "agent", log=log, privileged=("named", "goal"), privileged_drop=[0.3, 1.0],
                perception_split=True, find_weight=1.0, find_reference=True, **ARGS | {"val_episodes": 2},
                **SMALL)  # fmt: skip
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    last = [row for row in rows if "val_untold_find_hit" in row][-1]  # the last step's: the held-out episodes, untold
    hits = finder_hits(Agent.from_pretrained(tmp_path / "agent"), demos, last=2)
    held_out = [e for e in Demos(demos).episodes if e["success"]][-2:]  # neither names a reference block
    assert hits["episodes"] == 2 and hits["frames"] == sum(e["length"] for e in held_out)
    assert hits["named_hit"] == pytest.approx(last["val_untold_find_hit"])
    assert hits["reference_hit"] is None and "val_untold_reference_find_hit" not in last
    out = tmp_path / "hits.json"
    command = ["agent", "find", "--checkpoint", str(tmp_path / "agent"), "--demos"]
    assert main([*command, str(views), "--json", str(out)]) == 0
    on_views = json.loads(out.read_text())
    assert on_views["frames"] == len(Demos(views)) and 0 <= on_views["reference_hit"] <= 1  # every view, all families
    assert main([*command, str(tmp_path)]) == 2
    assert "not a demonstrations folder" in capsys.readouterr().err
