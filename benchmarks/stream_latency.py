"""Streaming latency: per-step cost of a GATS session does not grow with the episode (section 2.2).

An agent-like session of three streams (width 128, depth 4, 4 heads each): "text", an LM with
unbounded context, unsteered, fed a 16-token instruction at step 0; then per env step t >= 1 one
frame of 16 "image" tokens (VQ ids, a vision model with context = 4 steps) and 8 "action"
embeddings (a ``vocab_size=None`` model with context = 4 steps), both steered. GATS: 2 layers,
width 64, 4 heads, N_m = 16 text / 64 image / 32 action tokens (4 frames, 4 actions).

Each ``session.step({"image": ..., "action": ...}, step=t)`` runs under ``torch.inference_mode``
and is timed alone; a row is the median over a window of 20 steps around the row's step, with the
cache sizes (``session.cache_size()``, key columns per component) after the window. Each row has its
own session, advanced (untimed) to the window's start, so the step-1000 row has run the whole
episode; the windows are then timed in turns, a step of each session at a time.

How to read it: every component but the instruction-only LM has a bounded context and GATS keeps
N_m tokens per stream, so caches stop growing after 4 steps and t(1000)/t(10) should be ~1.
"""

from __future__ import annotations

import argparse
import functools
import statistics

import torch
from timing import time_ms

from gats_mm import GATS, Composite, Modality, Transformer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=20, help="steps per measured window")
    parser.add_argument("--steps", type=int, default=1000, help="the last window ends here")
    parser.add_argument("--width", type=int, default=128)
    args = parser.parse_args()
    torch.manual_seed(0)
    dev, w, window = args.device, args.width, args.repeats

    components = {
        "text": Transformer(vocab_size=512, width=w, depth=4, heads=4),
        "image": Transformer(vocab_size=513, width=w, depth=4, heads=4, context=4),
        "action": Transformer(vocab_size=None, width=w, depth=4, heads=4, context=4),
    }
    gats = GATS(
        [
            Modality("text", width=w, context=16, steered=False),
            Modality("image", width=w, context=64),
            Modality("action", width=w, context=32),
        ],
        depth=2,
        width=64,
        heads=4,
    )
    model = Composite(components, gats, placement="paper").to(dev).eval()

    def frame() -> dict[str, torch.Tensor]:
        return {"image": torch.randint(513, (1, 16), device=dev), "action": torch.randn(1, 8, w, device=dev)}

    # One session per row, each advanced untimed to just before its window (the last one runs
    # the whole episode). Then the windows are timed in turns, one step of each session at a time,
    # so changes in machine load hit every row alike.
    centres = sorted({10, 100, args.steps // 2, args.steps})
    firsts = [max(1, c - window // 2) for c in centres]
    times = {c: [] for c in centres}
    with torch.inference_mode():
        sessions = []
        for first in firsts:
            session = model.session(batch_size=1)
            session.step({"text": torch.randint(512, (1, 16), device=dev)}, step=0)
            for t in range(1, first):
                session.step(frame(), step=t)
            sessions.append(session)
        for _ in range(3):  # warm-up: evaluate a step without committing it
            for session, first in zip(sessions, firsts, strict=True):
                session.step(frame(), step=first, commit=False)
        for i in range(window):
            for session, first, centre in zip(sessions, firsts, centres, strict=True):
                step = functools.partial(session.step, frame(), step=first + i)
                times[centre].append(time_ms(step, dev))
    rows = [
        (c, f, f + window - 1, statistics.median(times[c]), s.cache_size())
        for c, f, s in zip(centres, firsts, sessions, strict=True)
    ]

    print(f"Session.step latency, batch 1, components {w} wide x 4 blocks, GATS 2 x 64; per step 16 image ids +")
    print(f"8 action embeddings (both context 4 steps); 16-token instruction at step 0; device {dev}")
    print()
    print("| step | steps timed | median ms | cache size (key columns) |")
    print("|---:|---|---:|---|")
    for centre, first, end, ms, cache in rows:
        print(f"| {centre} | {first}..{end} | {ms:.2f} | {', '.join(f'{k} {v}' for k, v in cache.items())} |")
    print()
    ms = {centre: value for centre, _, _, value, _ in rows}
    print(f"stream_latency t({args.steps})/t(10): {ms[args.steps] / ms[10]:.2f} (goal <= 1.2)")


if __name__ == "__main__":
    main()
