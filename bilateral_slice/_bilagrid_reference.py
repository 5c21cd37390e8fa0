"""Pure-PyTorch reference of bilagrid_slice (docs/semantics.md, "bilagrid_slice"): the
tests' oracle and the "reference" backend. It gathers each pixel's eight taps and stores
its twelve coefficients, as plain PyTorch would; autograd gives its gradients (second
derivatives too).

Canonical shapes, as the kernels take them: grids (N, 12, L, GH, GW), rgb (B, P, 3),
xy (B, P, 2) or None for the pixel centres of an H x W image (P = H * W), grid_index (B,).
"""

import torch

GRAY = (0.299, 0.587, 0.114)  # BT.601, as lib_bilagrid's rgb2gray


def pixel_centres(H, W, B, dtype, device):
    """xy (B, H*W, 2) of the pixel centres, ((j + 0.5) / W, (i + 0.5) / H), computed as the
    kernels compute them."""
    x = (torch.arange(W, device=device, dtype=dtype) + 0.5) / W
    y = (torch.arange(H, device=device, dtype=dtype) + 0.5) / H
    xy = torch.stack(torch.broadcast_tensors(x[None, :], y[:, None]), -1).reshape(1, H * W, 2)
    return xy.expand(B, H * W, 2)


def _taps(coordinate, size):
    """One axis: position p = coordinate * (size - 1) clamped into [0, size - 1]; taps
    floor and floor + 1 (clamped), weight t of the upper; a NaN reads tap 0 twice, with weight NaN.
    t carries the coordinate's gradient strictly inside (0, size - 1) only (grid_sample's
    border padding)."""
    lim = float(size - 1)
    p = coordinate * lim
    pd = p.detach()
    nan = torch.isnan(pd)
    pc = pd.clamp(0.0, lim)
    f = torch.floor(pc)
    i0 = torch.where(nan, torch.zeros_like(f), f).long().clamp(max=size - 1)
    i1 = torch.where(nan, i0, (i0 + 1).clamp(max=size - 1))
    inside = (pd > 0) & (pd < lim)
    return (i0, i1), torch.where(inside, p, pc) - f


def coefficients(grids, rgb, xy, grid_index):
    """The twelve coefficients of every pixel, (B, 12, P): row-major 3x4, column 3 the offset."""
    B, P, _ = rgb.shape
    N, C, L, GH, GW = grids.shape
    c = rgb.transpose(1, 2)  # (B, 3, P)
    gray = (GRAY[0] * c[:, 0:1] + GRAY[1] * c[:, 1:2]) + GRAY[2] * c[:, 2:3]
    axes = [_taps(xy[..., 0][:, None], GW), _taps(xy[..., 1][:, None], GH), _taps(gray, L)]
    g = grids[grid_index].reshape(B, C, L * GH * GW)
    (x0, x1), tx = axes[0]
    (y0, y1), ty = axes[1]
    (z0, z1), tz = axes[2]
    A = 0
    for k in range(8):  # the kernels' tap order
        hx, hy, hz = k & 1, k & 2, k & 4
        cell = ((z1 if hz else z0) * GH + (y1 if hy else y0)) * GW + (x1 if hx else x0)
        w = ((tz if hz else 1 - tz) * (ty if hy else 1 - ty)) * (tx if hx else 1 - tx)
        A = A + w * g.gather(2, cell.expand(B, C, P))
    return A


def apply(A, rgb):
    """out[k] = ((A[4k] r + A[4k+1] g) + A[4k+2] b) + A[4k+3], (B, P, 3)."""
    c = rgb.transpose(1, 2)
    out = [((A[:, 4 * k] * c[:, 0] + A[:, 4 * k + 1] * c[:, 1]) + A[:, 4 * k + 2] * c[:, 2]) + A[:, 4 * k + 3]
           for k in range(3)]
    return torch.stack(out, -1)


def bilagrid_slice_reference(grids, rgb, xy, grid_index, height=0, width=0):
    """Canonical shapes (module docstring); xy None: the pixel centres of height x width."""
    if xy is None:
        xy = pixel_centres(height, width, rgb.shape[0], rgb.dtype, rgb.device)
    return apply(coefficients(grids, rgb, xy, grid_index), rgb)
