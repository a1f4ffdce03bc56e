"""The agent in real time (paper section 4.2): control steps per second through a session, and
latency early vs late in an episode.

The agent is the shipped one's widths and depths (``gats_mm.agent.train.build_agent`` on the
shipped ViT: the tiny LM and vision model, an action model of width 64 and depth 4, a 2-layer
GATS of width 64) with a frame context of ``--context`` (the paper's 4 by default; the shipped
agent's is 1), freshly initialised: cost does not depend on the trained weights. Per control step a
rollout feeds one frame (256 VQ codes) per camera, the effector's position and 8 action tokens,
with the instruction cached; classifier-free guidance (λ = 0.5) doubles the batch. ``--checkpoint``
times a trained agent instead: one told its state by its own perception (``gats-mm train goal``)
also runs its finder over each frame, in a perception pass before the step when its action tokens
are told the state, in the step's own pass when its state head alone is (the shipped agent's
``state_head_only``). Rendering is excluded; the VQ
encoding of the frame is timed separately (a camera frame must be encoded every step).

Columns: steps/s (the inverse of the median step latency over all ``--steps``), the median
latency of steps 1-10 ("step 5") and of steps 191-210 ("step 200"), their ratio, and the cache
sizes at the end.
"""

from __future__ import annotations

import argparse
import functools
import statistics

import torch
from timing import processor, time_ms

from gats_mm.agent.policy import Agent
from gats_mm.agent.train import build_agent
from gats_mm.models.vq import VQTokenizer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=220)
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--guidance", type=float, nargs="+", default=[0.5, 0.0])
    parser.add_argument("--context", type=int, default=4, help="frames the vision and action models see")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument(
        "--checkpoint",
        default=None,
        help="time this trained agent instead, at its own context (a goal-estimating agent's perception included)",
    )
    args = parser.parse_args()
    if args.steps < 210:
        parser.error("--steps must be >= 210 (the step-200 window)")
    torch.manual_seed(0)
    if args.checkpoint is None:
        agent = build_agent(context=args.context).to(args.device).eval()
    else:
        agent = Agent.from_pretrained(args.checkpoint).to(args.device)
        args.context = agent.vision.context
    vq = VQTokenizer.from_pretrained().to(args.device)
    threads = torch.get_num_threads()
    print(f"device {args.device} ({processor(args.device)}), torch threads {threads}, context {args.context}")
    print("| batch | λ | steps/s | ms @ step 5 | ms @ step 200 | ratio | VQ encode ms | cache (keys) |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for batch in args.batch:
        text, mask = agent.tokenize(["push the red moon to the top left corner"] * batch)
        frame = torch.randint(0, 512, (batch, 256), device=args.device)
        effector = torch.zeros(batch, 2, device=args.device)
        image = torch.randint(0, 256, (batch, 64, 64, 3), dtype=torch.uint8, device=args.device)
        encode = statistics.median(time_ms(functools.partial(vq.encode, image), args.device) for _ in range(10))
        for guidance in args.guidance:
            rollout = agent.rollout(text.to(args.device), mask.to(args.device), guidance)
            act = functools.partial(rollout.act, {"top": frame}, effector)
            times = [time_ms(act, args.device) for _ in range(args.steps)]
            early, late = statistics.median(times[:10]), statistics.median(times[190:210])
            rate = 1000 / statistics.median(times)
            print(
                f"| {batch} | {guidance} | {rate:.1f} | {early:.1f} | {late:.1f} | {late / early:.2f} "
                f"| {encode:.1f} | {rollout.session.cache_size()} |"
            )


if __name__ == "__main__":
    main()
