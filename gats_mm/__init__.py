"""gats-mm: the reference implementation of GATS, Gather-Attend-Scatter (Zolna et al., 2024).

The core's names are imported on first use (PEP 562), so ``import gats_mm`` and the command line's
``--help`` never load torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

_EXPORTS = {
    "Composite": "gats_mm.core.compose",
    "Session": "gats_mm.core.compose",
    "placement": "gats_mm.core.compose",
    "GATS": "gats_mm.core.gats",
    "GATSLayer": "gats_mm.core.gats",
    "Modality": "gats_mm.core.gats",
    "Transformer": "gats_mm.core.transformer",
}
__all__ = ["GATS", "Composite", "GATSLayer", "Modality", "Session", "Transformer", "placement"]

if TYPE_CHECKING:
    from gats_mm.core.compose import Composite, Session, placement
    from gats_mm.core.gats import GATS, GATSLayer, Modality
    from gats_mm.core.transformer import Transformer


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'gats_mm' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
