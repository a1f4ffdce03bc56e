"""Where the agent fails: does it push the block the instruction names?

Runs the agent on the evaluation's held-out episodes (``gats_mm.agent.evaluate``: split ``val``,
the same seeds per family) and, per episode, compares the blocks' positions at its end with
their start: which block moved farthest, and whether the named block (the one the instruction
tells it to move) moved by more than ``MOVED``, and whether it ends pushed off the frame (its
centre beyond the table's [-1, 1]^2, which the top camera shows). Also splits success by
whether the named block's colour is unique in the scene: if the agent told blocks apart by
colour alone, it would fail where another block shares the colour. Prints one row per family
and one for all; ``--sample`` samples the policy, as ``gats-mm agent eval`` does.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from gats_mm.agent.env import TableEnv
from gats_mm.agent.evaluate import EVAL_SPLIT, held_out_seed, policy_generator, run_agent, run_expert
from gats_mm.agent.policy import Agent
from gats_mm.models.vq import VQTokenizer
from gats_mm.paths import DEFAULT_AGENT

MOVED = 0.1  # table units: a block pushed at all (a block's radius is at most 0.2)


def describe(outcome: dict) -> dict:
    """One episode's outcome (``run_agent``) -> success, whether the farthest-moved block is the
    named one, whether the named one moved (by more than ``MOVED``) and ended off the frame,
    whether its colour is shared."""
    named = tuple(outcome["goal"].blocks[0])
    start, end = outcome["start_scene"].blocks, outcome["scene"].blocks
    moved = {(a.color, a.shape): float(np.hypot(b.x - a.x, b.y - a.y)) for a, b in zip(start, end, strict=True)}
    return {
        "success": outcome["success"],
        "farthest_is_named": max(moved, key=moved.get) == named,
        "named_moved": moved[named] > MOVED,
        "named_off_frame": any(max(abs(b.x), abs(b.y)) > 1 for b in end if (b.color, b.shape) == named),
        "colour_shared": sum(block.color == named[0] for block in start) > 1,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=str(DEFAULT_AGENT))
    parser.add_argument("--episodes-per-family", type=int, default=20)
    parser.add_argument("--guidance", type=float, default=0.5)
    parser.add_argument("--sample", action="store_true", help="sample the policy, as `gats-mm agent eval` does")
    args = parser.parse_args()
    torch.manual_seed(0)
    agent = Agent.from_pretrained(args.checkpoint)
    vq = VQTokenizer.from_pretrained()
    n = args.episodes_per_family
    envs = [TableEnv(blocks=4, cameras=agent.cameras, split=EVAL_SPLIT) for _ in range(n)]
    seeds = [held_out_seed(0, i) for i in range(n)]
    families = envs[0].families
    agent_rows = {}
    for f in families:
        generator = policy_generator(agent, seeds[0], args.sample)
        agent_rows[f] = [describe(o) for o in run_agent(agent, vq, envs, seeds, f, args.guidance, generator=generator)]
    expert_rows = {f: [describe(o) for o in run_expert(envs, seeds, f)] for f in families}
    acting = "sampled" if args.sample else "the likeliest bins"
    table(f"{args.checkpoint}, {n} episodes per family, λ = {args.guidance}, {acting}", agent_rows)
    table("the scripted expert, the same episodes", expert_rows)


def table(title: str, rows: dict[str, list[dict]]) -> None:
    """Print one row per family of ``describe`` results, and one for all."""
    rows = rows | {"all": [r for family_rows in rows.values() for r in family_rows]}
    print(title)
    print(
        "| family | success | farthest moved is the named block | named block moved | named block off the frame "
        "| success: colour unique / shared |"
    )
    print("| --- | ---: | ---: | ---: | ---: | --- |")
    for family, rs in rows.items():
        unique = [r["success"] for r in rs if not r["colour_shared"]]
        shared = [r["success"] for r in rs if r["colour_shared"]]
        columns = ("success", "farthest_is_named", "named_moved", "named_off_frame")
        mean = {k: np.mean([r[k] for r in rs]) for k in columns}
        split = " / ".join(f"{np.mean(v):.2f} ({len(v)})" if v else "-" for v in (unique, shared))
        figures = " | ".join(f"{mean[k]:.2f}" for k in columns)
        print(f"| {family} | {figures} | {split} |")


if __name__ == "__main__":
    main()
