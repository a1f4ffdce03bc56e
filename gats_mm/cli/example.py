"""``gats-mm example``: three toy components composed through GATS, trained a few steps
(:mod:`gats_mm.core.example`)."""

from __future__ import annotations

import argparse

from gats_mm.flags import COUNT, with_example


def add(commands) -> None:
    example = commands.add_parser(
        "example",
        help="compose three components through GATS and print what it did",
        **with_example("gats-mm example"),
    )
    example.add_argument("--seed", type=COUNT, default=0, help="random seed (default 0)")
    example.add_argument("--train-steps", type=COUNT, default=30, help="training steps of the toy task (default 30)")
    example.set_defaults(handler=_example)


def _example(args: argparse.Namespace) -> None:
    from gats_mm.core.example import run

    run(seed=args.seed, train_steps=args.train_steps)
