"""bilateral_slice.bilagrid: a drop-in for lib_bilagrid, the bilateral grids of 3D Gaussian
splatting (nerfstudio 1.1.5's nerfstudio/model_components/lib_bilagrid.py, gsplat's
examples/lib_bilagrid.py): the same names and signatures,

    from bilateral_slice.bilagrid import BilateralGrid, slice, total_variation_loss

(also color_correct, bilateral_grid_tv_loss, BilateralGridCP4D and slice4d), with the
slice fused (the twelve coefficients per pixel are never stored) and its gradients
deterministic, on the CPU (native kernels), Warp (CPU and CUDA) and the
reference. Pass xy=None for the pixel centres of (B, H, W, 3) images: the fast path.
fused-bilagrid's conventions: bilateral_slice.fused_bilagrid.
Semantics: docs/semantics.md, "bilagrid_slice"; usage: docs/bilagrid.md.
"""

import math

import torch
import torch.nn.functional as F
from torch import nn

from . import _bilagrid_ops as ops
from ._backends import bilagrid_unavailable_reason, resolve_backend
from ._bilagrid4d import BilateralGridCP4D, slice4d
from ._bilagrid_common import color_affine_transform, identity_grids, rgb2gray, total_variation_loss
from ._bilagrid_reference import GRAY, bilagrid_slice_reference, coefficients, pixel_centres

__all__ = ["BilateralGrid", "BilateralGridCP4D", "bilagrid_slice", "bilateral_grid_tv_loss", "color_affine_transform",
           "color_correct", "rgb2gray", "slice", "slice4d", "total_variation_loss"]


def bilateral_grid_tv_loss(model, config):
    """lib_bilagrid's: the total variation of each module's grids in `model.bil_grids`, times
    `config.bilgrid_tv_loss_mult`, summed."""
    total = 0.0
    for bil_grids in model.bil_grids:
        total = total + config.bilgrid_tv_loss_mult * total_variation_loss(bil_grids.grids)
    return total


def color_correct(img, ref, num_iters=5, eps=0.5 / 255):
    """lib_bilagrid's colour matching of img (..., C) to ref (..., C), both in [0, 1]: per
    output channel, a least-squares fit of ref's channel by the quadratic expansion of img's
    pixels (the products c_i c_j for i <= j, the channels, 1), over the pixels unclipped
    ([eps, 1 - eps]) in img, in ref and in the current estimate; the estimate is the fit
    clipped to [0, 1], refitted num_iters times. Returns img's shape."""
    if img.shape[-1] != ref.shape[-1]:
        raise ValueError(f"img's {img.shape[-1]} and ref's {ref.shape[-1]} channels must match")
    C = img.shape[-1]
    est, target = img.reshape(-1, C), ref.reshape(-1, C)

    def unclipped(z):
        return (z >= eps) & (z <= 1 - eps)

    fixed = unclipped(est) & unclipped(target)  # img's and ref's own saturation, per channel
    for _ in range(num_iters):
        terms = [est[:, i:i + 1] * est[:, i:] for i in range(C)] + [est, torch.ones_like(est[:, :1])]
        design = torch.cat(terms, -1)  # (P, K)
        rows = (fixed & unclipped(est)).T[:, :, None]  # (C, P, 1): the rows each channel's fit uses
        weights = torch.linalg.lstsq(torch.where(rows, design, 0), torch.where(rows, target.T[:, :, None], 0),
                                     rcond=-1).solution[..., 0].T  # (K, C)
        if not bool(torch.isfinite(weights).all()):
            raise ValueError("color_correct: the colour fit is not finite (non-finite values in img or ref?)")
        est = (design @ weights).clamp(0, 1)
    return est.reshape(img.shape)


def _under_autocast(t):
    return isinstance(t, torch.Tensor) and t.device.type in ("cpu", "cuda") and torch.is_autocast_enabled(
        t.device.type)


def bilagrid_slice(grids, rgb, grid_index, xy=None, height=0, width=0, backend="auto"):
    """The fused op on canonical shapes: grids (N, 12, L, GH, GW), rgb (B, P, 3), grid_index
    (B,) int64, xy (B, P, 2) or None for the pixel centres of a height x width image
    (P = height * width). Returns (B, P, 3). backend: "auto", "native", "warp", "reference".
    Under autocast it runs in float32, as bilateral_slice_apply does."""
    if _under_autocast(rgb):
        grids, rgb = grids.float(), rgb.float()
        xy = None if xy is None else xy.float()
    if xy is not None and rgb.shape[0] * rgb.shape[1] == 0 and tuple(xy.shape) == (*rgb.shape[:2], 2):
        xy, height, width = None, 1, rgb.shape[1]  # no pixels: the op's empty xy, as 1 x P centres
    xy_t = rgb.new_empty(0) if xy is None else xy
    ops.check_canonical(grids, rgb, xy_t, grid_index, height, width)
    name = resolve_backend(backend, rgb.device, rgb.dtype, unavailable=bilagrid_unavailable_reason,
                           op="bilagrid_slice")
    if name == "reference":
        if not torch.compiler.is_compiling() and grid_index.numel():  # the fused ops check it themselves
            lo, hi = int(grid_index.min()), int(grid_index.max())
            if lo < 0 or hi >= grids.shape[0]:
                raise IndexError(f"bilagrid_slice: grid_index must lie in [0, {grids.shape[0]}), got values in "
                                 f"[{lo}, {hi}]")
        return bilagrid_slice_reference(grids, rgb, xy, grid_index, height, width)
    op = ops.native_forward if name == "native" else ops.warp_forward
    return op(grids, rgb, xy_t, grid_index, height, width)


def _canonical(grids, xy, rgb, grid_idx):
    """lib_bilagrid's slice arguments as the op's canonical shapes."""
    if not isinstance(rgb, torch.Tensor) or not 2 <= rgb.dim() <= 4 or rgb.shape[-1] != 3:
        raise ValueError(f"bilagrid.slice: rgb must be a (..., 3) tensor of 2 to 4 dimensions, got "
                         f"{tuple(rgb.shape) if isinstance(rgb, torch.Tensor) else type(rgb).__name__}")
    B = rgb.shape[0]
    P = math.prod(rgb.shape[1:-1])
    if xy is None:
        if rgb.dim() != 4:
            raise ValueError(f"bilagrid.slice: xy=None (the pixel centres) needs rgb of shape (B, H, W, 3), got "
                             f"{tuple(rgb.shape)}")
        height, width = rgb.shape[1], rgb.shape[2]
    else:
        if not isinstance(xy, torch.Tensor) or tuple(xy.shape) != tuple(rgb.shape[:-1]) + (2,):
            raise ValueError(f"bilagrid.slice: xy must be {tuple(rgb.shape[:-1]) + (2,)} (rgb's shape with 2 "
                             f"coordinates), got {tuple(xy.shape) if isinstance(xy, torch.Tensor) else xy}")
        height = width = 0
        xy = xy.reshape(B, P, 2)
    idx = torch.as_tensor(grid_idx, device=rgb.device)
    if idx.dtype.is_floating_point or idx.dtype.is_complex or idx.dtype == torch.bool:
        raise TypeError(f"bilagrid.slice: grid_idx must hold integers, got {idx.dtype}")
    if idx.numel() == 1:
        index = idx.reshape(1).expand(B)
    elif idx.dim() >= 1 and idx.shape[0] == B:
        # lib_bilagrid: the first entry of each batch row
        index = idx.reshape(B, -1)[:, 0] if B else idx.new_empty(0)
    else:
        raise ValueError(f"bilagrid.slice: grid_idx must be one index or (B, ...) with B = {B}, got "
                         f"{tuple(idx.shape)}")
    # Its range is checked inside the op (no host sync, nothing data-dependent to trace).
    index = index.long().contiguous()
    if rgb.dtype != grids.dtype:
        raise TypeError(f"bilagrid.slice: rgb is {rgb.dtype} but the grids are {grids.dtype}; they must match")
    return rgb.reshape(B, P, 3), xy, index, height, width


def slice(bil_grids, xy, rgb, grid_idx, *, return_affine_mats=False, backend="auto"):  # noqa: A001
    """lib_bilagrid's slice: the grids of `bil_grids` (a BilateralGrid, ours or lib_bilagrid's,
    or an (N, 12, L, H, W) tensor) sliced at `xy` (..., 2) in [0, 1] (None: the pixel centres of rgb (B, H, W, 3))
    and the gray guide of `rgb` (..., 3), the affine colour transform applied. `grid_idx`
    (..., 1): batch row b takes grid grid_idx[b, 0, ...], or one index for all.

    Returns {"rgb": (..., 3)}; with return_affine_mats=True also "rgb_affine_mats"
    (..., 3, 4), stored (which the fused path exists to avoid)."""
    grids = getattr(bil_grids, "grids", bil_grids)  # ours, lib_bilagrid's own module, or a tensor
    if not isinstance(grids, torch.Tensor):
        raise TypeError(f"bilagrid.slice: bil_grids must be a BilateralGrid (with .grids) or a tensor, got "
                        f"{type(bil_grids).__name__}")
    if _under_autocast(rgb):  # float32, as bilateral_slice_apply under autocast
        grids, rgb = grids.float(), rgb.float()
        xy = xy.float() if isinstance(xy, torch.Tensor) else xy
    shape = rgb.shape
    c_rgb, c_xy, index, height, width = _canonical(grids, xy, rgb, grid_idx)
    out = bilagrid_slice(grids, c_rgb, index, c_xy, height, width, backend=backend).reshape(shape)
    result = {"rgb": out}
    if return_affine_mats:
        full_xy = pixel_centres(height, width, c_rgb.shape[0], c_rgb.dtype, c_rgb.device) if c_xy is None else c_xy
        A = coefficients(grids, c_rgb, full_xy, index)
        result["rgb_affine_mats"] = A.transpose(1, 2).reshape(*shape[:-1], 3, 4)
    return result


class BilateralGrid(nn.Module):
    """lib_bilagrid's BilateralGrid: `num` grids of 3x4 affine colour coefficients,
    .grids an nn.Parameter (num, 12, grid_W, grid_Y, grid_X) initialised to the identity."""

    def __init__(self, num, grid_X=16, grid_Y=16, grid_W=8):
        super().__init__()
        self.grids = nn.Parameter(identity_grids(num, grid_X, grid_Y, grid_W))
        self.grid_width, self.grid_height, self.grid_guidance = grid_X, grid_Y, grid_W
        self.register_buffer("rgb2gray_weight", torch.tensor([list(GRAY)]))

    def rgb2gray(self, rgb):
        """lib_bilagrid's guide from the float32 buffer (a method: the module pickles and copies)."""
        return (rgb @ self.rgb2gray_weight.T) * 2.0 - 1.0

    def tv_loss(self):
        return total_variation_loss(self.grids)

    def forward(self, grid_xy, rgb, idx=None):
        """lib_bilagrid's forward: the sliced affine matrices (..., 3, 4), stored, through
        F.grid_sample as theirs (slice() is the fused path)."""
        ndims = grid_xy.dim()
        if rgb.dim() != ndims:
            raise ValueError(f"BilateralGrid: grid_xy {tuple(grid_xy.shape)} and rgb {tuple(rgb.shape)} must have "
                             "the same number of dimensions")
        if 1 < ndims < 5:
            if idx is None:
                raise ValueError("BilateralGrid: idx is needed for inputs of 2 to 4 dimensions")
            for _ in range(5 - ndims):
                grid_xy, rgb = grid_xy.unsqueeze(1), rgb.unsqueeze(1)
        elif ndims != 5:
            raise ValueError("BilateralGrid: slicing takes 2-D to 5-D inputs")
        grids = self.grids if idx is None else self.grids[idx]
        xyz = torch.cat([(grid_xy - 0.5) * 2, self.rgb2gray(rgb)], dim=-1)
        mats = F.grid_sample(grids, xyz, mode="bilinear", align_corners=True, padding_mode="border")
        mats = mats.permute(0, 2, 3, 4, 1)
        mats = mats.reshape(*mats.shape[:-1], 3, 4)
        for _ in range(5 - ndims):
            mats = mats.squeeze(1)
        return mats

