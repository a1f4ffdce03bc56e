"""Can the agent's GATS find what a frame shows? Two positions, read by the whole agent.

The agent of ``gats-mm train agent`` (frozen LM and vision model, GATS and action model from
scratch, one frame of context), with its action head asked for a position instead of an
action, 9 bins per axis, on the first frame of each demonstration (``gats-mm agent demos``):

- ``named``: the block the instruction names first (the one it moves), with proprioception
  on as in training. To act, the agent must do this: find a block by its colour and shape.
- ``effector``: the end effector's own position, proprioception off. One white disc, the same
  in every frame: no instruction needed.

The last ``--held-out`` episodes are held out. Prints the held-out cross-entropy (both axes,
nats) every 100 steps (Adam, lr 1e-3, batch 16) and the marginal entropy of the bins, the
loss of a model that sees nothing.

    python benchmarks/search_probe.py --demos data/demos10k
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F

from gats_mm.agent.demos import Demos
from gats_mm.agent.find import position_bins
from gats_mm.agent.train import build_agent

TARGETS = ("named", "effector")


def positions(demos: Demos, episodes: list[dict], target: str) -> np.ndarray:
    """The target's (x, y) at each episode's first frame, float [E, 2]."""
    starts = [e["start"] for e in episodes]
    if target == "effector":
        return demos.effector[starts]
    if demos.named is None:
        raise SystemExit("the demonstrations hold no named-block positions: run gats-mm agent add-positions on them")
    return demos.named[starts]


def marginal_entropy(train: torch.Tensor, held: torch.Tensor) -> float:
    """Cross-entropy of the held-out bins under the training bins' frequencies, mean of the axes."""
    counts = [torch.bincount(train[:, k], minlength=9).float() + 1 for k in range(2)]
    return float(np.mean([-(c / c.sum()).log()[held[:, k]].mean().item() for k, c in enumerate(counts)]))


def probe_loss(agent, data: tuple, rows: list[int]) -> torch.Tensor:
    """Cross-entropy of the agent's position bins for episodes ``rows``; data = (texts, frames
    [E, 1, 256], effector [E, 1, 2], bins [E, 2])."""
    texts, frames, effector, bins = data
    text, mask = agent.tokenize([texts[i] for i in rows])
    valid = torch.ones(len(rows), 1, dtype=torch.bool)
    logits = agent(text, mask, {"top": frames[rows]}, valid, effector=effector[rows])
    return F.cross_entropy(logits[:, 0].flatten(0, 1), bins[rows].flatten())


def train_probe(agent, data: tuple, train: int, steps: int) -> list[float]:
    """Train on episodes [0, train), the held-out loss of the rest after every 100 steps."""
    optimizer = torch.optim.Adam([p for p in agent.parameters() if p.requires_grad], lr=1e-3)
    rng, losses, total = np.random.default_rng(0), [], len(data[0])
    for step in range(1, steps + 1):
        loss = probe_loss(agent, data, rng.integers(train, size=16).tolist())
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 100 == 0:
            agent.eval()
            with torch.no_grad():
                chunks = [list(range(i, min(i + 64, total))) for i in range(train, total, 64)]
                losses.append(
                    sum(probe_loss(agent, data, rows).item() * len(rows) for rows in chunks) / (total - train)
                )
            agent.train()
    return losses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demos", required=True)
    parser.add_argument("--vit", default="checkpoints/tiny/vit")
    parser.add_argument("--episodes", type=int, default=10000, help="first frames of this many episodes")
    parser.add_argument("--held-out", type=int, default=256)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--targets", nargs="+", choices=TARGETS, default=list(TARGETS))
    args = parser.parse_args()
    demos = Demos(args.demos)
    if demos.effector is None:
        raise SystemExit(f"{args.demos} holds no effector positions")
    episodes = demos.episodes[: args.episodes]
    train = len(episodes) - args.held_out
    if train < 1:
        raise SystemExit(f"--episodes {args.episodes} leaves nothing to train on after --held-out {args.held_out}")
    frames = torch.from_numpy(demos.codes[[e["start"] for e in episodes], 0].astype(np.int64))[:, None]
    effector = torch.from_numpy(demos.effector[[e["start"] for e in episodes]])[:, None]
    texts = [e["instruction"] for e in episodes]
    print(f"held-out loss (nats, both axes) every 100 steps; {train} training episodes, {args.held_out} held out")
    for target in args.targets:
        bins = position_bins(torch.from_numpy(positions(demos, episodes, target)), 9)
        torch.manual_seed(0)
        agent = build_agent(args.vit, context=1, proprioception=target == "named")
        start = time.perf_counter()
        losses = train_probe(agent, (texts, frames, effector, bins), train, args.steps)
        entropy = marginal_entropy(bins[:train], bins[train:])
        print(
            f"{target:>8} | marginal {entropy:.2f} | "
            + " ".join(f"{x:.2f}" for x in losses)
            + f" | {time.perf_counter() - start:.0f} s"
        )


if __name__ == "__main__":
    main()
