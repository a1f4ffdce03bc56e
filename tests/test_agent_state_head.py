"""The state head (gats_mm.agent.privileged.StateHead): an MLP of the told state and the
effector's position whose logits join the action head's, streamed like the parallel pass, fitted
alone before a run, saved with the agent."""

import json

import numpy as np
import pytest
import torch

from gats_mm.agent.demos import Demos
from gats_mm.agent.policy import Agent, action_model, agent_gats
from gats_mm.agent.privileged import StateHead
from gats_mm.agent.train import Episodes, fit_state_head, privileged_state, train_agent
from gats_mm.core.transformer import Transformer

SMALL = {"actor": {"width": 16, "depth": 1, "heads": 2}, "gats": {"width": 16, "heads": 2}}
ARGS = {"steps": 1, "batch_size": 4, "window": 1, "context": 1, "val_episodes": 1, "progress": False}


def test_the_features_are_the_state_the_effector_and_the_offsets_of_a_push():
    head = StateHead(("goal", "named"), effector=True, hidden=8, bins=9)
    effector = torch.tensor([[0.1, 0.2]])
    state = torch.tensor([[0.5, -0.5, -0.3, 0.4]])  # named, then goal (PARTS order)
    expected = [0.1, 0.2, 0.5, -0.5, -0.3, 0.4, 0.4, -0.7, -0.4, 0.2, -0.8, 0.9]
    torch.testing.assert_close(head.features(effector, state), torch.tensor([expected]))
    assert head.mlp[0].in_features == len(expected)
    alone = StateHead(("goal",), effector=False, hidden=8, bins=9)
    torch.testing.assert_close(alone.features(None, state[:, 2:]), state[:, 2:])
    assert (head(effector, state) == 0).all()  # a fresh head changes no logits
    with pytest.raises(ValueError, match="neither"):
        StateHead((), effector=False, hidden=8, bins=9)


def agent_with_state_head() -> Agent:
    torch.manual_seed(0)
    lm = Transformer(vocab_size=64, width=32, depth=2, heads=2)
    vision = Transformer(vocab_size=33, width=32, depth=2, heads=2, context=2, patch_grid=4)
    actor = action_model(width=16, depth=2, heads=2, context=2)
    gats = agent_gats(32, 32, 16, ("top",), frame_tokens=16, tokens_per_step=3, depth=2, width=16, heads=2)
    agent = Agent(lm, vision, actor, gats, tokens_per_step=3, head_width=32, proprioception=True,
                  privileged=("named", "goal"), state_head=8)  # fmt: skip
    for p in agent.gats.parameters():  # a trained-looking GATS: scatters are no longer zero
        torch.nn.init.normal_(p, std=0.2)
    return agent.eval()


def test_the_state_head_adds_its_logits_and_streams_like_the_parallel_forward():
    agent = agent_with_state_head()
    g = torch.Generator().manual_seed(1)
    text, mask = torch.randint(1, 64, (2, 6), generator=g), torch.ones(2, 6, dtype=torch.bool)
    frames = {"top": torch.randint(0, 32, (2, 4, 16), generator=g)}
    effector, state = torch.rand(2, 4, 2, generator=g) * 2 - 1, torch.rand(2, 4, 4, generator=g) * 2 - 1
    valid = torch.ones(2, 4, dtype=torch.bool)

    def forward(drop=None):
        with torch.no_grad():
            return agent(text, mask, frames, valid, drop, effector, privileged=state)

    fresh = forward()
    head, agent.state_head = agent.state_head, None
    torch.testing.assert_close(fresh, forward(), atol=0, rtol=0)  # it starts at zero
    without = forward()
    agent.state_head = head
    torch.nn.init.normal_(head.mlp[-1].weight, std=0.5)
    parallel = forward()
    with torch.no_grad():
        added = head(effector, state)
    torch.testing.assert_close(parallel, without + added, atol=1e-5, rtol=0)
    unconditional = forward(torch.ones(2, dtype=torch.bool))
    rollout = agent.rollout(text, mask, guidance=0.5)
    streamed = torch.stack(
        [rollout.logits({"top": frames["top"][:, t]}, effector[:, t], state[:, t]) for t in range(4)], 1
    )
    torch.testing.assert_close(streamed, parallel + 0.5 * (parallel - unconditional), atol=1e-5, rtol=0)


def test_fitting_the_state_head_alone_lowers_its_loss_and_the_agent_keeps_it(demos, tmp_path):
    told = ("named", "goal")
    agent = train_agent(demos, tmp_path / "agent", log=tmp_path / "log.jsonl", privileged=told, state_head=32,
                        **ARGS, **SMALL)  # fmt: skip
    recorded = Demos(demos)
    train = Episodes(recorded, recorded.episodes, ("top",), 1, agent.tokenize)
    b = train.chunks(256)[0]

    def loss():
        with torch.no_grad():
            return agent.loss(agent.state_head(b.effector, privileged_state(agent, b)), b.actions, b.valid).item()

    before = loss()
    assert before == pytest.approx(np.log(9), abs=1e-3)  # one warm-up step from zero: near uniform
    fit_state_head(agent, train, np.random.default_rng(0), 200, torch.device("cpu"), progress=False, batch_size=64)
    assert loss() < before - 0.3
    agent.save_pretrained(tmp_path / "fitted")
    assert json.loads((tmp_path / "fitted" / "config.json").read_text())["state_head"] == 32
    loaded = Agent.from_pretrained(tmp_path / "fitted")
    for ours, theirs in zip(agent.state_head.parameters(), loaded.state_head.parameters(), strict=True):
        assert torch.equal(ours, theirs)
    with pytest.raises(ValueError, match="--state-head-steps fits a state head"):
        train_agent(demos, tmp_path / "x", log=tmp_path / "x.jsonl", privileged=told, state_head_steps=5, **ARGS)
    with pytest.raises(ValueError, match="state head is 32 wide"):
        train_agent(demos, tmp_path / "x", log=tmp_path / "x.jsonl", privileged=told, init=tmp_path / "fitted",
                    state_head=16, **ARGS)  # fmt: skip


def test_a_run_fits_the_state_head_first_and_an_init_without_one_gets_a_fresh_one(demos, tmp_path):
    told = ("named", "goal")
    train_agent(demos, tmp_path / "plain", log=tmp_path / "plain.jsonl", privileged=told, **ARGS, **SMALL)
    agent = train_agent(demos, tmp_path / "init", log=tmp_path / "init.jsonl", privileged=told,
                        init=tmp_path / "plain", state_head=16, state_head_steps=20, **ARGS)  # fmt: skip
    assert agent.state_head.hidden == 16 and agent.state_head.mlp[-1].weight.abs().sum() > 0
