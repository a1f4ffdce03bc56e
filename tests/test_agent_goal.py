"""The goal estimator (gats_mm.agent.goal): fitted to the demonstrations' first steps, saved with
the agent, and told to the policy in a rollout in place of the simulator's goal."""

import json

import pytest
import torch

from gats_mm.agent import evaluate as evaluation
from gats_mm.agent.demos import Demos, positions_of
from gats_mm.agent.evaluate import evaluate_agent, privileged_state
from gats_mm.agent.find import covered_by_effector, keypoint
from gats_mm.agent.goal import Starts, geometry, goal_errors, pooled, stand_ins, train_goal
from gats_mm.agent.policy import Agent, Perception
from gats_mm.agent.train import Episodes, effector_state, loss_steps, train_agent
from gats_mm.agent.train import privileged_state as windows_state
from gats_mm.cli import main
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VQ

SMALL = {"actor": {"width": 16, "depth": 1, "heads": 2}, "gats": {"width": 16, "heads": 2}}
ARGS = {"steps": 2, "batch_size": 4, "window": 1, "context": 1, "val_episodes": 1, "progress": False}


@pytest.fixture(scope="module", params=["goal", "named goal"])
def told(demos, tmp_path_factory, request):
    """An agent told the goal (with both blocks' keypoints) or the named block and the goal (with
    the reference block's read-outs), saved; its folder."""
    out = tmp_path_factory.mktemp("told") / "agent"
    parts = tuple(request.param.split())
    train_agent(demos, out, log=out.parent / "log.jsonl", privileged=parts, find_weight=1.0, find_reference=True,
                keypoint=parts == ("goal",), **ARGS, **SMALL)  # fmt: skip
    return out


def test_the_instruction_summary_and_the_geometry_have_their_shapes():
    states = torch.arange(2 * 3 * 2, dtype=torch.float32).view(2, 3, 2)
    mask = torch.tensor([[True, True, False], [True, True, True]])
    summary = pooled(states, mask)
    assert torch.equal(summary[0], torch.cat([states[0, :2].mean(0), states[0, 1]]))
    assert torch.equal(summary[1], torch.cat([states[1].mean(0), states[1, 2]]))
    features = geometry(torch.tensor([[0.5, 0.0]]), torch.tensor([[0.0, 0.0]]))
    assert torch.equal(features[0, :6], torch.tensor([0.5, 0.0, 0.0, 0.0, 0.5, 0.0]))
    assert torch.equal(features[0, -3:], torch.tensor([0.5, 1.0, 0.0]))  # the difference's length and direction
    drawn = stand_ins(torch.tensor([[float("nan")] * 2, [0.25, -0.5]]), torch.Generator().manual_seed(0))
    assert drawn.isfinite().all() and drawn[0].abs().max() <= 1 and torch.equal(drawn[1], torch.tensor([0.25, -0.5]))


def test_drawn_starts_are_the_demonstrations_first_steps(demos):
    recorded = Demos(demos)
    drawn, first = Starts.drawn(len(recorded), seed=0), Starts.recorded(recorded, recorded.episodes)
    assert drawn.texts == first.texts and drawn.families == first.families
    for name in ("named", "reference", "goal"):
        assert torch.allclose(getattr(drawn, name), getattr(first, name), equal_nan=True), name
    assert drawn.codes is None and first.codes.shape == (len(recorded), 1, 256)


def test_fitting_the_estimator_brings_its_goals_to_the_experts(demos, told):
    agent, recorded = Agent.from_pretrained(told), Demos(demos)
    starts = Starts.recorded(recorded, recorded.episodes)
    agent.add_goal_estimator(32)
    before = goal_errors(agent, starts, recorded.cameras, perceived=False).mean()
    train_goal(agent, starts, steps=150, batch_size=16, noise=0.0, width=32)
    after = goal_errors(agent, starts, recorded.cameras, perceived=False).mean()
    assert after < 0.5 * before  # fitted on these four first steps: it learns them, no more is claimed
    assert goal_errors(agent, starts, recorded.cameras, perceived=True).shape == (len(starts.texts),)


def test_a_rollout_tells_the_policy_the_goal_estimated_at_the_first_step(demos, told, tmp_path):
    agent = Agent.from_pretrained(told)
    with pytest.raises(ValueError, match="no goal estimator"):
        agent.estimate_goal(*agent.tokenize(["push the red star left"]), {"top": torch.zeros(1, 256, dtype=torch.long)})
    recorded = Demos(demos)
    train_goal(agent, Starts.recorded(recorded, recorded.episodes), steps=2, batch_size=4, width=32)
    agent.save_pretrained(tmp_path / "estimating")
    loaded = Agent.from_pretrained(tmp_path / "estimating")
    assert json.loads((tmp_path / "estimating" / "config.json").read_text())["goal_width"] == 32
    assert privileged_state(loaded, [{}]) is None  # the rollout tells it, not the simulator
    text, mask = agent.tokenize([e["instruction"] for e in recorded.episodes[:2]])
    rows = [e["start"] for e in recorded.episodes[:2]]
    frames = [{"top": torch.from_numpy(recorded.codes[[r + t for r in rows], 0].astype("int64"))} for t in range(3)]
    effector = [torch.from_numpy(recorded.effector[[r + t for r in rows]]) for t in range(3)]
    goal, _ = loaded.estimate_goal(text, mask, frames[0], effector[0])
    assert torch.equal(goal, agent.estimate_goal(text, mask, frames[0], effector[0])[0])
    # perceiving through a session holding the instruction marks what a one-step parallel pass does
    one = {"top": frames[1]["top"][:, None]}
    zeros = torch.zeros(2, 1, loaded.privileged.in_features)
    _, found = loaded(text, mask, one, torch.ones(2, 1, dtype=torch.bool), effector=effector[1][:, None], find=True,
                      privileged=zeros)  # fmt: skip
    named, reference = loaded.perceive(text, mask, frames[1], effector[1])
    assert torch.allclose(named, keypoint(found.patches[:, 0]), atol=1e-5)
    assert torch.allclose(reference, keypoint(found.reference_patches[:, 0]), atol=1e-5)
    estimating, told_it = loaded.rollout(text, mask), loaded.rollout(text, mask)
    for f, e in zip(frames, effector, strict=True):
        state = goal
        if loaded.privileged_parts == ("named", "goal"):  # marked in this step's frame
            state = torch.cat([loaded.perceive(text, mask, f, e)[0], goal], dim=-1)
        # the policy took the frame below GATS from the perception's pass, at other rotary offsets
        assert torch.allclose(estimating.logits(f, e), told_it.logits(f, e, privileged=state), atol=1e-5)
        if loaded.privileged_parts == ("named", "goal"):
            assert estimating.session.below["top"] is estimating.perception.below["top"]
            assert torch.equal(estimating.named, state[:, :2])
    assert torch.equal(estimating.goal, goal)  # held from the first step
    vq = VQTokenizer.from_pretrained(DEFAULT_VQ)
    result = evaluate_agent(loaded, vq, episodes_per_family=1, batch_size=1, families=("block2block",),
                            progress=False, expert=False, blocks=2)  # fmt: skip
    assert result["episodes"] == 1
    if loaded.privileged_parts == ("goal",):  # told no mark of the named block
        assert result["named_marked"] is None and result["named_marked_per_family"] is None
    else:
        assert 0 <= result["named_marked"] <= 1 and set(result["named_marked_per_family"]) == {"block2block"}


def test_an_agent_told_in_its_state_head_alone_marks_the_blocks_in_its_policys_own_pass(demos, tmp_path):
    with pytest.raises(ValueError, match="state head alone"):
        train_agent(demos, tmp_path / "none", log=tmp_path / "none.jsonl", privileged=("goal",), state_head_only=True,
                    **ARGS, **SMALL)  # fmt: skip
    agent = train_agent(demos, tmp_path / "agent", log=tmp_path / "log.jsonl", privileged=("named", "goal"),
                        find_weight=1.0, find_reference=True, state_head=16, state_head_only=True, **ARGS,
                        **SMALL)  # fmt: skip
    assert agent.privileged is None and agent.state_head_only  # no map of the told state into the action tokens
    recorded = Demos(demos)
    train_goal(agent, Starts.recorded(recorded, recorded.episodes), steps=2, batch_size=4, width=32)
    agent.save_pretrained(tmp_path / "estimating")
    loaded = Agent.from_pretrained(tmp_path / "estimating")
    assert loaded.state_head_only and loaded.privileged is None
    text, mask = loaded.tokenize([e["instruction"] for e in recorded.episodes[:2]])
    rows = [e["start"] for e in recorded.episodes[:2]]
    frames = [{"top": torch.from_numpy(recorded.codes[[r + t for r in rows], 0].astype("int64"))} for t in range(3)]
    effector = [torch.from_numpy(recorded.effector[[r + t for r in rows]]) for t in range(3)]
    # what the state head is told changes nothing else in the pass: the finder's marks and the action head's logits
    one, valid, at = {"top": frames[0]["top"][:, None]}, torch.ones(2, 1, dtype=torch.bool), effector[0][:, None]
    told = [torch.rand(2, 1, 4, generator=torch.Generator().manual_seed(i)) for i in range(2)]
    passes = [loaded(text, mask, one, valid, effector=at, find=True, privileged=t) for t in told]
    assert torch.equal(passes[0][1].patches, passes[1][1].patches)
    heads = [logits - loaded.state_logits(at, t) for (logits, _), t in zip(passes, told, strict=True)]
    assert torch.allclose(heads[0], heads[1], atol=1e-6)
    goal, _ = loaded.estimate_goal(text, mask, frames[0], effector[0])
    estimating, told_it = loaded.rollout(text, mask), loaded.rollout(text, mask)
    assert estimating.perception is None  # one session: the policy's pass is the perception's
    for f, e in zip(frames, effector, strict=True):
        state = torch.cat([loaded.perceive(text, mask, f, e)[0], goal], dim=-1)
        assert torch.allclose(estimating.logits(f, e), told_it.logits(f, e, privileged=state), atol=1e-5)
        assert torch.allclose(estimating.named, state[:, :2], atol=1e-5)
    assert torch.allclose(estimating.goal, goal, atol=1e-5)
    vq = VQTokenizer.from_pretrained(DEFAULT_VQ)
    result = evaluate_agent(loaded, vq, episodes_per_family=1, batch_size=1, families=("block2block",),
                            progress=False, expert=False, blocks=2)  # fmt: skip
    assert result["episodes"] == 1 and 0 <= result["named_marked"] <= 1


def test_an_agent_that_masks_its_effector_marks_the_best_patch_the_effector_leaves_free(demos, told, tmp_path):
    agent = Agent.from_pretrained(told)
    agent.mask_effector = True
    agent.save_pretrained(tmp_path / "masking")
    loaded = Agent.from_pretrained(tmp_path / "masking")
    assert loaded.mask_effector and not Agent.from_pretrained(told).mask_effector  # stored with the agent
    recorded = Demos(demos)
    text, mask = loaded.tokenize([e["instruction"] for e in recorded.episodes[:2]])
    rows = [e["start"] + 1 for e in recorded.episodes[:2]]
    frames = {"top": torch.from_numpy(recorded.codes[rows, 0].astype("int64"))}
    effector = torch.from_numpy(recorded.effector[rows])
    zeros = torch.zeros(2, 1, loaded.privileged.in_features)
    _, found = loaded(text, mask, {"top": frames["top"][:, None]}, torch.ones(2, 1, dtype=torch.bool),
                      effector=effector[:, None], find=True, privileged=zeros)  # fmt: skip
    covered = covered_by_effector(effector, 16)
    named, reference = loaded.perceive(text, mask, frames, effector)
    assert torch.allclose(named, keypoint(found.patches[:, 0], exclude=covered), atol=1e-5)
    assert torch.allclose(reference, keypoint(found.reference_patches[:, 0], exclude=covered), atol=1e-5)


@pytest.mark.parametrize("offset, marked", [(0.0, 1.0), (0.19, 1.0), (0.21, 0.0)])
def test_the_evaluation_counts_the_steps_whose_mark_lies_on_the_named_block(demos, tmp_path, monkeypatch, offset,
                                                                            marked):  # fmt: skip
    agent = train_agent(demos, tmp_path / "agent", log=tmp_path / "log.jsonl", privileged=("named", "goal"),
                        find_weight=1.0, find_reference=True, privileged_drop=0.5, **ARGS, **SMALL)  # fmt: skip
    recorded = Demos(demos)
    train_goal(agent, Starts.recorded(recorded, recorded.episodes), steps=2, batch_size=4, width=32)
    infos = []

    def simulator(agent, now, device="cpu"):  # what the agent acts in: its estimator tells it the state
        infos[:] = now

    def marks(self, frames, effector=None):  # the simulator's named block, moved by offset along x
        named = torch.tensor([positions_of(info)[0] for info in infos]) + torch.tensor([offset, 0.0])
        return named, named

    monkeypatch.setattr(evaluation, "privileged_state", simulator)
    monkeypatch.setattr(Perception, "marks", marks)
    vq = VQTokenizer.from_pretrained(DEFAULT_VQ)
    result = evaluate_agent(agent, vq, episodes_per_family=2, batch_size=2, families=("separate_blocks",),
                            progress=False, expert=False, blocks=2)  # fmt: skip
    assert result["named_marked"] == marked and result["named_marked_per_family"] == {"separate_blocks": marked}


def test_only_an_agent_told_the_goal_with_both_keypoints_takes_an_estimator(demos, tmp_path):
    for name, options in {"no-reference": {"find_weight": 1.0, "privileged": ("goal",)},
                          "no-goal": {"find_weight": 1.0, "find_reference": True, "privileged": ("named",)},
                          "no-finder": {"privileged": ("goal",)}}.items():  # fmt: skip
        plain = train_agent(demos, tmp_path / name, log=tmp_path / f"{name}.jsonl", **options, **ARGS, **SMALL)
        with pytest.raises(ValueError, match="a goal estimator stands in for the told goal"):
            plain.add_goal_estimator()
    code = main(["train", "goal", "--agent", str(tmp_path / "no-finder"), "--demos", str(demos), "--out",
                 str(tmp_path / "x")])  # fmt: skip
    assert code not in (0, None) and not (tmp_path / "x").exists()


def test_train_goal_fits_saves_and_reports_the_held_out_distances(demos, told, tmp_path, capsys):
    out = tmp_path / "estimating"
    code = main(["train", "goal", "--agent", str(told), "--demos", str(demos), "--out", str(out), "--steps", "2",
                 "--starts", "8", "--held-out", "1", "--json", str(tmp_path / "goal.json")])  # fmt: skip
    assert code in (0, None)
    report = json.loads((tmp_path / "goal.json").read_text())
    assert report["recorded"]["episodes"] == report["perceived"]["episodes"] == 1
    assert report["starts"] == 8 and set(report["perceived"]) >= {"median", "mean", "within_0.1", "per_family"}
    assert Agent.from_pretrained(out).goal_estimator is not None
    code = main(["train", "goal", "--agent", str(out.parent / "nothing"), "--demos", str(demos), "--out", str(out)])
    assert code not in (0, None) and "nothing" in capsys.readouterr().err


def test_untold_windows_are_told_zeros_and_the_drop_needs_a_told_state(demos, tmp_path):
    recorded = Demos(demos)
    agent = train_agent(demos, tmp_path / "drop", log=tmp_path / "drop.jsonl", privileged=("named", "goal"),
                        privileged_drop=0.5, **ARGS, **SMALL)  # fmt: skip
    b = Episodes(recorded, recorded.episodes[:2], ("top",), 1, agent.tokenize).chunks(2)[0]
    told_all = windows_state(agent, b)
    state = windows_state(agent, b._replace(untold=torch.tensor([True, False])))
    assert (state[0] == 0).all() and torch.equal(state[1], told_all[1]) and (told_all[0] != 0).any()
    with pytest.raises(ValueError, match="--privileged-drop: one probability"):
        train_agent(demos, tmp_path / "x", log=tmp_path / "x.jsonl", privileged_drop=0.3, **ARGS)


def test_the_perception_split_trains_the_policy_told_and_the_finder_untold(demos, tmp_path):
    log = tmp_path / "split.jsonl"
    agent = train_agent(demos, tmp_path / "split", log=log, privileged=("named", "goal"), privileged_drop=0.5,
                        perception_split=True, find_weight=1.0, find_reference=True, **ARGS, **SMALL)  # fmt: skip
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    assert any("val_untold_find_hit" in row and "val_find_hit" in row for row in rows)
    recorded = Demos(demos)
    b = Episodes(recorded, recorded.episodes[:3], ("top",), 1, agent.tokenize).chunks(3)[0]
    b = b._replace(untold=torch.tensor([True, False, False]), drop=torch.tensor([False, False, True]))
    acts, finds = loss_steps(b, perception_split=True)
    assert acts[:, 0].tolist() == [False, True, True] and finds[:, 0].tolist() == [True, False, False]
    acts, finds = loss_steps(b)
    assert acts[:, 0].tolist() == [True, True, True] and finds[:, 0].tolist() == [True, True, False]
    with pytest.raises(ValueError, match="--perception-split shares the windows"):
        train_agent(demos, tmp_path / "x", log=tmp_path / "x.jsonl", privileged=("named", "goal"),
                    perception_split=True, find_weight=1.0, **ARGS)  # fmt: skip


def test_an_agent_untold_the_effector_finds_told_zeros_for_it_in_training_and_perceiving(demos, tmp_path):
    train_agent(demos, tmp_path / "blind", log=tmp_path / "blind.jsonl", privileged=("named", "goal"),
                privileged_drop=0.5, perception_split=True, untold_effector=True, find_weight=1.0, find_reference=True,
                **ARGS, **SMALL)  # fmt: skip
    loaded = Agent.from_pretrained(tmp_path / "blind")
    assert loaded.untold_effector
    with torch.no_grad():  # two steps leave GATS's read-outs near their zero start: open them
        for layer in loaded.gats.layers:
            for readout in layer.readout.values():
                readout.weight.normal_(0, 0.5)
    recorded = Demos(demos)
    b = Episodes(recorded, recorded.episodes[:2], ("top",), 1, loaded.tokenize).chunks(2)[0]
    seen = effector_state(loaded, b._replace(untold=torch.tensor([True, False])))
    assert (seen[0] == 0).all() and torch.equal(seen[1], b.effector[1]) and (b.effector[0] != 0).any()
    text, mask = b.text, b.text_mask
    zeros = torch.zeros(2, 1, loaded.privileged.in_features)
    frames = {"top": b.frames["top"][:, 0]}

    def patches(effector):  # the named block's patch logits of a one-step parallel pass, told zeros
        _, found = loaded(text, mask, b.frames, b.valid, effector=effector, find=True, privileged=zeros)
        return found.patches[:, 0]

    named, _ = loaded.perceive(text, mask, frames, b.effector[:, 0])
    blind = patches(torch.zeros_like(b.effector))
    assert torch.allclose(named, keypoint(blind), atol=1e-5)
    assert not torch.allclose(blind, patches(b.effector), atol=1e-4)  # the effector's position would move them
    with pytest.raises(ValueError, match="--untold-effector"):
        train_agent(demos, tmp_path / "x", log=tmp_path / "x.jsonl", privileged=("named", "goal"),
                    untold_effector=True, **ARGS)  # fmt: skip
