"""gave: GAVE (multi-scale Local Linear Transformation) for RGB-D registration.

This release has the GAVE encoder, its depth preprocessing and the loader of the
authors' released checkpoints; the UR&R registration pipeline comes next.
"""

from .checkpoint import load_released_encoder
from .depth import preprocess_depth
from .encoder import FUSIONS, GAVEEncoder

__all__ = ["FUSIONS", "GAVEEncoder", "load_released_encoder", "preprocess_depth"]
