"""The small functions of lib_bilagrid that its 3-D and 4-D grids share (bilateral_slice.bilagrid
re-exports them): the BT.601 guide, the affine colour transform, the total variation, and the
grid modules' size check."""

import math

import torch

from ._bilagrid_reference import GRAY


def rgb2gray(rgb):
    """BT.601 gray in [-1, 1] from rgb (..., 3) in [0, 1]: (..., 1), as lib_bilagrid's rgb2gray."""
    weight = torch.tensor([list(GRAY)], dtype=rgb.dtype, device=rgb.device)
    return (rgb @ weight.T) * 2.0 - 1.0


def color_affine_transform(affine_mats, rgb):
    """affine_mats (..., 3, 4) applied to rgb (..., 3): (..., 3), as lib_bilagrid's."""
    return torch.matmul(affine_mats[..., :3], rgb.unsqueeze(-1)).squeeze(-1) + affine_mats[..., 3]


def total_variation_loss(x):
    """lib_bilagrid's total variation of x (B, C, ...): per axis from 2 on, the sum of squared
    neighbour differences over the elements per batch entry, summed, divided by B. Taken on
    views (no index_select copies)."""
    tv = 0
    for i in range(2, x.dim()):
        n = x.shape[i]
        d = x.narrow(i, 1, n - 1) - x.narrow(i, 0, n - 1)
        count = max(float(math.prod(d.shape[1:])), 1.0)
        tv = tv + d.square().sum() / count
    return tv / x.shape[0]


def identity_grids(num, grid_X, grid_Y, grid_W):
    """(num, 12, grid_W, grid_Y, grid_X) identity affine grids, contiguous: what both
    BilateralGrid modules (lib_bilagrid's and fused-bilagrid's) start from. Sizes are checked
    here, a ValueError naming the one that is not a positive int."""
    for name, value in (("num", num), ("grid_X", grid_X), ("grid_Y", grid_Y), ("grid_W", grid_W)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"BilateralGrid: {name} must be a positive int, got {value!r}")
    identity = torch.eye(4)[:3].reshape(1, 12, 1, 1, 1)
    return identity.expand(num, 12, grid_W, grid_Y, grid_X).contiguous()
