"""The ``gats-mm`` command line."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gats-mm", description="GATS: Gather-Attend-Scatter (Zolna et al., 2024).")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    example = commands.add_parser("example", help="compose three components through GATS and print what it did")
    example.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    example.add_argument("--train-steps", type=int, default=30, help="training steps of the toy task (default 30)")
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        if args.command == "example":
            from gats_mm.example import run

            if args.train_steps < 0:
                raise ValueError("--train-steps must be >= 0")
            run(seed=args.seed, train_steps=args.train_steps)
    except (ValueError, OSError) as error:
        print(f"gats-mm {args.command}: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
