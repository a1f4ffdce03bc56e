"""Command-line flags checked as they are parsed: an out-of-range value is refused by argparse
with the flag's own name (``argument --guidance: must lie in 0..20, got -5``), before any work.
Imports nothing of ours, so every command's parser can use it without loading torch."""

from __future__ import annotations

import argparse


def ranged(kind: type, low: float | None = None, high: float | None = None):
    """An argparse ``type``: ``kind`` (int or float) in low..high (``high`` None: no upper bound)."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{'a whole number' if kind is int else 'a number'} expected, got {text!r}"
            ) from None
        if value != value or (low is not None and value < low) or (high is not None and value > high):
            bounds = f"lie in {low:g}..{high:g}" if high is not None else f"be >= {low:g}"
            raise argparse.ArgumentTypeError(f"must {bounds}, got {text}")
        return value

    return parse


POSITIVE, COUNT = ranged(int, 1), ranged(int, 0)  # counts of steps, items, ...; seeds and offsets
FRACTION = ranged(float, 0.0, 1.0)
NON_NEGATIVE = ranged(float, 0.0)


def with_example(command: str) -> dict:
    """``add_parser`` keywords that end a command's ``--help`` with ``command`` as its example.

    The raw formatter keeps the example on one line, as typed, so that it can be pasted whatever
    the terminal's width; the arguments' help is wrapped as before.
    """
    return {"epilog": f"Example: {command}", "formatter_class": argparse.RawDescriptionHelpFormatter}
