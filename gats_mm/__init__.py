"""gats-mm: the reference implementation of GATS, Gather-Attend-Scatter (Zolna et al., 2024)."""

from gats_mm.compose import Composite, Session, placement
from gats_mm.gats import GATS, GATSLayer, Modality
from gats_mm.transformer import Transformer

__all__ = ["GATS", "Composite", "GATSLayer", "Modality", "Session", "Transformer", "placement"]
__version__ = "0.1.0"
