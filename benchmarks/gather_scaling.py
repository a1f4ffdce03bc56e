"""Gather scaling: one GATS layer costs O(T * sum N_m * d), never O(T^2) (paper section 2.1).

Measures forward + backward of one ``gats_mm.GATSLayer`` over three interleaved, steered streams
("text", "image", "action"; N_m = 16/16/8, GATS width 64, 4 heads, batch 1) for T total tokens,
split 1/4, 1/2, 1/4 across the streams. Each stream spreads its tokens evenly over the same T/4
steps, so the streams interleave in time and several tokens share a step. The readout weights are
randomised so the layer does real work. Beside it, the dense-masked reference
``gats_mm.core.reference.dense_gats_layer`` (O(T^2 d) time and memory), skipped where its estimated
memory or time would be too large. Defaults: T = 1k, 2k, 4k, 8k; the fast layer is timed in 7
rounds of every size (median per size); the dense one at 1k only (~1.5 GB; 2k needs ~5.8 GB).

How to read it: with fixed windows N_m the layer is linear in T, so t(T)/t(1k) should track
T/1k (8 at 8k; the goal allows 9). The dense column grows ~4x per doubling.
"""

from __future__ import annotations

import argparse
import statistics

import torch
from timing import time_ms
from torch import nn

from gats_mm import GATSLayer, Modality
from gats_mm.core.reference import dense_gats_layer

STREAMS = {"text": (48, 16, 0.25), "image": (96, 16, 0.5), "action": (32, 8, 0.25)}  # width, N_m, share of T


def make_inputs(total: int, device: str) -> tuple[dict, dict]:
    n_steps = total // 4
    xs, steps = {}, {}
    for name, (width, _, share) in STREAMS.items():
        n = int(total * share)
        xs[name] = torch.randn(1, n, width, device=device, requires_grad=True)
        steps[name] = torch.arange(n, device=device) * n_steps // n
    return xs, steps


def dense_bytes(total: int, width: int) -> float:
    """Peak memory of the reference fwd+bwd: ~6 live [T_q, T, d] float tensors per steered query stream
    (measured: 1.5 GB at T = 1k, 5.8 GB at 2k on CPU)."""
    return sum(6 * int(total * share) * total * width * 4 for _, _, share in STREAMS.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1024, 2048, 4096, 8192])
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--dense-max-gb", type=float, default=4.0)
    parser.add_argument("--dense-max-s", type=float, default=20.0)
    args = parser.parse_args()
    torch.manual_seed(0)

    modalities = [Modality(name, width=w, context=n, steered=True) for name, (w, n, _) in STREAMS.items()]
    layer = GATSLayer(modalities, width=args.width, heads=4, mlp_width=4 * args.width).to(args.device)
    for readout in layer.readout.values():
        nn.init.normal_(readout.weight, std=0.02)

    def fwd_bwd(fn, xs, steps):
        def run():
            out = fn(layer, xs, steps)
            sum(o.square().mean() for o in out.values()).backward()

        return run

    def fast(layer, xs, steps):
        return layer(xs, steps)

    contexts = "/".join(str(n) for _, n, _ in STREAMS.values())
    print(f"GATSLayer fwd+bwd, 3 steered streams (T split 1/4 text, 1/2 image, 1/4 action), N_m = {contexts},")
    print(f"d = {args.width}, 4 heads, batch 1, device {args.device}, median of {args.repeats}")
    print()
    # The fast layer: 2 warm-up runs per size, then `repeats` rounds that time every size in turn,
    # so changes in machine load hit all sizes alike.
    runs = {total: fwd_bwd(fast, *make_inputs(total, args.device)) for total in args.sizes}
    for run in [*runs.values()] * 2:
        run()
    times = {total: [] for total in args.sizes}
    for _ in range(args.repeats):
        for total, run in runs.items():
            times[total].append(time_ms(run, args.device))
    fast_ms = {total: statistics.median(t) for total, t in times.items()}

    print("| T | fast ms | dense ms | fast t(T)/t(1k) |")
    print("|---:|---:|---:|---:|")
    dense_last = None
    for total in args.sizes:
        # The dense reference grows as T^2: predict its time from the last measured size first.
        predicted_s = None if dense_last is None else dense_last[1] * (total / dense_last[0]) ** 2 / 1000
        too_big = dense_bytes(total, args.width) > args.dense_max_gb * 2**30
        if too_big or (predicted_s is not None and predicted_s > args.dense_max_s):
            dense = "skipped"
        else:
            run = fwd_bwd(dense_gats_layer, *make_inputs(total, args.device))
            run()  # warm-up
            dense_ms = statistics.median(time_ms(run, args.device) for _ in range(max(1, args.repeats // 2)))
            dense_last, dense = (total, dense_ms), f"{dense_ms:.1f}"
        ratio = fast_ms[total] / fast_ms[args.sizes[0]]
        print(f"| {total} | {fast_ms[total]:.1f} | {dense} | {ratio:.2f} |", flush=True)
    print()
    print(f"gather_scaling t({args.sizes[-1] / 1024:g}k)/t({args.sizes[0] / 1024:g}k): {ratio:.2f} (goal <= 9)")


if __name__ == "__main__":
    main()
