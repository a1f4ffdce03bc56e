"""The GATS agent (section 4.2): streaming equals parallel, guidance, checkpoints, training."""

import json
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from gats_mm.agent import privileged as told
from gats_mm.agent.actions import BINS
from gats_mm.agent.demos import Demos
from gats_mm.agent.env import TableEnv
from gats_mm.agent.evaluate import evaluate_agent, held_out_seed
from gats_mm.agent.policy import Agent, Rollout, action_model, agent_gats
from gats_mm.agent.rollout import rollout
from gats_mm.agent.train import Episodes, build_agent, train_agent, validation
from gats_mm.cli import main
from gats_mm.cli.agent import PRIVILEGED
from gats_mm.core.transformer import Transformer
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_VQ
from gats_mm.world.language import FAMILIES
from gats_mm.world.splits import has_heldout


def tiny_agent(
    cameras=("top",), steer_vision=True, seed=0, proprioception=False, keypoint=False, privileged=()
) -> Agent:
    torch.manual_seed(seed)
    lm = Transformer(vocab_size=64, width=32, depth=2, heads=2)
    vision = Transformer(vocab_size=33, width=32, depth=2, heads=2, context=2, patch_grid=4)
    actor = action_model(width=16, depth=2, heads=2, context=2)
    gats = agent_gats(32, 32, 16, cameras, frame_tokens=16, tokens_per_step=3, steer_vision=steer_vision,
                      depth=2, width=16, heads=2)  # fmt: skip
    agent = Agent(lm, vision, actor, gats, tokens_per_step=3, head_width=32, proprioception=proprioception,
                  find=keypoint, keypoint=keypoint, privileged=privileged)  # fmt: skip
    for p in agent.gats.parameters():  # a trained-looking GATS: scatters are no longer zero
        torch.nn.init.normal_(p, std=0.2)
    if keypoint:  # and a trained-looking keypoint: its map is no longer zero either
        for p in (agent.finder.patches.weight, *agent.keypoint.parameters()):
            torch.nn.init.normal_(p, std=0.2)
    return agent.eval()


def episode(agent: Agent, steps: int = 5, batch: int = 2, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    text = torch.randint(1, 64, (batch, 6), generator=g)
    mask = torch.ones(batch, 6, dtype=torch.bool)
    mask[1, 4:] = False
    frames = {c: torch.randint(0, 32, (batch, steps, 16), generator=g) for c in agent.cameras}
    return text, mask, frames


def test_rollout_equals_the_parallel_forward_over_the_episode():
    agent = tiny_agent()
    text, mask, frames = episode(agent, steps=6)
    with torch.no_grad():
        parallel = agent(text, mask, frames, torch.ones(2, 6, dtype=torch.bool))
    rollout = agent.rollout(text, mask, guidance=0.0)
    streamed = torch.stack([rollout.logits({c: f[:, t] for c, f in frames.items()}) for t in range(6)], dim=1)
    torch.testing.assert_close(streamed, parallel, atol=1e-5, rtol=0)
    sizes = rollout.session.cache_size()
    assert sizes == {"text": 6, "top": 16, "action": 3}  # a two-step context keeps one past step


def test_proprioception_streams_like_the_parallel_forward_and_is_required():
    agent = tiny_agent(proprioception=True)
    text, mask, frames = episode(agent, steps=4)
    effector = torch.rand(2, 4, 2, generator=torch.Generator().manual_seed(2)) * 2 - 1
    valid = torch.ones(2, 4, dtype=torch.bool)
    with torch.no_grad():
        parallel = agent(text, mask, frames, valid, effector=effector)
        elsewhere = agent(text, mask, frames, valid, effector=effector.flip(0))
    assert not torch.allclose(parallel, elsewhere)  # the action model reads where the effector is
    rollout = agent.rollout(text, mask, guidance=0.5)
    streamed = torch.stack(
        [rollout.logits({c: f[:, t] for c, f in frames.items()}, effector[:, t]) for t in range(4)], 1
    )
    with torch.no_grad():
        unconditional = agent(text, mask, frames, valid, torch.ones(2, dtype=torch.bool), effector)
    torch.testing.assert_close(streamed, parallel + 0.5 * (parallel - unconditional), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="reads proprioception"):
        agent(text, mask, frames, valid)


def test_the_keypoint_streams_like_the_parallel_forward_and_moves_the_policy():
    agent = tiny_agent(keypoint=True)
    text, mask, frames = episode(agent, steps=4)
    valid = torch.ones(2, 4, dtype=torch.bool)
    with torch.no_grad():
        parallel = agent(text, mask, frames, valid)
        unconditional = agent(text, mask, frames, valid, torch.ones(2, dtype=torch.bool))
        weight = agent.keypoint.weight.clone()
        agent.keypoint.weight.zero_()
        blind = agent(text, mask, frames, valid)
        agent.keypoint.weight.copy_(weight)
    assert (parallel - blind).abs().max() > 1e-3  # the action stream reads the keypoint
    rollout = agent.rollout(text, mask, guidance=0.5)
    streamed = torch.stack([rollout.logits({c: f[:, t] for c, f in frames.items()}) for t in range(4)], dim=1)
    torch.testing.assert_close(streamed, parallel + 0.5 * (parallel - unconditional), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="build the agent with find=True"):
        tiny_agent().add_keypoint()


def test_privileged_state_streams_like_the_parallel_forward_and_moves_the_policy():
    agent = tiny_agent(privileged=("family", "named"))
    assert agent.privileged_parts == ("named", "family") and agent.privileged.in_features == 2 + len(FAMILIES)
    text, mask, frames = episode(agent, steps=4)
    valid = torch.ones(2, 4, dtype=torch.bool)
    named = torch.rand(2, 4, 2, generator=torch.Generator().manual_seed(3)) * 2 - 1
    family = torch.tensor([[0] * 4, [3] * 4])
    state = told.encode(agent.privileged_parts, named, torch.zeros(2, 4, 2), torch.full((2, 4, 2), torch.nan), family)
    assert torch.equal(state[1, 0, 2:], torch.eye(len(FAMILIES))[3]) and torch.equal(state[..., :2], named)
    with torch.no_grad():
        parallel = agent(text, mask, frames, valid, privileged=state)
        unconditional = agent(text, mask, frames, valid, torch.ones(2, dtype=torch.bool), privileged=state)
        blind = agent(text, mask, frames, valid, privileged=torch.zeros_like(state))
    assert (parallel - blind).abs().max() > 1e-3  # the action model reads what it is told
    rollout = agent.rollout(text, mask, guidance=0.5)
    streamed = torch.stack(
        [rollout.logits({c: f[:, t] for c, f in frames.items()}, privileged=state[:, t]) for t in range(4)], dim=1
    )
    torch.testing.assert_close(streamed, parallel + 0.5 * (parallel - unconditional), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="reads privileged"):
        agent(text, mask, frames, valid)
    with pytest.raises(ValueError, match="unknown privileged parts"):
        tiny_agent(privileged=("colour",))
    assert PRIVILEGED == told.PARTS  # the CLI's choices, kept without importing torch


def test_privileged_state_is_read_from_the_simulator_as_the_demonstrations_record_it(demos):
    recorded = Demos(demos)
    first = recorded.episodes[0]
    env = TableEnv(split="train", cameras=())
    _, info = env.reset(seed=first["seed"], options={"family": first["family"]})
    state = told.from_infos(told.PARTS, [info])[0]
    reference = np.nan_to_num(recorded.reference[first["start"]])
    expected = np.concatenate([recorded.named[first["start"]], recorded.goal[first["start"]], reference])
    np.testing.assert_allclose(state[:6].numpy(), expected, atol=1e-6)
    assert FAMILIES[int(state[6:].argmax())] == first["family"] and state[6:].sum() == 1


def test_guidance_zero_is_the_conditional_policy_and_guidance_follows_the_paper():
    agent = tiny_agent()
    text, mask, frames = episode(agent)
    step = {c: f[:, 0] for c, f in frames.items()}
    conditional = agent.rollout(text, mask, guidance=0.0)
    assert conditional.repeat == 1  # lambda = 0 runs the conditional policy alone
    l_c = conditional.logits(step)
    first = {c: f[:, :1] for c, f in frames.items()}
    with torch.no_grad():  # the instruction dropped from GATS
        l_u = agent(text, mask, first, torch.ones(2, 1, dtype=torch.bool), drop=torch.ones(2, dtype=torch.bool))[:, 0]
    assert not torch.allclose(l_c, l_u)
    guided = agent.rollout(text, mask, guidance=0.5).logits(step)
    torch.testing.assert_close(guided, l_c + 0.5 * (l_c - l_u), atol=1e-5, rtol=0)


def test_actions_are_bins_per_axis():
    agent = tiny_agent()
    text, mask, frames = episode(agent)
    actions = agent.rollout(text, mask).act({c: f[:, 0] for c, f in frames.items()})
    assert actions.shape == (2, 2) and actions.dtype == torch.long
    assert int(actions.min()) >= 0 and int(actions.max()) < BINS


def test_a_second_camera_is_a_modality_by_configuration():
    agent = tiny_agent(cameras=("top", "side"))
    assert agent.cameras == ("top", "side")
    assert agent.model.components["top"] is agent.model.components["side"]  # one vision model
    text, mask, frames = episode(agent)
    valid = torch.ones(2, 5, dtype=torch.bool)
    actions = torch.randint(0, BINS, (2, 5, 2))
    agent.train()
    loss = agent.loss(agent(text, mask, frames, valid), actions, valid)
    loss.backward()
    assert agent.gats.layers[0].proj["side"].weight.grad.abs().sum() > 0


# -- trained on recorded demonstrations -------------------------------------------------------


@pytest.fixture(scope="module")
def trained(demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("agent") / "agent"
    log = out.parent / "log.jsonl"
    agent = train_agent(demos, out, steps=40, seed=0, batch_size=8, window=2, lr=1e-3, warmup=5, val_episodes=1,
                        log_every=40, save_every=40, log=log, progress=False, **SMALL)  # fmt: skip
    return agent, out, log


SMALL = {"actor": {"width": 32, "depth": 2, "heads": 2}, "gats": {"width": 32, "heads": 2}}


def test_a_few_training_steps_lower_the_loss_on_the_demonstrations(demos, trained):
    agent, _, log = trained
    recorded = Demos(demos)
    torch.manual_seed(0)  # the recipe's initialisation
    fresh = build_agent(context=4, **SMALL)
    windows = Episodes(recorded, [e for e in recorded.episodes if e["success"]], ("top",), 2, fresh.tokenize)
    windows = windows.chunks(8)
    before, after = validation(fresh, windows)["val_loss"], validation(agent, windows)["val_loss"]
    assert after < before - 0.03, (before, after)  # 40 steps learn little more than the bins' marginals
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["step"] for r in records] == list(range(1, 41)) and "val_action_accuracy" in records[-1]


def test_demonstrations_without_effector_positions_train_only_without_proprioception(demos, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(demos, old)
    for f in old.glob("effector-*.npy"):  # as recorded before proprioception
        f.unlink()
    assert Demos(old).effector is None
    with pytest.raises(ValueError, match="no effector positions"):
        train_agent(old, tmp_path / "a", steps=1, val_episodes=1, log=tmp_path / "log.jsonl", progress=False)
    agent = train_agent(old, tmp_path / "b", steps=1, batch_size=2, window=2, val_episodes=1, log_every=1,
                        log=tmp_path / "log2.jsonl", progress=False, proprioception=False, **SMALL)  # fmt: skip
    assert agent.proprioception is None and Agent.from_pretrained(tmp_path / "b").proprioception is None


def test_the_checkpoint_round_trip_is_exact(demos, trained):
    agent, out, _ = trained
    loaded = Agent.from_pretrained(out)
    recorded = Demos(demos)
    batch = Episodes(recorded, recorded.episodes, ("top",), 3, agent.tokenize).chunks(4)[0]
    with torch.no_grad():
        assert torch.equal(
            loaded(*batch[:2], batch.frames, batch.valid, effector=batch.effector),
            agent(*batch[:2], batch.frames, batch.valid, effector=batch.effector),
        )
    assert loaded.proprioception is not None
    assert loaded.gats.modalities["top"].grid == loaded.vision.config["patch_grid"]  # the cameras' recency grid
    assert not any(p.requires_grad for p in loaded.vision.parameters())


def test_init_continues_from_a_checkpoint_with_its_configuration(demos, trained, tmp_path):
    agent, out, _ = trained
    # no model flags given: the checkpoint's small sizes, not the defaults, are what continues
    continued = train_agent(demos, tmp_path / "next", steps=1, batch_size=2, window=2, lr=1e-9, warmup=1,
                            val_episodes=1, log=tmp_path / "log.jsonl", progress=False, init=out)  # fmt: skip
    assert continued.actor.width == SMALL["actor"]["width"] and continued.gats.config == agent.gats.config
    for (name, before), after in zip(agent.named_parameters(), continued.parameters(), strict=True):
        assert torch.allclose(before, after, atol=1e-6), name
    old = tmp_path / "old"
    shutil.copytree(demos, old)
    for f in old.glob("effector-*.npy"):
        f.unlink()
    with pytest.raises(ValueError, match="reads the effector's position"):
        train_agent(old, tmp_path / "x", steps=1, val_episodes=1, log=tmp_path / "x.jsonl", progress=False, init=out)


def test_evaluation_on_scenes_of_fewer_blocks(trained):
    agent, _, _ = trained
    vq = VQTokenizer.from_pretrained(DEFAULT_VQ)
    family = ("block2absolutelocation",)
    result = evaluate_agent(agent, vq, episodes_per_family=1, batch_size=1, families=family, progress=False, blocks=2)
    assert result["blocks"] == 2 and result["expert_mean_success"] == 1.0


def test_the_test_split_gives_every_episode_its_own_scene_from_all_combinations():
    env = TableEnv(blocks=4, cameras=(), split="test")
    seeds = [held_out_seed(0, i, "test", f) for f in range(len(env.families)) for i in range(40)]
    scenes = [env.episode(s)[1] for s in seeds]
    assert len(set(seeds)) == len(seeds) and len({repr(s.blocks) for s in scenes}) == len(scenes)
    held_out = sum(has_heldout(s) for s in scenes)
    assert 0.35 < held_out / len(scenes) < 0.7  # 1 - C(30, 4) / C(36, 4) = 0.53 expected
    # val keeps one set of scenes for every family, as its figures were measured on
    assert held_out_seed(0, 3, "val", 2) == held_out_seed(0, 3, "val", 0)


def test_evaluation_on_the_test_split_scores_held_out_combinations_apart(trained):
    agent, _, _ = trained
    vq = VQTokenizer.from_pretrained(DEFAULT_VQ)
    families = ("block2absolutelocation", "separate_blocks")
    result = evaluate_agent(agent, vq, episodes_per_family=2, batch_size=2, families=families, progress=False,
                            expert=False, blocks=2, split="test")  # fmt: skip
    parts = result["held_out_combination"], result["training_combinations"]
    assert result["split"] == "test" and sum(part["episodes"] for part in parts) == result["episodes"] == 4
    assert 0 <= result["standard_error"] <= 0.5
    with pytest.raises(ValueError, match="evaluated on val or test"):
        evaluate_agent(agent, vq, episodes_per_family=1, families=families, progress=False, split="train")


def test_sampled_evaluation_is_seeded(trained, monkeypatch):
    agent, _, _ = trained
    vq = VQTokenizer.from_pretrained(DEFAULT_VQ)
    taken, act = [], Rollout.act

    def recording(self, frames, effector=None, generator=None, privileged=None):
        taken[-1].append(act(self, frames, effector, generator, privileged))
        return taken[-1][-1]

    monkeypatch.setattr(Rollout, "act", recording)
    results = []
    for sample in (True, True, False):
        taken.append([])
        results.append(evaluate_agent(agent, vq, episodes_per_family=1, batch_size=1, families=("separate_blocks",),
                                      progress=False, expert=False, sample=sample))  # fmt: skip
    sampled, again, greedy = (torch.cat(t) for t in taken)
    assert results[0] == results[1] and results[0]["sample"] and not results[2]["sample"]
    steps = min(len(sampled), len(greedy))
    assert torch.equal(sampled, again) and not torch.equal(sampled[:steps], greedy[:steps])


def test_a_rollout_samples_its_actions_from_its_seed(trained):
    agent, _, _ = trained
    vq = VQTokenizer.from_pretrained(DEFAULT_VQ)
    instruction = "push the red moon to the top left corner"
    runs = [rollout(agent, vq, instruction, seed=0, sample=sample) for sample in (True, True, False)]
    sampled, again, greedy = (np.stack(run["frames"]) for run in runs)
    assert np.array_equal(sampled, again)
    steps = min(len(sampled), len(greedy))
    assert not np.array_equal(sampled[:steps], greedy[:steps])


def test_cli_evaluates_and_rolls_out_a_trained_agent(trained, tmp_path):
    _, out, _ = trained
    report = tmp_path / "eval.json"
    code = main(["eval", "agent", "--checkpoint", str(out), "--episodes-per-family", "1", "--batch-size", "1",
                 "--json", str(report)])  # fmt: skip
    assert code == 0
    result = json.loads(report.read_text())
    assert set(result["per_family"]) == set(FAMILIES) and result["episodes"] == 5
    assert 0 <= result["mean_success"] <= 1 and result["expert_mean_success"] >= 0.6 and result["sample"]
    gif = tmp_path / "rollout.gif"
    code = main(["agent", "rollout", "--instruction", "push the red moon to the top left corner", "-o", str(gif),
                 "--checkpoint", str(out), "--argmax"])  # fmt: skip
    assert code == 0
    with Image.open(gif) as image:
        assert image.n_frames >= 2 and image.size == (256, 256)


def test_cli_trains_with_the_gats_heads_it_is_given(demos, tmp_path):
    out = tmp_path / "agent"
    code = main(["train", "agent", "--demos", str(demos), "--out", str(out), "--steps", "1", "--batch-size", "2",
                 "--window", "1", "--context", "1", "--val-episodes", "1", "--gats-heads", "8",
                 "--log", str(tmp_path / "log.jsonl")])  # fmt: skip
    assert code == 0
    config = json.loads((out / "config.json").read_text())
    assert config["gats"]["heads"] == 8 and Agent.from_pretrained(out).gats.layers[0].heads == 8  # the preset: 4


def test_cli_refuses_an_instruction_outside_the_grammar(trained, tmp_path, capsys):
    _, out, _ = trained
    code = main(["agent", "rollout", "--instruction", "dance", "-o", str(tmp_path / "x.gif"), "--checkpoint", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "verb" in err
    assert not (tmp_path / "x.gif").exists()


def test_minilm_as_the_agents_language_model_trains_saves_and_streams(demos, tmp_path):
    out = tmp_path / "agent"
    agent = train_agent(demos, out, steps=3, seed=0, batch_size=4, window=2, warmup=1, val_episodes=1,
                        log_every=3, save_every=3, log=tmp_path / "log.jsonl", progress=False, language="minilm",
                        **SMALL)  # fmt: skip
    assert agent.lm.width == 384 and not any(p.requires_grad for p in agent.lm.parameters())
    text, mask = agent.tokenize(["push the red moon to the top left corner", "slide the blue star left"])
    assert text.shape[0] == 2 and int(text[0, 0]) == 101  # MiniLM's WordPiece ids, [CLS] first
    loaded = Agent.from_pretrained(out)
    assert loaded.language == "minilm"
    recorded = Demos(demos)
    frames = {"top": torch.from_numpy(recorded.codes[:3, 0].astype("int64"))[None].repeat(2, 1, 1)}
    effector = torch.from_numpy(recorded.effector[:3])[None].repeat(2, 1, 1)
    valid = torch.ones(2, 3, dtype=torch.bool)
    with torch.no_grad():
        parallel = loaded(text, mask, frames, valid, effector=effector)
        torch.testing.assert_close(parallel, agent(text, mask, frames, valid, effector=effector))
    rollout = loaded.rollout(text, mask, guidance=0.0)
    streamed = torch.stack([rollout.logits({"top": frames["top"][:, t]}, effector[:, t]) for t in range(3)], dim=1)
    torch.testing.assert_close(streamed, parallel, atol=1e-5, rtol=0)
