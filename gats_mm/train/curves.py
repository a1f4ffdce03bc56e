"""Learning curves: the JSON-lines logs every training recipe writes, read back and plotted.

Each line of a log is one record, e.g. ``{"step": 50, "loss": 4.1, "val_loss": 4.3, ...}``.
``plot`` draws chosen keys of one or more runs against ``step``. ``swap_ratio`` and
``swap_figure`` measure the GATS swap as the paper's Figure 9 does (section 5.3): how soon the
bimodal run's MaskGIT validation loss reaches the ViT pretraining run's final value.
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


def final_value(records: Sequence[dict], key: str) -> tuple[int, float]:
    """(step, value) of the last record that has ``key``."""
    steps, values = _series(records, key)
    return steps[-1], values[-1]


def first_step_at_or_below(records: Sequence[dict], key: str, target: float) -> int | None:
    """The first logged step whose ``key`` is <= ``target`` (None if it never gets there)."""
    return next((r["step"] for r in records if r.get(key) is not None and r[key] <= target), None)


def swap_ratio(vit: Sequence[dict], bimodal: Sequence[dict], key: str = "val_loss") -> dict:
    """Section 5.3, Figure 9: steps the bimodal run needs to first reach the ViT run's final
    ``key``, over the ViT run's total steps (the paper: 50k / 750k ~ 0.07). ``ratio`` is None
    when the bimodal run never reaches it."""
    vit_steps, target = final_value(vit, key)
    reached = first_step_at_or_below(bimodal, key, target)
    return {
        "key": key,
        "vit_final": target,
        "vit_steps": vit_steps,
        "bimodal_steps_to_reach": reached,
        "bimodal_steps": final_value(bimodal, key)[0],
        "ratio": None if reached is None else reached / vit_steps,
    }


def swap_figure(vit: Sequence[dict], bimodal: Sequence[dict], out: str | Path) -> Path:
    """The paper's Figure 9 on our runs: top, the MaskGIT validation loss of the ViT run and of
    the bimodal run, with the ViT's final value dashed; bottom, the bimodal run's caption losses."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    figure, (top, bottom) = plt.subplots(2, 1, figsize=(6.4, 6.4), dpi=120, sharex=True)
    for label, records in (("ViT pretraining", vit), ("bimodal (new GATS)", bimodal)):
        top.plot(*_series(records, "val_loss"), marker=".", label=label)
    top.axhline(final_value(vit, "val_loss")[1], color="grey", linestyle="--", linewidth=1, label="ViT final")
    top.set_ylabel("MaskGIT validation loss")
    for key, label in (("val_caption_loss", "validation"), ("caption_loss", "training")):
        if any(r.get(key) is not None for r in bimodal):
            bottom.plot(*_series(bimodal, key), marker=".", label=f"bimodal caption loss, {label}")
    bottom.set_ylabel("next-token loss")
    bottom.set_xlabel("step")
    for axes in (top, bottom):
        axes.grid(alpha=0.3)
        axes.legend()
    figure.tight_layout()
    return _save(figure, out)


def _series(records: Sequence[dict], key: str) -> tuple[list[int], list[float]]:
    points = [(r["step"], r[key]) for r in records if r.get(key) is not None]
    if not points:
        raise ValueError(f"no {key!r} values in the log")
    steps, values = zip(*points, strict=True)
    return list(steps), list(values)


def _save(figure, out: str | Path) -> Path:
    from matplotlib import pyplot as plt

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out)
    plt.close(figure)
    return out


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
            if not any(r.get(key) is not None for r in records):
                raise ValueError(f"run {label!r} has no {key!r} values")
            axes.plot(*_series(records, key), marker=".", label=f"{label}: {key}" if len(keys) > 1 else label)
    axes.set_xlabel("step")
    axes.set_ylabel(ylabel)
    axes.set_title(title)
    axes.grid(alpha=0.3)
    axes.legend()
    figure.tight_layout()
    return _save(figure, out)
