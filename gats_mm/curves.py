"""Learning curves: the JSON-lines logs every training recipe writes, read back and plotted.

Each line of a log is one record, e.g. ``{"step": 50, "loss": 4.1, "val_loss": 4.3, ...}``.
``plot`` draws chosen keys of one or more runs against ``step`` (the paper's Figure 9 puts the
ViT pretraining run and the bimodal run on one such plot).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path


def read_log(path: str | Path) -> list[dict]:
    """The records of a JSON-lines log, in order. A broken line is a ``ValueError`` naming it."""
    path = Path(path)
    records = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}:{number}: not a JSON record ({error.msg})") from None
    if not records:
        raise ValueError(f"{path}: no records")
    return records


def plot(
    runs: Sequence[tuple[str, Sequence[dict]]],
    keys: Sequence[str],
    out: str | Path,
    title: str = "",
    ylabel: str = "loss",
) -> Path:
    """Plot ``keys`` against ``step`` for each (label, records) run into the image file ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    figure, axes = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for label, records in runs:
        for key in keys:
            points = [(r["step"], r[key]) for r in records if r.get(key) is not None]
            if not points:
                raise ValueError(f"run {label!r} has no {key!r} values")
            steps, values = zip(*points, strict=True)
            axes.plot(steps, values, marker=".", label=f"{label}: {key}" if len(keys) > 1 else label)
    axes.set_xlabel("step")
    axes.set_ylabel(ylabel)
    axes.set_title(title)
    axes.grid(alpha=0.3)
    axes.legend()
    figure.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out)
    plt.close(figure)
    return out
