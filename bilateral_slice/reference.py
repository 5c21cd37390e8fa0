"""Pure-PyTorch reference of bilateral_slice_apply: the tests' oracle and the
"reference" backend. It materialises the sliced coefficients, as a user of plain PyTorch
would (see docs/semantics.md for the contract), and reads exactly the taps that the
contract names, with the same clamped indices and weights as the kernels: non-finite
values (NaN, Inf) therefore reach the same outputs and gradients on every backend.

The grid is interpolated separably: along x and then y by gathering the two clamped taps
of each pixel column and row (index_select, weights broadcast), then along depth by
gathering each pixel's two depth taps. Ordinary differentiable PyTorch throughout, so
autograd gives its gradients, and its second derivatives too. One detail of order: the
guide's gradient is formed, as the kernels form it, from each coefficient's derivative in
the guide (its taps' weight slopes times their values, summed first), then weighted by
that coefficient's output gradient and input, so that infinities meet in the same sums
(docs/semantics.md, "Non-finite values").
"""

import torch

from ._checks import SliceShape, check_args, normalize_guide


def _spatial_taps(size, cells, grid):
    """u = (x + 0.5) * cells / size - 0.5, the two taps clamped to the grid: indices (size,)
    and weights (size,) in the grid's dtype, computed as the kernels compute them."""
    x = torch.arange(size, device=grid.device, dtype=grid.dtype)
    u = (x + 0.5) * cells / size - 0.5
    f = torch.floor(u)
    t = u - f
    k = f.long()
    return (k.clamp(0, cells - 1), (k + 1).clamp(0, cells - 1)), (1 - t, t)


def _lerp_axis(grid, dim, size, cells):
    (i0, i1), (w0, w1) = _spatial_taps(size, cells, grid)
    shape = [1] * grid.dim()
    shape[dim] = size
    return grid.index_select(dim, i0) * w0.view(shape) + grid.index_select(dim, i1) * w1.view(shape)


class _SlopeTimes(torch.autograd.Function):
    """forward(position, slope) = (position - position's value) * slope, which is zero: the
    first-order term of the coefficients in the depth position. Its value is an exact
    zero (0 * Inf would be NaN), its gradient in the position sum(grad * slope) over the
    coefficient channels. In first order, no gradient reaches the slope (it would be
    0 * grad, NaN where grad is infinite); with create_graph the slope gets grad * 0, so
    that second derivatives stay exact."""

    generate_vmap_rule = True  # torch.func's transforms run through it (setup_context style)

    @staticmethod
    def forward(position, slope):
        return slope.new_zeros(slope.shape)

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(*inputs)

    @staticmethod
    def backward(ctx, grad):
        position, slope = ctx.saved_tensors
        grad_position = (grad * slope).sum(1, keepdim=True)
        grad_slope = grad * (position - position.detach()) if torch.is_grad_enabled() else None
        return grad_position, grad_slope


def _depth_taps(guide, GD, mode):
    """The two depth taps of every pixel, (B, 1, H, W) each: indices, weights and the
    weights' slopes in the depth position, and that position (its slope in the guide is
    GD, also where the hdrnet position is clamped: both taps then read one bin and
    cancel). A NaN guide reads bin 0 with NaN weights and NaN slopes; in llt mode a tap
    outside the bins reads bin 0 with weight and slope zero. The weights and slopes are
    values only: the position carries the guide's gradient (slice_coefficients)."""
    gd = float(GD)
    z = guide[:, None] * gd - (0.0 if mode == "llt" else 0.5)
    zd = z.detach()
    nan = torch.isnan(zd)
    zero = torch.zeros_like(z)
    # The clamp moves the value only (in llt mode a position outside the bins has no tap
    # anyway): the slope in the guide stays GD where z is finite; a NaN gives NaN for both.
    zc = zd.clamp(-1.0, gd) + torch.where(torch.isfinite(zd), z - zd, zero)
    zc = zc + torch.where(nan, (z - zd) * torch.where(nan, zd, zero), zero)
    f = torch.floor(zc.detach())
    t = zc.detach() - f
    k = torch.where(nan, torch.zeros_like(f), f).long()
    one = torch.where(nan, zd, torch.ones_like(zd))  # the slope of t: 1, NaN for a NaN guide
    if mode == "hdrnet":
        idx = (k.clamp(0, GD - 1), (k + 1).clamp(0, GD - 1))
        w, dw = (1 - t, t), (-one, one)
    else:
        outside = (zd <= -1) | (zd >= gd)
        in0, in1 = (k >= 0) & ~outside, (k + 1 < GD) & ~outside
        idx = (torch.where(in0, k, 0), torch.where(in1, k + 1, 0))
        w, dw = ((1 - t) * in0, t * in1), (-one * in0, one * in1)
    return tuple(torch.where(nan, 0, i) for i in idx), w, dw, zc


def slice_coefficients(grid, guide, mode):
    """Per-pixel coefficients (B, Cg, H, W) of the grid sliced by the guide (B, H, W)."""
    B, Cg, GD, GH, GW = grid.shape
    H, W = guide.shape[-2:]
    up = _lerp_axis(_lerp_axis(grid, 4, W, GW), 3, H, GH)  # (B, Cg, GD, H, W)
    (i0, i1), (w0, w1), (d0, d1), position = _depth_taps(guide, GD, mode)
    at = lambda i: up.gather(2, i[:, None].expand(B, Cg, 1, H, W))[:, :, 0]  # noqa: E731
    a0, a1 = at(i0), at(i1)
    # The coefficients' value, and (exactly zero) their slope in the depth position times
    # its change: the guide's gradient, per coefficient first (_SlopeTimes).
    return w0 * a0 + w1 * a1 + _SlopeTimes.apply(position, d0 * a0 + d1 * a1)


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
