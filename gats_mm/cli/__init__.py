"""The ``gats-mm`` command line: one module per command group, each registering its parsers and
the handler each runs (:mod:`gats_mm.cli.data`, :mod:`~gats_mm.cli.train`,
:mod:`~gats_mm.cli.generate`, :mod:`~gats_mm.cli.caption`, :mod:`~gats_mm.cli.demo`,
:mod:`~gats_mm.cli.evaluate`, :mod:`~gats_mm.cli.agent`, :mod:`~gats_mm.cli.plots`,
:mod:`~gats_mm.cli.example`). A handler imports what it runs, so that ``--help`` loads no heavy
library; one vocabulary holds across them (:mod:`gats_mm.cli.common`).

Exit codes: 0 when the command did its work (an output the model is unsure of is still produced,
with a one-line warning on stderr); 2 when it refused to start: a bad flag or value, or a path that
is not what its flag needs (nothing was read or written); 1 when it started and failed, or, for a
batch (``caption a.png b.png``), when some of its inputs failed (each named on stderr, the others
done); 130 when interrupted. Every error is one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys

from gats_mm import __version__
from gats_mm.cli import agent, caption, data, demo, evaluate, example, generate, plots, train
from gats_mm.cli.common import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_REFUSED, Parser, check_outputs, device, warn

GROUPS = (example, data, train, generate, caption, demo, plots, agent, evaluate)  # in --help's order


def parser() -> argparse.ArgumentParser:
    """The whole command line's parser: every group's commands."""
    root = Parser(prog="gats-mm", description="GATS: Gather-Attend-Scatter (Zolna et al., 2024).")
    root.add_argument("--version", action="version", version=f"gats-mm {__version__}")
    commands = root.add_subparsers(dest="command", metavar="COMMAND")
    for group in GROUPS:
        group.add(commands)
    return root


def _run(args: argparse.Namespace) -> dict | int | None:
    """Check the command line, then run the command's handler."""
    check_outputs(args)
    if getattr(args, "steps", None) is not None and hasattr(args, "iterations"):
        warn(args.command, "--steps is the old name of --iterations (MaskGIT iterations); use --iterations")
        args.iterations = args.steps
    if args.command == "train" and hasattr(args, "device"):
        from gats_mm.train import distributed

        if args.device is not None or "WORLD_SIZE" not in os.environ:
            distributed.use_device(device(args))
        from gats_mm.train.run import RunFinished

        try:
            return args.handler(args)
        except RunFinished as done:
            print(f"gats-mm train {args.action}: {done}; nothing left to do")
            return 0
    return args.handler(args)


def main(argv: list[str] | None = None) -> int:
    root = parser()
    args = root.parse_args(argv)
    if args.command is None:
        root.print_help(sys.stderr)
        return EXIT_REFUSED
    try:
        quiet = os.environ.get("RANK", "0") != "0"  # under torchrun only rank 0 prints and writes the result
        with contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext():
            result = _run(args)
        if isinstance(result, int):
            return result
        if result is not None and not quiet:
            text = json.dumps(result, indent=2)
            print(text)
            if args.json is not None:
                args.json.parent.mkdir(parents=True, exist_ok=True)
                args.json.write_text(text + "\n")
    except KeyboardInterrupt:
        print(f"gats-mm {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    # Refused: asked for what cannot be done. A ValueError from deeper down is a value or a file
    # of the user's the work found wrong before writing anything; ImportError: an extra missing.
    except (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError, ImportError) as error:
        print(f"gats-mm {args.command}: error: {error}", file=sys.stderr)
        return EXIT_REFUSED
    except (OSError, RuntimeError, ArithmeticError) as error:
        print(f"gats-mm {args.command}: error: {error}", file=sys.stderr)
        return EXIT_FAILED
    return 0
