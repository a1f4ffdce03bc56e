"""How long ``gats-mm --help`` takes, and what it imports: the first thing a user runs.

    python benchmarks/cli_startup.py [--repeats 7]

Each row starts a fresh interpreter (``python -m gats_mm.cli ARGS``) and reports the median wall
time of ``--repeats`` runs, and which of torch, gradio and mujoco that run imported (none should:
the parsers are built from argparse and choice lists alone). ``import torch`` alone is the
reference row. Prints a table; nothing is asserted.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

HEAVY = ("torch", "gradio", "mujoco")
# The command, then every group's help (`gats-mm <group> --help`).
ROWS = [["--help"], ["--version"], *([group, "--help"] for group in ("data", "train", "eval", "agent", "generate"))]
PROBE = (
    "import contextlib, io, sys; from gats_mm.cli import main\n"
    "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit): main({args!r})\n"
    f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))"
)


def wall_ms(command: list[str], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run(command, check=True, capture_output=True)
        times.append(1000 * (time.perf_counter() - start))
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="runs per row, median reported (default 7)")
    args = parser.parse_args()
    print(f"CLI start-up, median of {args.repeats} fresh interpreters, Python {sys.version.split()[0]}")
    print(f"| {'command':<26} | {'ms':>7} | heavy imports |")
    print(f"| {'-' * 26} | {'-' * 6}: | {'-' * 13} |")
    for row in ROWS:
        ms = wall_ms([sys.executable, "-m", "gats_mm.cli", *row], args.repeats)
        probe = subprocess.run([sys.executable, "-c", PROBE.format(args=row)], capture_output=True, text=True)
        heavy = probe.stdout.strip() or "none"
        print(f"| {'gats-mm ' + ' '.join(row):<26} | {ms:7.0f} | {heavy:<13} |")
    ms = wall_ms([sys.executable, "-c", "import torch"], args.repeats)
    print(f"| {'(python -c import torch)':<26} | {ms:7.0f} | {'torch':<13} |")


if __name__ == "__main__":
    main()
