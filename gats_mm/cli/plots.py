"""``gats-mm plot`` and ``gats-mm swap``: learning curves, and the GATS swap measured from two
runs' logs (section 5.3, Figure 9)."""

from __future__ import annotations

import argparse
from pathlib import Path

from gats_mm.flags import with_example


def add(commands) -> None:
    curves = commands.add_parser(
        "plot",
        help="plot learning curves from training logs (JSON lines)",
        **with_example("gats-mm plot --log ViT=docs/results/vit_curve.jsonl --key val_loss -o curve.png"),
    )
    curves.add_argument(
        "--log", action="append", required=True, metavar="LABEL=PATH", help="a run's log; repeat for several runs"
    )
    curves.add_argument("--key", action="append", required=True, help="a logged value to plot, e.g. val_loss; repeat")
    curves.add_argument("-o", "--out", type=Path, required=True, help="output image file (PNG)")
    curves.add_argument("--title", default="", help="plot title")
    curves.set_defaults(handler=_plot)

    swap = commands.add_parser(
        "swap",
        help="the GATS swap, measured: bimodal vs ViT MaskGIT validation loss",
        **with_example(
            "gats-mm swap --vit-log docs/results/vit_five_stages_curve.jsonl "
            "--bimodal-log docs/results/bimodal_w256_2800_curve.jsonl -o swap.png"
        ),
    )
    swap.add_argument("--vit-log", type=Path, required=True, help="the ViT pretraining run's log (JSON lines)")
    swap.add_argument("--bimodal-log", type=Path, required=True, help="the bimodal run's log (JSON lines)")
    swap.add_argument("-o", "--out", type=Path, required=True, help="output image file (PNG)")
    swap.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    swap.set_defaults(handler=_swap)


def _plot(args: argparse.Namespace) -> None:
    from gats_mm.train.curves import plot, read_log

    runs = []
    for spec in args.log:
        label, _, path = spec.rpartition("=")
        runs.append((label or Path(path).parent.name, read_log(path)))
    print(f"curves saved to {plot(runs, args.key, args.out, args.title)}")


def _swap(args: argparse.Namespace) -> dict:
    from gats_mm.train.curves import read_log, swap_figure, swap_ratio

    vit, bimodal = read_log(args.vit_log), read_log(args.bimodal_log)
    swap_figure(vit, bimodal, args.out)
    return {**swap_ratio(vit, bimodal), "figure": str(args.out)}
