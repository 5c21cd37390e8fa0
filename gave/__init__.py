"""gave: GAVE (multi-scale Local Linear Transformation) for RGB-D registration.

Modules: encoder (GAVE), depth (preprocessing), checkpoint (released weights), urr (UR&R's
baseline encoders), models (encoders by name), geometry, correspondence, alignment,
render, losses, metrics (the UR&R registration layers), pipeline (one registration step
around an encoder), data (datasets), config, train, evaluate, sift (the SIFT baseline),
open3d_baselines (Open3D's, and the ICP), refinement (that ICP on any method's pose: --refine),
demo (the main job), and register (a user's own frames and sequences: register_pair,
Registrar), with trajectory (TUM files, ATE, RPE) and cloud (fused PLY clouds).
"""

from .checkpoint import load_released_encoder
from .depth import preprocess_depth
from .encoder import FUSIONS, GAVEEncoder
from .register import Registrar, register_pair

__all__ = ["FUSIONS", "GAVEEncoder", "Registrar", "load_released_encoder", "preprocess_depth", "register_pair"]
