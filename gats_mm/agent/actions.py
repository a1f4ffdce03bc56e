"""The agent's discretised action space (paper section 4.2: discretised 2-D delta actions).

An action moves the end effector's target position by a 2-D delta in table units (x right, y
up; the table is [-1, 1]^2), at most ``MAX_DELTA`` per axis and control step. Each axis takes one
of ``BINS`` evenly spaced values from -MAX_DELTA to +MAX_DELTA; ``BINS`` is odd, so bin
``BINS // 2`` is no motion. The scripted expert acts in bins only, so a policy that predicts bins
can reproduce its demonstrations exactly.
"""

from __future__ import annotations

import numpy as np

BINS = 9  # per axis
MAX_DELTA = 0.15  # table units per control step and axis (4.5 cm per 0.2 s)
BIN_WIDTH = 2 * MAX_DELTA / (BINS - 1)  # 0.0375 table units


def to_bins(delta: np.ndarray) -> np.ndarray:
    """Deltas float [..., 2] (table units) -> bins int64 [..., 2] in [0, BINS): clipped to
    +-MAX_DELTA, then rounded to the nearest bin."""
    delta = np.clip(np.asarray(delta, dtype=np.float64), -MAX_DELTA, MAX_DELTA)
    return np.rint(delta / BIN_WIDTH).astype(np.int64) + BINS // 2


def from_bins(bins: np.ndarray) -> np.ndarray:
    """Bins int [..., 2] in [0, BINS) -> deltas float64 [..., 2] in table units."""
    bins = np.asarray(bins)
    if bins.size and (bins.min() < 0 or bins.max() >= BINS):
        raise ValueError(f"action bins must lie in [0, {BINS}), got {bins.min()}..{bins.max()}")
    return (bins - BINS // 2) * BIN_WIDTH
