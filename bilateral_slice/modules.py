"""nn.Module wrapper of bilateral_slice_apply."""

from torch import nn

from ._checks import MODES
from .functional import bilateral_slice_apply


class BilateralSliceApply(nn.Module):
    """forward(grid, guide, input) -> bilateral_slice_apply with fixed settings."""

    def __init__(self, groups=1, has_offset=False, mode="hdrnet", backend="auto"):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"BilateralSliceApply: mode must be one of {MODES}, got {mode!r}")
        self.groups, self.has_offset, self.mode, self.backend = groups, has_offset, mode, backend

    def forward(self, grid, guide, input):
        return bilateral_slice_apply(grid, guide, input, self.groups, self.has_offset,
                                     self.mode, self.backend)

    def extra_repr(self):
        return (f"groups={self.groups}, has_offset={self.has_offset}, mode={self.mode!r}, "
                f"backend={self.backend!r}")
