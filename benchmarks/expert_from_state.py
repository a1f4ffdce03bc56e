"""How much of the agent's gap is perception? Imitate the expert from simulator state.

The agent must read from its frame where the named block, the reference block and the others
are. Here an MLP is given them instead, with what the instruction says: the effector's (x, y),
the named block's position now and at the start, the reference block's (zeros when there is
none), the other blocks' (nearest the named one first), the family (one-hot) and the goal's
target point (a cell's centre, the relative target, the point beside the reference block; zeros
for block2block and separate_blocks). Trained by behaviour cloning on the expert's episodes as
``gats-mm agent demos`` records them (its seeds and families; successful episodes only, the
last tenth held out; frames drawn uniformly), then run closed loop on the evaluation's held-out
episodes (``gats_mm.agent.evaluate``'s seeds, every family on the same scenes). Nothing is
rendered (``TableEnv(cameras=())``).

The gap between this and the agent is what perception costs; what this policy fails is what
behaviour cloning of this expert at this amount of data fails even when the state is known.
Prints the held-out loss and exact-action accuracy as training goes, then success per family.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from gats_mm.agent.actions import BINS
from gats_mm.agent.demos import episode_seed
from gats_mm.agent.env import TableEnv
from gats_mm.agent.evaluate import EVAL_SPLIT, held_out_seed, run_state_policy
from gats_mm.agent.expert import act
from gats_mm.agent.tasks import cell_centre, position, relative_target, side_point
from gats_mm.world.language import FAMILIES


def target_point(info: dict) -> np.ndarray:
    """The goal's target point [2], or zeros for the families without one."""
    goal = info["goal"]
    if goal.family == "block2absolutelocation":
        return cell_centre(goal.target)
    if goal.family == "block2relativelocation":
        return relative_target(goal.target, position(info["start_scene"], goal.blocks[0]))
    if goal.family == "block2block_relative_location":
        return side_point(goal.target, position(info["scene"], goal.blocks[1]))
    return np.zeros(2)


PARTS = ("effector", "named", "start", "reference", "others", "family", "target")


def state(info: dict, blocks: int, without: frozenset[str] = frozenset()) -> np.ndarray:
    """An ``info`` dict of ``TableEnv`` -> float32 [2 + 2 + 2 + 2 + 2 (blocks - 1) + 5 + 2], the
    ``PARTS`` in order; those in ``without`` are zeros (what the policy then cannot know)."""
    goal, scene = info["goal"], info["scene"]
    named = position(scene, goal.blocks[0])
    reference = position(scene, goal.blocks[1]) if len(goal.blocks) > 1 else np.zeros(2)
    others = [np.array([b.x, b.y]) for b in scene.blocks if (b.color, b.shape) not in goal.blocks]
    others.sort(key=lambda p: float(np.linalg.norm(p - named)))
    others += [np.zeros(2)] * (blocks - 1 - len(others))  # a fixed width: zeros where no block is
    family = np.eye(len(FAMILIES))[FAMILIES.index(goal.family)]
    start = position(info["start_scene"], goal.blocks[0])
    parts = dict(zip(PARTS, (np.asarray(info["effector"]), named, start, reference, np.concatenate(others), family,
                             target_point(info)), strict=True))  # fmt: skip
    return np.concatenate([0 * v if k in without else v for k, v in parts.items()]).astype(np.float32)


def demonstrations(
    episodes: int, seed: int, blocks: int, without: frozenset[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The expert's successful episodes as ``gats-mm agent demos`` records them: states [F, S],
    bins [F, 2], episode index [F]."""
    env = TableEnv(blocks=blocks, split="train", cameras=())
    states, bins, index = [], [], []
    for i in range(episodes):
        _, info = env.reset(seed=episode_seed(seed, i), options={"family": FAMILIES[i % len(FAMILIES)]})
        xs, ys = [], []
        while True:
            ys.append(act(info["goal"], info["start_scene"], info["scene"], info["effector"]))
            xs.append(state(info, blocks, without))
            _, _, terminated, truncated, info = env.step_bins(ys[-1])
            if terminated or truncated:
                break
        if terminated:
            states += xs
            bins += ys
            index += [i] * len(xs)
    return np.stack(states), np.stack(bins).astype(np.int64), np.array(index)


def closed_loop(
    policy: nn.Module, per_family: int, blocks: int, without: frozenset[str], seed: int = 0
) -> dict[str, float]:
    """Success per family on the evaluation's held-out episodes, acting on the argmax bins."""
    env = TableEnv(blocks=blocks, split=EVAL_SPLIT, cameras=())
    seeds = [held_out_seed(seed, i) for i in range(per_family)]

    @torch.no_grad()
    def act(info: dict) -> np.ndarray:
        return policy(torch.from_numpy(state(info, blocks, without))[None]).view(2, BINS).argmax(-1).numpy()

    outcomes = {f: run_state_policy([env] * per_family, seeds, f, act) for f in FAMILIES}
    return {f: float(np.mean([o["success"] for o in rows])) for f, rows in outcomes.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3000, help="demonstrations (a tenth held out)")
    parser.add_argument("--steps", type=int, default=3000, help="Adam steps")
    parser.add_argument("--batch-size", type=int, default=256, help="frames a step")
    parser.add_argument("--episodes-per-family", type=int, default=20, help="closed-loop held-out episodes")
    parser.add_argument("--blocks", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--without", default="", help=f"comma-separated parts to zero, of {', '.join(PARTS)}")
    args = parser.parse_args()
    without = frozenset(filter(None, args.without.split(",")))
    if without - set(PARTS):
        parser.error(f"--without: unknown parts {sorted(without - set(PARTS))}; known: {', '.join(PARTS)}")
    torch.manual_seed(args.seed)
    start = time.perf_counter()
    states, bins, index = demonstrations(args.episodes, args.seed, args.blocks, without)
    held = index >= int(0.9 * args.episodes)
    train_x, train_y = torch.from_numpy(states[~held]), torch.from_numpy(bins[~held])
    held_x, held_y = torch.from_numpy(states[held]), torch.from_numpy(bins[held])
    took, zeroed = time.perf_counter() - start, ", ".join(sorted(without)) or "nothing"
    print(f"without: {zeroed}; {len(train_x)} frames, {len(held_x)} held out ({took:.0f} s)")
    policy = nn.Sequential(
        nn.Linear(states.shape[1], 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(),
        nn.Linear(256, 256), nn.GELU(), nn.Linear(256, 2 * BINS),
    )  # fmt: skip
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    generator = torch.Generator().manual_seed(args.seed)
    print("\n| step | training loss | held-out loss | held-out exact action |\n|---:|---:|---:|---:|")
    for step in range(1, args.steps + 1):
        rows = torch.randint(len(train_x), (args.batch_size,), generator=generator)
        loss = F.cross_entropy(policy(train_x[rows]).view(-1, BINS), train_y[rows].flatten())
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % max(500, args.steps // 8) == 0 or step == args.steps:
            with torch.no_grad():
                logits = policy(held_x).view(-1, 2, BINS)
                held_loss = F.cross_entropy(logits.flatten(0, 1), held_y.flatten()).item()
                exact = (logits.argmax(-1) == held_y).all(-1).float().mean().item()
            print(f"| {step} | {loss.item():.3f} | {held_loss:.3f} | {exact:.1%} |")
    rates = closed_loop(policy.eval(), args.episodes_per_family, args.blocks, without, args.seed)
    print(f"\nclosed loop, {args.episodes_per_family} held-out episodes per family:\n")
    print("| " + " | ".join(["mean", *FAMILIES]) + " |\n|" + "---:|" * (len(FAMILIES) + 1))
    print(f"| {np.mean(list(rates.values())):.1%} | " + " | ".join(f"{r:.0%}" for r in rates.values()) + " |")
    print(f"\n{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
