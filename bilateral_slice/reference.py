"""Pure-PyTorch reference of bilateral_slice_apply: the tests' oracle and the
"reference" backend. It materialises the sliced coefficients, as a user of
grid_sample / interpolate would; see docs/semantics.md for the contract.
"""

import torch
import torch.nn.functional as F

from ._checks import SliceShape, check_args, normalize_guide


def slice_coefficients(grid, guide, mode):
    """Per-pixel coefficients (B, Cg, H, W) of the grid sliced by the guide (B, H, W)."""
    B, Cg, GD, GH, GW = grid.shape
    H, W = guide.shape[-2:]
    if mode == "hdrnet":
        xs = (torch.arange(W, device=grid.device, dtype=grid.dtype) + 0.5) * (2.0 / W) - 1
        ys = (torch.arange(H, device=grid.device, dtype=grid.dtype) + 0.5) * (2.0 / H) - 1
        coords = torch.stack(
            [xs.expand(B, H, W), ys[:, None].expand(B, H, W), 2 * guide - 1], dim=-1
        )
        return F.grid_sample(
            grid, coords[:, None], mode="bilinear", padding_mode="border", align_corners=False
        )[:, :, 0]
    # llt: bilinear spatial upsample of every depth bin, then tent weights over the bins.
    up = F.interpolate(grid.reshape(B, Cg * GD, GH, GW), size=(H, W), mode="bilinear",
                       align_corners=False).reshape(B, Cg, GD, H, W)
    bins = torch.arange(GD, device=grid.device, dtype=grid.dtype).view(1, GD, 1, 1)
    weights = torch.relu(1 - (bins - guide[:, None] * GD).abs())  # (B, GD, H, W)
    return (up * weights[:, None]).sum(2)


def apply_coefficients(coef, input, shape: SliceShape, has_offset):
    """out[g*kout+o] = sum_i coef[(g*kout+o)*K+i] * input[g*kin+i] (+ offset coefficient)."""
    B, _, H, W = input.shape
    s = shape
    coef = coef.reshape(B, s.groups, s.kout, s.K, H, W)
    x = input.reshape(B, s.groups, 1, s.kin, H, W)
    out = (coef[:, :, :, : s.kin] * x).sum(3)
    if has_offset:
        out = out + coef[:, :, :, s.kin]
    return out.reshape(B, s.Cout, H, W)


def bilateral_slice_apply_reference(grid, guide, input, groups=1, has_offset=False, mode="hdrnet"):
    guide = normalize_guide(guide)
    shape = check_args(grid, guide, input, groups, has_offset, mode)
    return apply_coefficients(slice_coefficients(grid, guide, mode), input, shape, has_offset)
