"""Inputs and runs of bilagrid_slice on canonical shapes for the tests of its CUDA kernels
(tests/test_bilagrid_cuda.py on a card, tests/test_bilagrid_cuda_on_host.py on the host
simulation). A case: N grids L x GH x GW, B images H x W, xy "none" (the pixel centres),
"inside" or "outside" [0, 1], index (each image's grid)."""

import torch

from bilateral_slice import bilagrid as bg
from bilateral_slice._bilagrid_reference import bilagrid_slice_reference


def inputs(case, dtype, seed=0, device="cpu"):
    """grids (N, 12, L, GH, GW) near the identity, rgb (B, P, 3) in [-0.1, 1.1], xy (B, P, 2)
    or None, grid_index (B,), grad_out (B, P, 3)."""
    g = torch.Generator().manual_seed(seed)
    N, L, GH, GW, B, H, W = (case[k] for k in ("N", "L", "GH", "GW", "B", "H", "W"))
    identity = bg.BilateralGrid(N, GW, GH, L).grids.detach().to(dtype)
    grids = identity + 0.3 * torch.randn(identity.shape, generator=g, dtype=dtype)
    rgb = torch.rand(B, H * W, 3, generator=g, dtype=dtype) * 1.2 - 0.1
    xy = None
    if case["xy"] != "none":
        xy = torch.rand(B, H * W, 2, generator=g, dtype=dtype)
        if case["xy"] == "outside":
            xy = xy * 1.8 - 0.4
    gout = torch.randn(B, H * W, 3, generator=g, dtype=dtype)
    index = torch.tensor(case["index"], dtype=torch.long)
    return tuple(None if t is None else t.to(device) for t in (grids, rgb, xy, index, gout))


def run(backend, case, tensors):
    """(out, grad_grids, grad_rgb, grad_xy or None) of bilagrid_slice ("reference": the
    float64 oracle's autograd) on `tensors` from inputs()."""
    grids, rgb, xy, index, gout = tensors
    leaves = [grids.clone().requires_grad_(), rgb.clone().requires_grad_()]
    if xy is not None:
        leaves.append(xy.clone().requires_grad_())
    x = leaves[2] if xy is not None else None
    size = (0, 0) if xy is not None else (case["H"], case["W"])
    if backend == "reference":
        out = bilagrid_slice_reference(leaves[0], leaves[1], x, index, *size)
    else:
        out = bg.bilagrid_slice(leaves[0], leaves[1], index, x, *size, backend=backend)
    grads = torch.autograd.grad(out, leaves, gout)
    return out.detach(), grads[0], grads[1], grads[2] if xy is not None else None
