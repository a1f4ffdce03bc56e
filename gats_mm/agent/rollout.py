"""One episode of the agent on a user's instruction, saved as an animated GIF
(``gats-mm agent rollout``).

The instruction must be one the world's grammar reads (:func:`gats_mm.world.language.
parse_instruction`); the scene is drawn from ``seed`` around the blocks it names
(:meth:`gats_mm.agent.env.TableEnv.reset` with ``options={"instruction": ...}``). The GIF shows
every camera side by side, one frame per control step (5 Hz), from the first observation to the
last. Actions are drawn from the guided policy, seeded by ``seed`` too (``--argmax``: its likeliest bins).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

from gats_mm.agent.env import CONTROL_HZ, TableEnv
from gats_mm.agent.evaluate import EVAL_SPLIT, frame_codes, policy_generator, privileged_state, proprioception
from gats_mm.agent.policy import Agent
from gats_mm.models.vq import VQTokenizer


def rollout(
    agent: Agent, vq: VQTokenizer, instruction: str, guidance: float = 0.5, seed: int = 0, sample: bool = True
) -> dict:
    """Run one episode: {"frames": [uint8 [H, W * cameras, 3]] (first observation included),
    "success", "steps", "instruction", "family"}. ``sample``: draw each action from the policy
    (seeded by ``seed``), else take its most likely bins."""
    device = next(agent.parameters()).device
    generator = policy_generator(agent, seed, sample)
    env = TableEnv(cameras=agent.cameras, split=EVAL_SPLIT)
    try:
        obs, info = env.reset(seed=seed, options={"instruction": instruction})
        text, mask = agent.tokenize([info["instruction"]])
        policy = agent.rollout(text.to(device), mask.to(device), guidance)
        frames = [np.concatenate([obs[c] for c in agent.cameras], axis=1)]
        while True:
            frames_now = {c: frame_codes(vq, [obs[c]], device) for c in agent.cameras}
            effector = proprioception([info["effector"]], device)
            bins = policy.act(frames_now, effector, generator, privileged_state(agent, [info], device))
            obs, _, terminated, truncated, info = env.step_bins(bins[0].cpu().numpy())
            frames.append(np.concatenate([obs[c] for c in agent.cameras], axis=1))
            if terminated or truncated:
                break
    finally:
        env.close()
    return {
        "frames": frames,
        "success": bool(info["success"]),
        "steps": info["step"],
        "instruction": info["instruction"],
        "family": info["family"],
    }


@torch.no_grad()
def save_rollout(
    agent: Agent,
    vq: VQTokenizer,
    instruction: str,
    out: str | Path,
    guidance: float = 0.5,
    seed: int = 0,
    scale: int = 4,
    sample: bool = True,
) -> dict:
    """:func:`rollout`, written to ``out`` as a GIF (frames ``scale`` times larger, nearest
    neighbour), atomically: a failed run leaves no partial file. Returns the rollout without
    its frames."""
    if not 1 <= scale <= 16:
        raise ValueError(f"--scale must lie in 1..16, got {scale}")
    result = rollout(agent, vq, instruction, guidance, seed, sample)
    images = [
        Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST) for f in result["frames"]
    ]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.stem}.partial.gif")
    images[0].save(partial, save_all=True, append_images=images[1:], duration=1000 // CONTROL_HZ, loop=0)
    partial.replace(out)
    return {k: v for k, v in result.items() if k != "frames"}
