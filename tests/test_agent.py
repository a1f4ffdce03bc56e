"""The GATS agent (section 4.2): streaming equals parallel, guidance, checkpoints, training."""

import torch

from gats_mm.agent.actions import BINS
from gats_mm.agent.policy import Agent, action_model, agent_gats
from gats_mm.transformer import Transformer


def tiny_agent(cameras=("top",), steer_vision=True, seed=0) -> Agent:
    torch.manual_seed(seed)
    lm = Transformer(vocab_size=64, width=32, depth=2, heads=2)
    vision = Transformer(vocab_size=33, width=32, depth=2, heads=2, context=2, patch_grid=4)
    actor = action_model(width=16, depth=2, heads=2, context=2)
    gats = agent_gats(32, 32, 16, cameras, frame_tokens=16, tokens_per_step=3, steer_vision=steer_vision,
                      depth=2, width=16, heads=2)  # fmt: skip
    agent = Agent(lm, vision, actor, gats, tokens_per_step=3, head_width=32)
    for p in agent.gats.parameters():  # a trained-looking GATS: scatters are no longer zero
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
