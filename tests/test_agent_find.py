"""Finding the named block (gats_mm.agent.find): the target's geometry, the replayed positions,
and training with the finder's loss."""

import json
import shutil

import numpy as np
import pytest
import torch

from gats_mm.agent.demos import Demos, add_positions
from gats_mm.agent.env import TableEnv
from gats_mm.agent.evaluate import evaluate_agent
from gats_mm.agent.find import Finder, covered_by_effector, find_loss, find_target, keypoint, patch_centres
from gats_mm.agent.policy import Agent
from gats_mm.agent.tasks import cell_centre, position, relative_target
from gats_mm.agent.train import Episodes, privileged_state, train_agent, validation
from gats_mm.cli import main
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VQ
from gats_mm.world.description import Block, Scene
from gats_mm.world.language import FAMILIES
from gats_mm.world.scene import World, render


@pytest.mark.parametrize("shape", ["cube", "star", "moon", "pentagon", "triangle", "circle"])
def test_the_target_covers_the_patches_the_block_is_drawn_on(shape):
    x, y = 0.55, -0.3  # right of centre, below it: catches a flipped axis
    image = torch.from_numpy(render(Scene((Block("red", shape, x, y),)), size=64).astype(int))
    patches = image.unflatten(0, (16, 4)).unflatten(2, (16, 4))  # [16 rows, 4, 16 columns, 4, 3]
    drawn = (patches != image[0, 0]).any(-1).float().sum(dim=(1, 3)).flatten()  # block pixels per patch
    target = find_target(torch.tensor([x, y]), grid=16)
    assert target.sum().item() == pytest.approx(1.0) and 4 <= (target > 0).sum() <= 12
    assert drawn[target > 0].sum() >= 0.9 * drawn.sum() and target[drawn.argmax()] > 0


def test_a_block_at_the_edge_still_has_its_nearest_patch():
    target = find_target(torch.tensor([[1.3, -1.3], [0.0, 0.0]]), grid=16)
    assert target[0].argmax() == 255 and target[0, 255] == 1.0  # bottom-right patch only
    assert (target[1] > 0).sum() > 1 and patch_centres(16)[0].tolist() == [-15 / 16, 15 / 16]


def test_the_keypoint_is_the_marked_blocks_centre_and_not_pulled_towards_another():
    centres = patch_centres(16)
    block, other = torch.tensor([-0.4, 0.3]), torch.tensor([0.5, -0.5])
    logits = torch.zeros(256)
    logits[find_target(block, 16) > 0] = 6.0  # the marked block
    logits[find_target(other, 16) > 0] = 5.0  # another, marked less: a third of the softmax's mass
    logits = logits.clone().requires_grad_(True)
    where = keypoint(logits)
    marked = centres[find_target(block, 16) > 0].mean(0)
    torch.testing.assert_close(where, marked, atol=0.01, rtol=0)  # the patches' centre, about the block's
    assert (where - block).abs().max() < 0.05
    plain = logits.softmax(-1) @ centres  # a soft-argmax over every patch lands between the blocks
    assert (plain - block).abs().max() > 0.2
    where.sum().backward()
    assert logits.grad[find_target(block, 16) > 0].abs().sum() > 0  # trained through the block's patches
    assert logits.grad[find_target(other, 16) > 0].abs().sum() == 0  # and not the other block's
    batched = keypoint(torch.stack([logits.detach(), logits.detach().roll(1)])[None])  # [..., 256] -> [..., 2]
    assert batched.shape == (1, 2, 2)


@pytest.mark.parametrize("x, y", [(0.0, 0.0), (0.41, -0.63), (-0.95, 0.9)])
def test_the_effector_mask_covers_the_patches_the_effector_is_drawn_on_and_few_more(x, y):
    world = World(size=64)
    world.set_scene(Scene((Block("red", "cube", 0.6 if x < 0 else -0.6, 0.0),)))
    elsewhere = (0.0, -0.9 if y > 0.5 else 0.9)  # the same table without the effector at (x, y)
    world.place_effector(*elsewhere)
    without = torch.from_numpy(world.render().astype(int))
    world.place_effector(x, y)
    with_it = torch.from_numpy(world.render().astype(int))
    drawn = (with_it != without).any(-1).unflatten(0, (16, 4)).unflatten(2, (16, 4)).any(3).any(1).flatten()
    drawn &= ~covered_by_effector(torch.tensor(elsewhere), 16)  # where it left, not where it is
    mask = covered_by_effector(torch.tensor([x, y]), 16)
    assert drawn.any() and not (drawn & ~mask).any() and mask.sum() <= drawn.sum() + 5
    batched = covered_by_effector(torch.tensor([[x, y], elsewhere])[None], 16)
    assert batched.shape == (1, 2, 256) and torch.equal(batched[0, 0], mask)


def test_the_keypoint_skips_the_excluded_patches():
    block, effector = torch.tensor([-0.4, 0.3]), torch.tensor([0.5, -0.5])
    logits = torch.zeros(256)
    logits[find_target(block, 16) > 0] = 5.0
    logits[covered_by_effector(effector, 16)] = 6.0  # marked more than the block
    assert (keypoint(logits) - effector).abs().max() < 0.05
    assert (keypoint(logits, exclude=covered_by_effector(effector, 16)) - block).abs().max() < 0.05


def test_the_finder_loss_is_lowest_on_the_named_block_and_skips_what_keep_drops():
    named = torch.tensor([[[0.5, 0.5]]])
    target = find_target(named, 16)
    right, wrong = (target > 0).float() * 20, (find_target(-named, 16) > 0).float() * 20
    best = np.log((target > 0).sum().item())  # the target's own entropy: the least cross-entropy
    assert find_loss(right, named, torch.tensor([[True]])).item() == pytest.approx(best, abs=1e-3)
    assert find_loss(wrong, named, torch.tensor([[True]])) > best + 10
    assert find_loss(wrong, named, torch.tensor([[False]])) == 0


def test_replaying_an_old_folder_adds_the_positions_it_would_have_recorded(demos, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(demos, old)
    for f in [*old.glob("named-*.npy"), old / "goal-00001.npy"]:  # as recorded before the finder, or its goal
        f.unlink()
    assert Demos(old).named is None and Demos(old).goal is None
    with pytest.raises(ValueError, match="no named positions"):
        train_agent(old, tmp_path / "a", steps=1, val_episodes=1, log=tmp_path / "log.jsonl", progress=False,
                    find_weight=1.0)  # fmt: skip
    assert main(["agent", "add-positions", str(old), "--workers", "1"]) == 0
    for name in ("named", "goal", "reference"):
        assert np.array_equal(getattr(Demos(old), name), getattr(Demos(demos), name), equal_nan=True), name
    (old / "reference-00000.npy").unlink()  # as recorded before the reference block's positions
    with pytest.raises(ValueError, match="no reference positions"):
        train_agent(old, tmp_path / "a", steps=1, val_episodes=1, log=tmp_path / "log.jsonl", progress=False,
                    find_weight=1.0, find_reference=True)  # fmt: skip
    assert main(["agent", "add-positions", str(old), "--workers", "1"]) == 0
    assert np.array_equal(Demos(old).reference, Demos(demos).reference, equal_nan=True)
    add_positions(old, workers=1, progress=False)  # every shard has its files: nothing to do
    episode = Demos(demos).episodes[0]
    first = Demos(demos).named[episode["start"]]
    assert np.abs(first).max() <= 1 and not np.array_equal(first, Demos(demos).effector[episode["start"]])


def test_the_goal_is_where_the_instruction_sends_the_named_block(demos):
    recorded = Demos(demos)
    env = TableEnv(blocks=recorded.request["blocks"], cameras=(), split=recorded.request["split"])
    for e in recorded.episodes[1:3]:  # block2absolutelocation, block2relativelocation
        _, info = env.reset(seed=e["seed"], options={"family": e["family"]})
        rows = slice(e["start"], e["start"] + e["length"])
        goal, named = recorded.goal[rows], recorded.named[rows]
        start = named[0]
        wanted = cell_centre(info["goal"].target) if e["family"] == "block2absolutelocation" else relative_target(
            info["goal"].target, start)  # fmt: skip
        assert np.linalg.norm(goal - wanted, axis=1).max() <= 0.12 * 1.01 + 1e-6  # moved for room at most
        assert np.linalg.norm(goal[0] - start) > 0.3, e  # the block has somewhere to go
    env.close()


def test_the_reference_is_the_block_the_instruction_names_second(demos):
    recorded = Demos(demos)
    env = TableEnv(blocks=recorded.request["blocks"], cameras=(), split=recorded.request["split"])
    for e in recorded.episodes:  # block2block, block2absolutelocation, block2relativelocation, block-relative
        _, info = env.reset(seed=e["seed"], options={"family": e["family"]})
        reference = recorded.reference[e["start"] : e["start"] + e["length"]]
        if len(info["goal"].blocks) == 1:
            assert np.isnan(reference).all(), e
            continue
        assert np.allclose(reference[0], position(info["scene"], info["goal"].blocks[1]), atol=1e-6)
        assert np.linalg.norm(reference[0] - recorded.named[e["start"]]) > 0.3  # another block than the named one
    assert sum(np.isnan(recorded.reference[e["start"]]).all() for e in recorded.episodes) == 2
    env.close()


def test_add_positions_refuses_what_it_cannot_replay(demos, tmp_path, capsys):
    assert main(["agent", "add-positions", str(tmp_path)]) == 2
    assert "not a demonstrations folder" in capsys.readouterr().err
    moved = tmp_path / "moved"
    shutil.copytree(demos, moved)
    (moved / "named-00000.npy").unlink()
    actions = np.load(moved / "actions-00000.npy")
    np.save(moved / "actions-00000.npy", (actions + 1) % 9)  # not the actions that made these frames
    assert main(["agent", "add-positions", str(moved), "--workers", "1"]) == 2
    assert "does not replay" in capsys.readouterr().err
    assert not (moved / "named-00000.npy").exists()


def test_training_with_the_finder_lowers_its_loss_and_saves_it(demos, tmp_path):
    small = {"actor": {"width": 32, "depth": 2, "heads": 2}, "gats": {"width": 32, "heads": 2}}
    out = tmp_path / "agent"
    agent = train_agent(demos, out, steps=40, batch_size=8, window=1, context=1, lr=1e-3, warmup=5, val_episodes=1,
                        log=tmp_path / "log.jsonl", progress=False, find_weight=1.0, find_goal=True,
                        find_reference=True, **small)  # fmt: skip
    recorded = Demos(demos)
    windows = Episodes(recorded, recorded.episodes, ("top",), 1, agent.tokenize).chunks(16)
    fresh = Agent.from_pretrained(out)
    for read_out in (fresh.finder.patches, fresh.finder.reference_patches):
        torch.nn.init.zeros_(read_out.weight)  # a finder that sees nothing: uniform over the patches
    before, after = validation(fresh, windows, find=True), validation(agent, windows, find=True)
    assert before["val_find_loss"] == pytest.approx(np.log(256), abs=1e-4)
    assert before["val_reference_find_loss"] == pytest.approx(np.log(256), abs=1e-4)
    assert after["val_find_loss"] < before["val_find_loss"] - 0.2, (before, after)
    records = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert after["val_reference_find_loss"] < before["val_reference_find_loss"] - 0.2, (before, after)
    assert 0 <= after["val_reference_find_hit"] <= 1
    assert {"loss", "find_loss", "locate_loss", "aim_loss", "reference_find_loss", "reference_locate_loss"} <= set(
        records[0]
    )
    assert {"val_locate_loss", "val_aim_loss"} <= set(records[-1])  # its held-out episode names one block
    assert records[-1]["aim_loss"] < records[0]["aim_loss"]
    with torch.no_grad():
        b = windows[0]
        loaded = Agent.from_pretrained(out)(*b[:2], b.frames, b.valid, effector=b.effector, find=True)
        trained = agent(*b[:2], b.frames, b.valid, effector=b.effector, find=True)
        assert torch.equal(loaded[0], trained[0]) and all(map(torch.equal, loaded[1], trained[1]))
        assert loaded[1].aimed.shape == loaded[1].reference_located.shape == (len(b.valid), 1, 2, agent.bins)
    fresh.finder.aim = fresh.finder.reference_patches = fresh.finder.reference_locate = None  # trained without them,
    fresh.save_pretrained(tmp_path / "no-goal")  # an agent gets fresh goal and reference read-outs to go on
    config = json.loads((tmp_path / "no-goal" / "config.json").read_text())
    assert config["find_goal"] is False and config["find_reference"] is False
    go_on = train_agent(demos, tmp_path / "go-on", steps=1, val_episodes=1, log=tmp_path / "go-on.jsonl",
                        progress=False, init=tmp_path / "no-goal", find_weight=1.0, find_goal=True,
                        find_reference=True)  # fmt: skip
    finder = Agent.from_pretrained(tmp_path / "go-on").finder
    assert finder.aim.out_features == finder.reference_locate.out_features == 2 * go_on.bins
    assert finder.reference_patches.in_features == agent.vision.width
    with pytest.raises(ValueError, match="--find-goal and --find-reference are read-outs of the finder"):
        train_agent(demos, tmp_path / "x", steps=1, val_episodes=1, log=tmp_path / "x.jsonl", find_goal=True)
    with pytest.raises(ValueError, match="--val-every must be >= 1"):
        train_agent(demos, tmp_path / "x", steps=1, val_episodes=1, log=tmp_path / "x.jsonl", log_every=0)
    fresh.finder = None
    with pytest.raises(ValueError, match="no finder"):
        fresh(*b[:2], b.frames, b.valid, effector=b.effector, find=True)


def test_the_finder_reads_positions_in_its_own_bins_and_keeps_them_on_load(demos, tmp_path):
    small = {"actor": {"width": 16, "depth": 1, "heads": 2}, "gats": {"width": 16, "heads": 2}}
    out = tmp_path / "agent"
    agent = train_agent(demos, out, steps=2, batch_size=4, window=1, context=1, val_episodes=1,
                        log=tmp_path / "log.jsonl", progress=False, find_weight=1.0, find_goal=True,
                        find_bins=33, **small)  # fmt: skip
    assert agent.finder.bins == 33 and agent.bins == 9  # the action keeps its own bins
    recorded = Demos(demos)
    b = Episodes(recorded, recorded.episodes[:1], ("top",), 1, agent.tokenize).chunks(4)[0]
    loaded = Agent.from_pretrained(out)
    with torch.no_grad():
        logits, found = loaded(*b[:2], b.frames, b.valid, effector=b.effector, find=True)
    assert logits.shape[-1] == 9
    assert found.located.shape[-1] == found.aimed.shape[-1] == 33
    assert json.loads((out / "config.json").read_text())["find_bins"] == 33
    with pytest.raises(ValueError, match="not --find-bins 17"):  # an init's finder keeps its bins
        train_agent(demos, tmp_path / "x", steps=1, val_episodes=1, log=tmp_path / "x.jsonl", progress=False,
                    init=out, find_weight=1.0, find_bins=17)  # fmt: skip
    with pytest.raises(ValueError, match="--find-bins and --find-final shape the finder"):
        train_agent(demos, tmp_path / "x", steps=1, val_episodes=1, log=tmp_path / "x.jsonl", find_bins=33)
    with pytest.raises(ValueError, match="must be >= 2 per axis"):
        Finder(16, 16, bins=1)


def test_training_with_the_keypoint_saves_it_and_an_init_without_it_gets_one(demos, tmp_path):
    small = {"actor": {"width": 16, "depth": 1, "heads": 2}, "gats": {"width": 16, "heads": 2}}
    args = {"steps": 3, "batch_size": 4, "window": 1, "context": 1, "val_episodes": 1, "progress": False}
    agent = train_agent(demos, tmp_path / "kp", log=tmp_path / "kp.jsonl", find_weight=1.0, keypoint=True, **args,
                        **small)  # fmt: skip
    assert agent.keypoint.weight.abs().sum() > 0  # it starts at zero and trains
    assert json.loads((tmp_path / "kp" / "config.json").read_text())["keypoint"] is True
    recorded = Demos(demos)
    b = Episodes(recorded, recorded.episodes[:1], ("top",), 1, agent.tokenize).chunks(4)[0]
    loaded = Agent.from_pretrained(tmp_path / "kp")
    with torch.no_grad():
        assert torch.equal(loaded(*b[:2], b.frames, b.valid, effector=b.effector), agent(*b[:2], b.frames, b.valid,
                           effector=b.effector))  # fmt: skip
    train_agent(demos, tmp_path / "plain", log=tmp_path / "plain.jsonl", find_weight=1.0, **args, **small)
    go_on = train_agent(demos, tmp_path / "go-on", log=tmp_path / "go-on.jsonl", init=tmp_path / "plain",
                        find_weight=1.0, keypoint=True, **args)  # fmt: skip
    assert go_on.keypoint is not None and go_on.reference_keypoint is None
    assert Agent.from_pretrained(tmp_path / "go-on").keypoint is not None
    both = train_agent(demos, tmp_path / "both", log=tmp_path / "both.jsonl", init=tmp_path / "go-on",
                       find_weight=1.0, find_reference=True, **args)  # fmt: skip
    assert both.reference_keypoint.weight.abs().sum() > 0  # a keypoint agent given the reference feeds it too
    with torch.no_grad():
        loaded, unfed = Agent.from_pretrained(tmp_path / "both"), Agent.from_pretrained(tmp_path / "both")
        unfed.reference_keypoint.weight.zero_()
        logits = loaded(*b[:2], b.frames, b.valid, effector=b.effector)
        assert torch.equal(logits, both(*b[:2], b.frames, b.valid, effector=b.effector))
        assert not torch.equal(logits, unfed(*b[:2], b.frames, b.valid, effector=b.effector))
    with pytest.raises(ValueError, match="--keypoint reads where the finder marks"):
        train_agent(demos, tmp_path / "x", steps=1, val_episodes=1, log=tmp_path / "x.jsonl", keypoint=True)


@pytest.mark.parametrize("final", [False, True])
def test_a_finder_on_the_cameras_final_states_reads_the_blocks_above_the_last_gats_layer(demos, tmp_path, final):
    small = {"actor": {"width": 16, "depth": 1, "heads": 2}, "gats": {"width": 16, "heads": 2}}
    args = {"steps": 2, "batch_size": 4, "window": 1, "context": 1, "val_episodes": 1, "progress": False}
    train_agent(demos, tmp_path / "agent", log=tmp_path / "log.jsonl", find_weight=1.0, find_final=final,
                privileged=("named", "goal"), privileged_drop=0.5, **args, **small)  # fmt: skip
    assert json.loads((tmp_path / "agent" / "config.json").read_text())["find_final"] is final
    agent, moved = Agent.from_pretrained(tmp_path / "agent"), Agent.from_pretrained(tmp_path / "agent")
    assert agent.find_final is final
    with torch.no_grad():  # the vision model's last block, above the last GATS layer (after its third block)
        for p in moved.vision.blocks[-1].parameters():
            p.add_(torch.randn_like(p) * 0.1)
    recorded = Demos(demos)
    b = Episodes(recorded, recorded.episodes[:2], ("top",), 1, agent.tokenize).chunks(2)[0]
    zeros = torch.zeros(*b.valid.shape, agent.privileged.in_features)
    with torch.no_grad():
        found = agent(*b[:2], b.frames, b.valid, effector=b.effector, find=True, privileged=zeros)[1]
        other = moved(*b[:2], b.frames, b.valid, effector=b.effector, find=True, privileged=zeros)[1]
    assert torch.equal(found.patches, other.patches) is not final
    named, _ = agent.perceive(*b[:2], {"top": b.frames["top"][:, 0]}, b.effector[:, 0])
    assert torch.allclose(named, keypoint(found.patches[:, 0]), atol=1e-5)  # the session reads the same states
    with pytest.raises(ValueError, match="'s finder reads the camera's"):
        train_agent(demos, tmp_path / "x", log=tmp_path / "x.jsonl", init=tmp_path / "agent", find_weight=1.0,
                    find_final=not final, privileged=("named", "goal"), **args)  # fmt: skip
    with pytest.raises(ValueError, match="find_final moves the finder's read-outs"):
        train_agent(demos, tmp_path / "x", log=tmp_path / "x.jsonl", find_weight=1.0, find_final=True, keypoint=True,
                    **args, **small)  # fmt: skip


def test_training_told_privileged_state_saves_it_and_acts_on_the_simulators(demos, tmp_path):
    small = {"actor": {"width": 16, "depth": 1, "heads": 2}, "gats": {"width": 16, "heads": 2}}
    args = {"steps": 3, "batch_size": 4, "window": 1, "context": 1, "val_episodes": 1, "progress": False}
    parts = ("goal", "family")
    agent = train_agent(demos, tmp_path / "told", log=tmp_path / "told.jsonl", privileged=parts, **args, **small)
    assert json.loads((tmp_path / "told" / "config.json").read_text())["privileged"] == list(parts)
    recorded = Demos(demos)
    b = Episodes(recorded, recorded.episodes[:1], ("top",), 1, agent.tokenize).chunks(4)[0]
    state = privileged_state(agent, b)
    assert state.shape == (*b.valid.shape, 2 + len(FAMILIES)) and torch.equal(state[..., :2], b.goal)
    loaded = Agent.from_pretrained(tmp_path / "told")
    with torch.no_grad():
        logits = loaded(*b[:2], b.frames, b.valid, effector=b.effector, privileged=state)
        assert torch.equal(logits, agent(*b[:2], b.frames, b.valid, effector=b.effector, privileged=state))
    vq = VQTokenizer.from_pretrained(DEFAULT_VQ)
    result = evaluate_agent(loaded, vq, episodes_per_family=1, batch_size=1, families=("block2absolutelocation",),
                            progress=False, expert=False, blocks=2)  # fmt: skip
    assert result["episodes"] == 1
    with pytest.raises(ValueError, match=r"is told \['goal', 'family'\] of the state; --privileged says \[\]"):
        train_agent(demos, tmp_path / "x", log=tmp_path / "x.jsonl", init=tmp_path / "told", **args)
    old = tmp_path / "old"
    shutil.copytree(demos, old)
    for f in old.glob("goal-*.npy"):
        f.unlink()
    with pytest.raises(ValueError, match=r"holds no goal positions.*or train without --privileged"):
        train_agent(old, tmp_path / "x", log=tmp_path / "x.jsonl", privileged=parts, **args)
