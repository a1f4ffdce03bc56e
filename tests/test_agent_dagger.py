"""DAgger (gats_mm.agent.dagger): the agent's own states, labelled by the expert, and training on
them beside the expert's demonstrations."""

import json

import numpy as np
import pytest

from gats_mm.agent.dagger import relabel
from gats_mm.agent.demos import POSITIONS, Demos, positions_of
from gats_mm.agent.env import TableEnv
from gats_mm.agent.evaluate import expert_bins, frame_codes
from gats_mm.agent.train import folder_weights, split_episodes, train_agent
from gats_mm.cli import main
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VQ

SMALL = {"actor": {"width": 32, "depth": 2, "heads": 2}, "gats": {"width": 32, "heads": 2}}


@pytest.fixture(scope="module")
def agent(demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("agent") / "agent"
    train_agent(demos, out, steps=2, batch_size=4, window=1, context=1, warmup=1, val_episodes=1,
                log=out.parent / "log.jsonl", progress=False, **SMALL)  # fmt: skip
    return out


def test_relabelled_states_carry_the_experts_actions(agent, tmp_path):
    out = relabel(agent, tmp_path / "relabelled", 3, seed=1, shard_size=2, max_steps=6, progress=False)
    folder = Demos(out)
    assert [e["family"] for e in folder.episodes] == ["block2block"] * 2 + ["block2absolutelocation"]
    assert all(e["relabelled"] and (e["length"] == 6 or e["success"]) for e in folder.episodes)
    vq, env = VQTokenizer.from_pretrained(DEFAULT_VQ), TableEnv(cameras=("top",))
    for e in folder.episodes:  # the first state of each episode is its reset: rebuild it and label it
        obs, info = env.reset(seed=e["seed"], options={"family": e["family"]})
        row = e["start"]
        assert info["instruction"] == e["instruction"]
        assert np.array_equal(folder.actions[row], expert_bins(info))
        assert np.allclose(folder.effector[row], info["effector"])
        for name, recorded in zip(POSITIONS, positions_of(info), strict=True):
            assert np.allclose(getattr(folder, name)[row], recorded, equal_nan=True), name
        assert np.array_equal(folder.codes[row, 0], frame_codes(vq, [obs["top"]])[0].numpy())
    env.close()
    moves = np.concatenate([np.diff(folder.effector[e["start"] : e["start"] + e["length"]], axis=0)
                            for e in folder.episodes])  # fmt: skip
    assert 0 < np.abs(moves).max() <= 0.16  # the agent moved the effector, a step (MAX_DELTA 0.15) at a time
    (out / "codes-00001.npy").unlink()  # an interrupted call: the same call runs only the missing shard
    other = ["agent", "relabel", "--checkpoint", str(agent), "--episodes", "3", "--out", str(out), "--batch-size", "2"]
    assert main(other) == 2  # another request (the default step limit): refused
    with pytest.raises(ValueError, match="other demonstrations"):  # the likeliest bins: another request too
        relabel(agent, out, 3, seed=1, shard_size=2, max_steps=6, progress=False, sample=False)
    relabel(agent, out, 3, seed=1, shard_size=2, max_steps=6, progress=False)
    again = Demos(out)  # the sampled actions are seeded: the missing shard's states come again
    assert np.array_equal(again.codes, folder.codes) and np.array_equal(again.actions, folder.actions)


def test_training_uses_every_relabelled_episode_and_holds_out_the_first_folders(demos, agent, tmp_path):
    out = relabel(agent, tmp_path / "relabelled", 2, seed=1, shard_size=2, max_steps=4, progress=False)
    expert, relabelled = Demos(demos), Demos(out)
    joined = Demos.concatenate([expert, relabelled])
    trained_on, held = split_episodes(joined, [len(expert), len(relabelled)], 1)
    good = [e for e in joined.episodes[: len(expert)] if e["success"]]
    assert held == good[-1:] and trained_on == [good[:-1], joined.episodes[len(expert) :]]
    weights = folder_weights(trained_on, [1, 3])  # a quarter of the draws from the expert's episodes
    assert weights[: len(good) - 1].sum() == pytest.approx(0.25) and weights[-1] == pytest.approx(0.75 / 2)
    with pytest.raises(ValueError, match="one weight >= 0 per --demos folder"):
        folder_weights(trained_on, [1])
    row = trained_on[1][-1]["start"]  # the relabelled episodes' rows follow the expert's
    assert np.array_equal(joined.codes[row], relabelled.codes[relabelled.episodes[-1]["start"]])
    train_agent([demos, out], tmp_path / "a", shares=[1, 1], steps=2, batch_size=4, window=1, context=1, warmup=1,
                val_episodes=1, log=tmp_path / "log.jsonl", progress=False, **SMALL)  # fmt: skip
    assert "val_loss" in json.loads((tmp_path / "log.jsonl").read_text().splitlines()[-1])
    with pytest.raises(ValueError, match="successful episodes in the first folder"):
        split_episodes(joined, [len(expert), len(relabelled)], len(expert))
