"""A drop-in for fused-bilagrid (github.com/harry7557558/fused-bilagrid), its names and
conventions on bilateral_slice's op:

    from bilateral_slice.fused_bilagrid import BilateralGrid, slice, total_variation_loss

`slice(bil_grids, None, rgb, idx)` takes fused-bilagrid's coordinates for xy=None: x = j / (W - 1),
y = i / (H - 1), splatfacto's torch.linspace(0, 1, ·) grid (0 where the image is one pixel
wide) -- not the pixel centres that bilateral_slice.bilagrid.slice(xy=None) takes. Its
BilateralGrid holds only `grids` (its state_dict) and its forward returns the transformed
colours. Where it differs from fused-bilagrid: docs/bilagrid.md, "Three conventions".
"""

import torch
from torch import nn

from ._bilagrid_common import identity_grids
from ._bilagrid_common import total_variation_loss as _total_variation_loss
from .bilagrid import bilagrid_slice, color_correct
from .bilagrid import slice as _slice

__all__ = ["BilateralGrid", "color_correct", "fused_bilagrid_sample", "slice", "total_variation_loss"]


def _patched(actual_height, actual_width, patch_offsets):
    given = [a is not None for a in (actual_height, actual_width, patch_offsets)]
    if any(given) and not all(given):
        raise ValueError("fused_bilagrid: actual_height, actual_width and patch_offsets go together (patched "
                         "batching); give all three or none")
    return all(given)


def _linspace_xy(lead, h, w, dtype, device, offsets=None, full=None):
    """xy (*lead, h, w, 2) of fused-bilagrid's uniform coordinates, x = j / (w - 1), y = i / (h - 1); with
    offsets (*lead, 2) and full = (H0, W0), the patch's place in the full image: (j + dx) / (W0 - 1)."""
    dtype = dtype if dtype.is_floating_point else torch.float32
    H0, W0 = (h, w) if full is None else full
    j = torch.arange(w, device=device, dtype=dtype)
    i = torch.arange(h, device=device, dtype=dtype)
    if offsets is None:
        x, y = j.expand(*lead, h, w), i[:, None].expand(*lead, h, w)
    else:
        off = offsets.to(dtype)
        x = j + off[..., 0, None, None]
        y = i[:, None] + off[..., 1, None, None]
        x, y = torch.broadcast_tensors(x, y)
    x = x / (W0 - 1) if W0 > 1 else torch.zeros_like(x)
    y = y / (H0 - 1) if H0 > 1 else torch.zeros_like(y)
    return torch.stack([x, y], -1)


def fused_bilagrid_sample(bilagrid, coords, rgb, compute_coords_grad=False, actual_height=None, actual_width=None,
                          patch_offsets=None, *, backend="auto"):
    """fused-bilagrid's sample: rgb (N, m, h, w, 3) through grid n of bilagrid (N, 12, L, H, W)
    at coords (N, m, h, w, 2) in [0, 1]; coords None: the uniform coordinates (module
    docstring); actual_height, actual_width and patch_offsets (N, m, 2) int: patches of a
    larger image at those (x, y) offsets. The coordinates' gradient only with
    compute_coords_grad. Returns (N, m, h, w, 3)."""
    if rgb.dim() != 5 or rgb.shape[-1] != 3:
        raise ValueError(f"fused_bilagrid_sample: rgb must be (N, m, h, w, 3), got {tuple(rgb.shape)}")
    N, m, h, w, _ = rgb.shape
    if bilagrid.dim() != 5 or bilagrid.shape[0] != N:
        raise ValueError(f"fused_bilagrid_sample: bilagrid must be ({N}, 12, L, H, W), one grid per rgb[n], got "
                         f"{tuple(bilagrid.shape)}")
    if _patched(actual_height, actual_width, patch_offsets):
        coords = _linspace_xy((N, m), h, w, rgb.dtype, rgb.device, patch_offsets.reshape(N, m, 2),
                              (int(actual_height), int(actual_width)))
    elif coords is None:
        coords = _linspace_xy((N, m), h, w, rgb.dtype, rgb.device)
    else:
        if tuple(coords.shape) != (N, m, h, w, 2):
            raise ValueError(f"fused_bilagrid_sample: coords must be {(N, m, h, w, 2)} (rgb's shape with 2 "
                             f"coordinates), got {tuple(coords.shape)}")
        coords = coords if compute_coords_grad else coords.detach()
    index = torch.arange(N, device=rgb.device)
    out = bilagrid_slice(bilagrid, rgb.reshape(N, -1, 3), index, coords.reshape(N, -1, 2), backend=backend)
    return out.reshape(rgb.shape)


def slice(bil_grids, xy, rgb, grid_idx, compute_coords_grad=False, actual_height=None, actual_width=None,  # noqa: A001
          patch_offsets=None, *, backend="auto"):
    """fused-bilagrid's slice: as bilateral_slice.bilagrid.slice, but xy=None (rgb (B, H, W, 3))
    means its uniform coordinates, the coordinates' gradient only with compute_coords_grad,
    patched batching with actual_height, actual_width and patch_offsets ((B, 2) int, each
    image's (x, y) offset in the full image), and {"rgb": (..., 3)} returned."""
    if _patched(actual_height, actual_width, patch_offsets) or xy is None:
        if rgb.dim() != 4:
            raise ValueError(f"fused_bilagrid.slice: xy=None (its uniform coordinates) and patches need rgb of "
                             f"shape (B, H, W, 3), got {tuple(rgb.shape)}")
        B, H, W, _ = rgb.shape
        offsets = None if patch_offsets is None else patch_offsets.reshape(B, 2)
        full = None if offsets is None else (int(actual_height), int(actual_width))
        xy = _linspace_xy((B,), H, W, rgb.dtype, rgb.device, offsets, full)
    elif isinstance(xy, torch.Tensor) and not compute_coords_grad:
        xy = xy.detach()
    return {"rgb": _slice(bil_grids, xy, rgb, grid_idx, backend=backend)["rgb"]}


def total_variation_loss(x):
    """fused-bilagrid's total variation of grids x (B, 12, L, H, W): lib_bilagrid's formula."""
    if not isinstance(x, torch.Tensor) or x.dim() != 5 or x.shape[1] != 12:
        raise ValueError(f"fused_bilagrid.total_variation_loss: x must be (B, 12, L, H, W), got "
                         f"{tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__}")
    return _total_variation_loss(x)


class BilateralGrid(nn.Module):
    """fused-bilagrid's BilateralGrid: `num` identity grids, .grids (num, 12, grid_W, grid_Y,
    grid_X) its only state; forward returns the transformed colours."""

    def __init__(self, num, grid_X=16, grid_Y=16, grid_W=8):
        super().__init__()
        self.grids = nn.Parameter(identity_grids(num, grid_X, grid_Y, grid_W))
        self.grid_width, self.grid_height, self.grid_guidance = grid_X, grid_Y, grid_W

    def tv_loss(self):
        return total_variation_loss(self.grids)

    def forward(self, grid_xy, rgb, idx=None, compute_coords_grad=False, actual_height=None, actual_width=None,
                patch_offsets=None):
        """rgb (2-D to 5-D, channel-last) through grid idx[n] (all grids in order for 5-D input
        without idx) at grid_xy of rgb's shape with 2 coordinates, or None (its uniform
        coordinates over the last two axes before the channels); returns rgb's shape."""
        ndims = rgb.dim()
        if not 2 <= ndims <= 5:
            raise ValueError("BilateralGrid: slicing takes 2-D to 5-D inputs")
        if ndims < 5 and idx is None:
            raise ValueError("BilateralGrid: idx is needed for inputs of 2 to 4 dimensions")
        shape = rgb.shape
        for _ in range(5 - ndims):
            rgb = rgb.unsqueeze(1)
            grid_xy = None if grid_xy is None else grid_xy.unsqueeze(1)
        grids = self.grids if idx is None else self.grids[idx]
        out = fused_bilagrid_sample(grids, grid_xy, rgb, compute_coords_grad, actual_height, actual_width,
                                    patch_offsets)
        return out.reshape(shape)
