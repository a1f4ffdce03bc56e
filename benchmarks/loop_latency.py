"""The demo's loop as a user waits for it: a prompt's MaskGIT iterations, the caption, and the whole
request through the served page (section 5: text -> image -> caption with one bimodal model).

    python benchmarks/loop_latency.py                   # the shipped bimodal model, 10 repeats
    python benchmarks/loop_latency.py --samples 1 16    # the demo's default and its largest grid
    python benchmarks/loop_latency.py --candidates 1    # each sample drawn once, nothing to choose

For each sample count (images drawn from one prompt, the demo's "Samples" slider; its default is
1), in turns so that the host's load changes hit every part alike:

- ``MaskGIT``: :meth:`gats_mm.inference.loop.Loop.generate` to its finished images (``--iterations``
  image-step evaluations, classifier-free guidance as the demo's default, so two passes each, for
  each of ``--candidates`` drawings per sample, the demo's default, and the choice among them);
- ``caption``: :meth:`Loop.caption` of those images (greedy, cached decoding);
- ``loop in process``: both, one after the other;
- ``demo request``: the page's ``/generate`` endpoint, which streams every iteration's picture and
  answers with the captions and their verdicts, called through ``gradio_client`` as a user's
  client would, the page served in this process on a free local port.

Median milliseconds over ``--repeats`` after one warm-up call each, and MaskGIT's images a second.
A timing, not a test: nothing here is asserted. Needs the ``demo`` extra (Gradio).
"""

from __future__ import annotations

import argparse
import socket
import statistics
from pathlib import Path

import torch
from timing import processor, time_ms

from gats_mm.inference.loop import MAX_SAMPLES, Loop
from gats_mm.inference.text_to_image import DEFAULT_CANDIDATES, DEFAULT_GUIDANCE, DEFAULT_TEMPERATURE
from gats_mm.paths import DEFAULT_BIMODAL, DEFAULT_VQ

PROMPT = "An image of a red star in the top left corner."
GOAL_MS = 1000.0  # the whole loop for one sample


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_BIMODAL)
    parser.add_argument("--vq", type=Path, default=DEFAULT_VQ)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--samples", type=int, nargs="+", default=[1, 4], help=f"sample counts, 1..{MAX_SAMPLES}")
    parser.add_argument("--iterations", type=int, default=8, help="MaskGIT iterations (default 8, the demo's)")
    parser.add_argument(
        "--candidates", type=int, default=DEFAULT_CANDIDATES, help=f"drawings per sample (default {DEFAULT_CANDIDATES})"
    )
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()

    from gradio_client import Client

    from gats_mm.demo import serve

    loop = Loop.from_pretrained(args.checkpoint, args.vq, args.device)
    port = free_port()
    page = serve(loop, port=port, block=False)
    client = Client(f"http://127.0.0.1:{port}/", verbose=False)

    def draw(samples: int):
        """The finished images: the last of what the demo's stream yields."""
        return list(loop.generate(PROMPT, args.iterations, DEFAULT_GUIDANCE, 0, samples, args.candidates))[-1][1]

    rows = []
    try:
        for samples in args.samples:
            images = draw(samples)
            parts = {
                "MaskGIT": lambda s=samples: draw(s),
                "caption": lambda im=images: loop.caption(im),
                "loop in process": lambda s=samples: loop.caption(draw(s)),
                "demo request": lambda s=samples: client.predict(
                    PROMPT,
                    args.iterations,
                    DEFAULT_GUIDANCE,
                    0,
                    s,
                    args.candidates,
                    DEFAULT_TEMPERATURE,
                    api_name="/generate",
                ),
            }
            times = {name: [] for name in parts}
            for fn in parts.values():  # warm-up
                fn()
            for _ in range(args.repeats):
                for name, fn in parts.items():
                    times[name].append(time_ms(fn, args.device))
            rows.append((samples, {name: statistics.median(t) for name, t in times.items()}))
    finally:
        client.close()
        page.close()

    print(
        f"{args.checkpoint.name}, {args.iterations} MaskGIT iterations, guidance {DEFAULT_GUIDANCE}, "
        f"{args.candidates} candidates per sample, prompt {PROMPT!r}"
    )
    print(f"device {args.device} ({processor(args.device)}), torch threads {torch.get_num_threads()}")
    print(f"median of {args.repeats} after a warm-up, in turns")
    print()
    print("| samples | MaskGIT ms | MaskGIT images/s | caption ms | loop in process ms | demo request ms |")
    print("|---:|---:|---:|---:|---:|---:|")
    for samples, ms in rows:
        print(
            f"| {samples} | {ms['MaskGIT']:.0f} | {1000 * samples / ms['MaskGIT']:.1f} | {ms['caption']:.0f} "
            f"| {ms['loop in process']:.0f} | {ms['demo request']:.0f} |"
        )
    one = dict(rows).get(1)
    if one is not None:
        print()
        print(f"loop_latency demo request, one sample: {one['demo request']:.0f} ms (goal < {GOAL_MS:.0f} ms)")


if __name__ == "__main__":
    main()
