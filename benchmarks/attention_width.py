"""Attention's cost against its heads' width on this device.

One forward and backward of attention at the bimodal GATS's shapes in training: batch 32, 256
image queries, 320 keys (the image's 256 and a 64-slot caption window) with a key mask, total
width 128 cut into 16 heads of 8, 8 of 16 or 4 of 32 channels; and the image-only shape (256
keys, no mask). Two columns: PyTorch's ``F.scaled_dot_product_attention`` as called, and
:func:`gats_mm.core.gats.attention`, which on CPU zero-pads heads narrower than 16 channels to 16. The
same FLOPs in every row of a shape: a kernel that cost what the FLOPs cost would give one time.
Medians of ``--repeats`` timed calls after two warm-ups.
"""

from __future__ import annotations

import argparse
import statistics

import torch
import torch.nn.functional as F
from timing import processor, time_ms

from gats_mm.core.gats import attention

WIDTH, BATCH, QUERIES = 128, 32, 256


def timed(fn, q, k, v, allowed, repeats: int, device: str) -> float:
    """Median milliseconds of forward + backward of ``fn`` after two warm-ups."""

    def step() -> None:
        fn(q, k, v, allowed).sum().backward()

    for _ in range(2):
        step()
    return statistics.median(time_ms(step, device) for _ in range(repeats))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    g = torch.Generator().manual_seed(0)
    plain = lambda q, k, v, allowed: F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)  # noqa: E731
    print(f"Attention forward + backward, device {args.device} ({processor(args.device)}), torch {torch.__version__}")
    print()
    print("| keys | heads x channels | SDPA ms | gats.attention ms | ratio |")
    print("|---|---|---:|---:|---:|")
    for keys, masked in ((320, True), (256, False)):
        for heads in (16, 8, 4):
            c = WIDTH // heads
            q, k, v = (
                torch.randn(BATCH, heads, n, c, generator=g).to(args.device).requires_grad_()
                for n in (QUERIES, keys, keys)
            )
            allowed = (torch.rand(BATCH, 1, 1, keys, generator=g) > 0.1).to(args.device) if masked else None
            ms = [timed(fn, q, k, v, allowed, args.repeats, args.device) for fn in (plain, attention)]
            label = f"{keys}{', masked' if masked else ''}"
            print(f"| {label} | {heads} x {c} | {ms[0]:.1f} | {ms[1]:.1f} | {ms[1] / ms[0]:.2f} |")


if __name__ == "__main__":
    main()
