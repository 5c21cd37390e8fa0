"""gave: GAVE (multi-scale Local Linear Transformation) for RGB-D registration.

Modules: encoder (GAVE), depth (preprocessing), checkpoint (released weights), urr (UR&R's
baseline encoders), geometry, correspondence, alignment, render, losses, metrics (the
UR&R registration layers) and pipeline (one registration step around an encoder).
Datasets, training and evaluation are not written yet.
"""

from .checkpoint import load_released_encoder
from .depth import preprocess_depth
from .encoder import FUSIONS, GAVEEncoder

__all__ = ["FUSIONS", "GAVEEncoder", "load_released_encoder", "preprocess_depth"]
