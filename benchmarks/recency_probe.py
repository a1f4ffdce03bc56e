"""Where a GATS query finds a patch: the recency embedding's start (``gats_mm.core.gats.recency_init``).

One real GATS layer, 8 learned queries and an MLP head learn to read the end effector's (x, y),
9 bins per axis, from frozen frame features: block ``--block`` of the shipped ViT's vision model
over demonstration frames (``gats-mm agent demos``). The first ``--train`` frames train (Adam,
lr 1e-3, batch 32), the rest are held out. Prints the held-out cross-entropy (both axes, nats)
every 100 steps for the image stream's recency table started at N(0, 0.02) and at the frame's
2-D patch positions (``Modality(grid=16)``). The bins' marginal entropy is about 2.15.

    python benchmarks/recency_probe.py --demos data/demos-prop
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from gats_mm.agent.demos import Demos
from gats_mm.core.gats import GATSLayer, Modality
from gats_mm.core.streams import StreamLayout
from gats_mm.core.transformer import Transformer
from gats_mm.models.vit import ViT

QUERIES = 8


def frame_features(vision: Transformer, codes: torch.Tensor, block: int) -> torch.Tensor:
    """codes [N, 256] -> the vision model's residual stream after ``block`` blocks [N, 256, D],
    as the GATS layer placed there gathers it (no final norm)."""
    out = []
    with torch.no_grad():
        for chunk in codes.split(100):
            layout = StreamLayout.build(
                chunk.shape[0], chunk.shape[1], torch.zeros(chunk.shape[1], dtype=torch.long), None
            )
            x, ctx = vision.embed(chunk, layout), vision.attention_context(layout, layout)
            for b in vision.blocks[:block]:
                x, _ = b(x, ctx)
            out.append(x)
    return torch.cat(out)


class Probe(nn.Module):
    """A GATS layer over (frame, queries); the queries' mean update feeds a 2 x 9 bin head."""

    def __init__(self, width: int, grid: int | None):
        super().__init__()
        frame = Modality("frame", width=width, context=256, steered=False, grid=grid)
        self.gats = GATSLayer([frame, Modality("query", width=64, context=QUERIES)], 64, 4, 256)
        self.queries = nn.Parameter(torch.randn(QUERIES, 64) * 0.02)
        self.head = nn.Sequential(nn.Linear(64, 256), nn.GELU(), nn.Linear(256, 18))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        b = features.shape[0]
        steps = {"frame": torch.zeros(256, dtype=torch.long), "query": torch.zeros(QUERIES, dtype=torch.long)}
        out = self.gats({"frame": features, "query": self.queries.expand(b, -1, -1)}, steps=steps)
        return self.head(out["query"].mean(1)).view(b, 2, 9)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demos", required=True)
    parser.add_argument("--vit", default="checkpoints/tiny/vit")
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--train", type=int, default=2500)
    parser.add_argument(
        "--block",
        type=int,
        default=2,
        help="vision blocks before the features (default 2: the agent's first GATS layer)",
    )
    parser.add_argument("--steps", type=int, default=1200)
    args = parser.parse_args()
    torch.manual_seed(0)
    demos = Demos(args.demos)
    if demos.effector is None:
        raise SystemExit(f"{args.demos} holds no effector positions")
    rows = np.random.default_rng(0).choice(len(demos.actions), args.frames, replace=False)
    vision = ViT.from_pretrained(args.vit).vision
    features = frame_features(vision, torch.from_numpy(demos.codes[rows][:, 0].astype(np.int64)), args.block)
    bins = torch.from_numpy(np.clip(np.floor((demos.effector[rows] + 1) / 2 * 9), 0, 8).astype(np.int64))
    held = slice(args.train, None)
    held_out = args.frames - args.train
    print(f"held-out loss (nats, both axes) after each 100 steps; {args.train} training frames, {held_out} held out")
    for name, grid in (("N(0, 0.02)", None), ("patch grid", vision.config["patch_grid"])):
        torch.manual_seed(0)
        probe = Probe(vision.width, grid)
        optimizer = torch.optim.Adam(probe.parameters(), lr=1e-3)
        start, losses = time.perf_counter(), []
        for step in range(1, args.steps + 1):
            batch = torch.randint(0, args.train, (32,))
            loss = F.cross_entropy(probe(features[batch]).flatten(0, 1), bins[batch].flatten())
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if step % 100 == 0:
                with torch.no_grad():
                    losses.append(F.cross_entropy(probe(features[held]).flatten(0, 1), bins[held].flatten()).item())
        print(f"{name:>11} | " + " ".join(f"{x:.2f}" for x in losses) + f" | {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
