"""The encoders that training and evaluation can choose, by name."""

from .encoder import GAVEEncoder
from .urr import URREncoder

MODELS = ("gave", "urr-rgb", "urr-rgbd")


def build_encoder(model="gave", fusion="llt", n_grid=3, n_group=16, scales=2, backend="auto",
                  share_stages=False):
    """GAVE with any fusion strategy, or UR&R's RGB / RGB-D encoder."""
    if model == "gave":
        return GAVEEncoder(n_grid=n_grid, n_group=n_group, scales=scales, fusion=fusion, backend=backend)
    if model in ("urr-rgb", "urr-rgbd"):
        return URREncoder(rgbd=model == "urr-rgbd", share_stages=share_stages)
    raise ValueError(f"model must be one of {MODELS}, got {model!r}")
