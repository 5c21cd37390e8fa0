"""The functional API: bilateral_slice_apply (the contract is in docs/semantics.md)."""

import torch

from . import ops
from ._backends import resolve_backend
from ._checks import check_args, normalize_guide
from .reference import bilateral_slice_apply_reference

def bilateral_slice_apply(grid, guide, input, groups=1, has_offset=False, mode="hdrnet",
                          backend="auto"):
    """Slices `grid` with `guide` and applies the per-pixel grouped linear (or affine)
    transform to `input`, in one fused pass; the per-pixel coefficients are never stored.

    Args:
        grid: (B, Cg, GD, GH, GW) bilateral grid of coefficients.
        guide: (B, H, W) or (B, 1, H, W) guidance map; [0, 1] spans the depth axis.
        input: (B, Cin, H, W) image or feature map.
        groups: contiguous channel groups, as in nn.Conv2d(groups=...).
        has_offset: an affine transform (one extra offset coefficient per output channel).
        mode: "hdrnet" (grid_sample-style depth) or "llt" (zero outside the depth bins).
        backend: "auto", "native", "warp" or "reference". "auto" takes the first that
            runs here of native, warp, reference, or $BILATERAL_SLICE_BACKEND when set.

    Returns:
        (B, Cout, H, W) with Cout = Cg / (Cin/groups + has_offset).
    """
    guide = normalize_guide(guide)
    if (isinstance(input, torch.Tensor) and input.device.type in ("cpu", "cuda")
            and torch.is_autocast_enabled(input.device.type)):
        # Under autocast the three may arrive in different dtypes: run in float32, as
        # the ops' registered autocast rule does for direct calls.
        grid, guide, input = (t.float() if isinstance(t, torch.Tensor) and t.is_floating_point()
                              else t for t in (grid, guide, input))
    check_args(grid, guide, input, groups, has_offset, mode)
    name = resolve_backend(backend, input.device, input.dtype)
    if name == "reference":
        return bilateral_slice_apply_reference(grid, guide, input, groups, has_offset, mode)
    op = ops.native_forward if name == "native" else ops.warp_forward
    return op(grid, guide, input, groups, has_offset, mode)
