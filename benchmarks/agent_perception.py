"""What the agent perceives, and where it loses it (section 4.2).

On the held-out demonstrations (the last ``--val-episodes`` successful episodes of the folder, as
``gats-mm train agent`` holds them out), frame by frame, how far from the named block's true
position each read of it lands:

- ``keypoint``: where the finder's patch logits mark the block (:func:`gats_mm.agent.find.keypoint`,
  the soft-argmax of the patches near the likeliest one): what the vision stream holds;
- ``likeliest patch``: that patch's centre;
- ``locate read-out``: the expected position under the finder's position bins, read from the
  action states (the input of the action head);
- ``probe of the action states``: a ridge regression from the action head's input, fitted on
  ``--fit-episodes`` training episodes' frames.

Then the same ridge probe for the other positions the expert's policy uses (the effector, the
reference block, the goal point the expert takes the block to), beside the error of always
guessing their mean. Needs an agent trained with the finder (``--find-weight``) and
demonstrations holding the positions (``gats-mm agent add-positions``).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from gats_mm.agent.demos import Demos
from gats_mm.agent.find import keypoint, patch_centres
from gats_mm.agent.policy import Agent
from gats_mm.agent.train import Episodes, split_episodes
from gats_mm.paths import DEFAULT_AGENT

POSITIONS = ("effector", "named", "reference", "goal")


@torch.no_grad()
def reads(agent: Agent, episodes: Episodes) -> dict[str, np.ndarray]:
    """Every frame of ``episodes``: the action head's input [F, D], the finder's reads of the
    named block [F, 2] each, and the true positions [F, 2] (reference NaN where none)."""
    captured = []
    hook = agent.head.register_forward_hook(lambda _module, args, _out: captured.append(args[0][:, 0]))
    rows: dict[str, list] = {k: [] for k in ("keypoint", "likeliest patch", "locate read-out", *POSITIONS)}
    centres = patch_centres(round(agent.frame_tokens**0.5))
    bins = torch.linspace(-1, 1, agent.finder.bins)
    try:
        for b in episodes.chunks(64):
            _, found = agent(b.text, b.text_mask, b.frames, b.valid, effector=b.effector, find=True)
            patches = found.patches[:, 0]
            rows["keypoint"].append(keypoint(patches))
            rows["likeliest patch"].append(centres[patches.argmax(-1)])
            rows["locate read-out"].append(found.located[:, 0].softmax(-1) @ bins)
            for name in POSITIONS:
                rows[name].append(getattr(b, name)[:, 0])
    finally:
        hook.remove()
    return {"states": torch.cat(captured).numpy()} | {k: torch.cat(v).numpy() for k, v in rows.items()}


def ridge(x: np.ndarray, y: np.ndarray, strength: float = 1e-2) -> np.ndarray:
    """Least squares with an intercept and an L2 penalty: weights [D + 1, 2]."""
    x1 = np.c_[x, np.ones(len(x))]
    return np.linalg.solve(x1.T @ x1 + strength * np.eye(x1.shape[1]), x1.T @ y)


def errors(guess: np.ndarray, truth: np.ndarray) -> str:
    """Table cells: quantiles of the larger axis's error, then the RMSE per axis."""
    worst = np.abs(guess - truth).max(axis=1)
    cells = [f"{q:.3f}" for q in np.quantile(worst, [0.5, 0.75, 0.9, 0.95])]
    return " | ".join([*cells, f"{np.sqrt(((guess - truth) ** 2).mean()):.3f}"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=str(DEFAULT_AGENT), help="an agent trained with the finder")
    parser.add_argument("--demos", required=True, help="its demonstrations folder")
    parser.add_argument("--val-episodes", type=int, default=64, help="held out, as in training (default 64)")
    parser.add_argument("--fit-episodes", type=int, default=300, help="training episodes the probes fit on")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    agent = Agent.from_pretrained(args.checkpoint)
    if agent.finder is None:
        parser.error(f"{args.checkpoint} has no finder: train it with --find-weight")
    demos = Demos(args.demos)
    (trained_on,), held = split_episodes(demos, [len(demos.episodes)], args.val_episodes)
    picked = np.random.default_rng(args.seed).choice(len(trained_on), args.fit_episodes, replace=False)
    fit = reads(agent, Episodes(demos, [trained_on[i] for i in picked], agent.cameras, 1, agent.tokenize))
    test = reads(agent, Episodes(demos, held, agent.cameras, 1, agent.tokenize))
    print(f"{args.checkpoint}: {len(test['named'])} held-out frames ({len(held)} episodes), probes fitted on "
          f"{len(fit['named'])} frames ({args.fit_episodes} training episodes)\n")  # fmt: skip
    print("the named block, table units | larger axis's error: median | 75% | 90% | 95% | RMSE per axis |")
    print("|---|---:|---:|---:|---:|---:|")
    probe = np.c_[test["states"], np.ones(len(test["states"]))] @ ridge(fit["states"], fit["named"])
    for name in ("keypoint", "likeliest patch", "locate read-out"):
        print(f"| {name} | {errors(test[name], test['named'])} |")
    print(f"| probe of the action states | {errors(probe, test['named'])} |")
    print("\nprobes of the action states | RMSE per axis | guessing the mean | frames |\n|---|---:|---:|---:|")
    for name in POSITIONS:
        seen, known = np.isfinite(fit[name]).all(1), np.isfinite(test[name]).all(1)
        weights = ridge(fit["states"][seen], fit[name][seen])
        guess = np.c_[test["states"][known], np.ones(known.sum())] @ weights
        mean = np.broadcast_to(fit[name][seen].mean(0), guess.shape)
        rmse = [np.sqrt(((g - test[name][known]) ** 2).mean()) for g in (guess, mean)]
        print(f"| {name} | {rmse[0]:.3f} | {rmse[1]:.3f} | {known.sum()} |")


if __name__ == "__main__":
    main()
