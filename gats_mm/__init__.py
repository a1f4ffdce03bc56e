"""gats-mm: the reference implementation of GATS, Gather-Attend-Scatter (Zolna et al., 2024).

The core's names are imported on first use (PEP 562), so ``import gats_mm`` and the command line's
``--help`` never load torch.

Layers, lowest first. A module imports only modules of its own layer and of the layers on the
lines before its own; the layers named on one line are independent (neither imports the other).
Each name is a subpackage or a top-level module; this file counts as ``core``, whose names it
re-exports. ``tests/test_layers.py`` reads this list and checks every import against it, those
inside functions included:

    paths, images, flags  where the shipped models are; an image file read; range-checked command-line
                      flags (the three import nothing of ours)
    core, world       the paper's method (GATS, interleaving, streams, the transformer, the dense
                      reference, decoding, MaskGIT, checkpoints); the tabletop world
    models            the LM's head, the text tokenizer, the ViT, the bimodal model, the VQ tokenizer
    inference, data   captioning, text to image and the loop; the datasets recipes and evaluations read
    evaluate          the evaluations
    train             the training recipes (an LM run reports the evaluations' probes)
    agent, demo       the agent (with its recipe and its closed-loop evaluation); the web demo
    cli               the command line (it imports the heavy layers inside its commands, so that
                      ``--help`` loads no heavy library)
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
