"""Warp kernels of bilagrid_slice (CPU and CUDA): the fallback where the native kernels
do not run (CUDA tensors until the CUDA kernels land). The contract is docs/semantics.md,
"bilagrid_slice"; the sums are in the native CPU kernel's order.

- forward and backward_pixels: one thread per pixel, the coefficients blended from the
  eight taps one at a time, never stored;
- backward_grid: one thread per work item (a run of consecutive pixels of the images that
  use one grid) summing into the item's own buffer, then one thread per grid value adding
  its items' buffers in item order: no atomics, the same bits every run.
"""

from typing import Any

import torch
import warp as wp

from . import _warp_kernels as common

_W0, _W1, _W2 = 0.299, 0.587, 0.114  # BT.601 (_bilagrid_reference.GRAY)
_MIN_RUN = 4096  # pixels per work item at least; at most _MAX_ITEMS items (and one per grid)
_MAX_ITEMS = 1024


@wp.func
def taps(coordinate: Any, size: int):
    """(i0, i1, t, gate) of one axis (docs/semantics.md)."""
    zero = type(coordinate)(0.0)
    lim = type(coordinate)(size - 1)
    p = coordinate * lim
    gate = int(0)
    if p > zero and p < lim:
        gate = 1
    if wp.isnan(p):
        return int(0), int(0), p, gate
    pc = p
    if pc < zero:
        pc = zero
    if pc > lim:
        pc = lim
    f = wp.floor(pc)
    i0 = wp.min(int(f), size - 1)
    return i0, wp.min(i0 + 1, size - 1), pc - f, gate


@wp.func
def coordinate_of(xy: wp.array(dtype=Any, ndim=3), centres: int, b: int, p: int, axis: int, n: int, index: int,
                  one: Any):
    """The pixel's coordinate on axis 0 (x) or 1 (y): its centre, (index + 0.5) / n, or xy."""
    if centres == 1:
        return (type(one)(index) + one * type(one)(0.5)) / type(one)(n)
    return xy[b, p, axis]


@wp.func
def pixel_taps(rgb: wp.array(dtype=Any, ndim=3), xy: wp.array(dtype=Any, ndim=3), centres: int, b: int, p: int,
               H: int, W: int, L: int, GH: int, GW: int):
    """The pixel's taps on x and y (its centre, or xy) and on its gray guide: (i0, i1, t, gate)
    of each axis in turn."""
    r = rgb[b, p, 0]
    one = type(r)(1.0)
    x = coordinate_of(xy, centres, b, p, 0, W, p % wp.max(W, 1), one)
    y = coordinate_of(xy, centres, b, p, 1, H, p / wp.max(W, 1), one)
    gray = (type(r)(_W0) * r + type(r)(_W1) * rgb[b, p, 1]) + type(r)(_W2) * rgb[b, p, 2]
    ix0, ix1, tx, gx = taps(x, GW)
    iy0, iy1, ty, gy = taps(y, GH)
    iz0, iz1, tz, gz = taps(gray, L)
    return ix0, ix1, tx, gx, iy0, iy1, ty, gy, iz0, iz1, tz, gz


@wp.func
def factor(hi: int, t: Any):
    if hi == 1:
        return t
    return type(t)(1.0) - t


@wp.func
def slope_factor(hi: int, t: Any, replaced: int):
    if replaced == 1:
        if hi == 1:
            return type(t)(1.0)
        return type(t)(-1.0)
    return factor(hi, t)


@wp.func
def corner(k: int, ix0: int, ix1: int, iy0: int, iy1: int, iz0: int, iz1: int, GH: int, GW: int):
    ix = ix0
    if k & 1:
        ix = ix1
    iy = iy0
    if k & 2:
        iy = iy1
    iz = iz0
    if k & 4:
        iz = iz1
    return (iz * GH + iy) * GW + ix


@wp.kernel
def bilagrid_forward_kernel(grids: wp.array(dtype=Any, ndim=3), slot: wp.array(dtype=wp.int32),
                   rgb: wp.array(dtype=Any, ndim=3), xy: wp.array(dtype=Any, ndim=3),
                   out: wp.array(dtype=Any, ndim=3), centres: int, H: int, W: int, L: int, GH: int, GW: int):
    b, p = wp.tid()
    g = slot[b]
    r = rgb[b, p, 0]
    gg = rgb[b, p, 1]
    bb = rgb[b, p, 2]
    ix0, ix1, tx, gx, iy0, iy1, ty, gy, iz0, iz1, tz, gz = pixel_taps(rgb, xy, centres, b, p, H, W, L, GH, GW)
    for k in range(3):
        row = type(r)(0.0)
        for j in range(4):
            a = type(r)(0.0)
            for c in range(8):
                w = (factor((c >> 2) & 1, tz) * factor((c >> 1) & 1, ty)) * factor(c & 1, tx)
                a += w * grids[g, corner(c, ix0, ix1, iy0, iy1, iz0, iz1, GH, GW), 4 * k + j]
            if j == 0:
                row = a * r
            elif j == 1:
                row = row + a * gg
            elif j == 2:
                row = row + a * bb
            else:
                row = row + a
        out[b, p, k] = row


@wp.kernel
def bilagrid_backward_pixels_kernel(grids: wp.array(dtype=Any, ndim=3), slot: wp.array(dtype=wp.int32),
                           rgb: wp.array(dtype=Any, ndim=3), xy: wp.array(dtype=Any, ndim=3),
                           gout: wp.array(dtype=Any, ndim=3), grad_rgb: wp.array(dtype=Any, ndim=3),
                           grad_xy: wp.array(dtype=Any, ndim=3), centres: int, H: int, W: int, L: int,
                           GH: int, GW: int, need_rgb: int, need_xy: int):
    b, p = wp.tid()
    g = slot[b]
    r = rgb[b, p, 0]
    gg = rgb[b, p, 1]
    bb = rgb[b, p, 2]
    zero = type(r)(0.0)
    ix0, ix1, tx, gx, iy0, iy1, ty, gy, iz0, iz1, tz, gz = pixel_taps(rgb, xy, centres, b, p, H, W, L, GH, GW)
    dx = zero
    dy = zero
    dz = zero
    direct0 = zero
    direct1 = zero
    direct2 = zero
    for c in range(8):
        cell = corner(c, ix0, ix1, iy0, iy1, iz0, iz1, GH, GW)
        hx = c & 1
        hy = (c >> 1) & 1
        hz = (c >> 2) & 1
        w = (factor(hz, tz) * factor(hy, ty)) * factor(hx, tx)
        share = zero  # sum_j gA[j] * v[j] of this tap
        for k in range(3):
            go = gout[b, p, k]
            v0 = grids[g, cell, 4 * k]
            v1 = grids[g, cell, 4 * k + 1]
            v2 = grids[g, cell, 4 * k + 2]
            v3 = grids[g, cell, 4 * k + 3]
            share = share + (go * r) * v0
            share = share + (go * gg) * v1
            share = share + (go * bb) * v2
            share = share + go * v3
            direct0 += (w * v0) * go
            direct1 += (w * v1) * go
            direct2 += (w * v2) * go
        dx += ((slope_factor(hz, tz, 0) * slope_factor(hy, ty, 0)) * slope_factor(hx, tx, 1)) * share
        dy += ((slope_factor(hz, tz, 0) * slope_factor(hy, ty, 1)) * slope_factor(hx, tx, 0)) * share
        dz += ((slope_factor(hz, tz, 1) * slope_factor(hy, ty, 0)) * slope_factor(hx, tx, 0)) * share
    if gx == 0:
        dx = zero
    if gy == 0:
        dy = zero
    if gz == 0:
        dz = zero
    dz = dz * type(r)(L - 1)
    if need_rgb == 1:
        grad_rgb[b, p, 0] = direct0 + dz * type(r)(_W0)
        grad_rgb[b, p, 1] = direct1 + dz * type(r)(_W1)
        grad_rgb[b, p, 2] = direct2 + dz * type(r)(_W2)
    if need_xy == 1:
        grad_xy[b, p, 0] = dx * type(r)(GW - 1)
        grad_xy[b, p, 1] = dy * type(r)(GH - 1)


@wp.kernel
def bilagrid_backward_grid_kernel(slot: wp.array(dtype=wp.int32), order: wp.array(dtype=wp.int32),
                         items: wp.array(dtype=wp.int32, ndim=2), rgb: wp.array(dtype=Any, ndim=3),
                         xy: wp.array(dtype=Any, ndim=3), gout: wp.array(dtype=Any, ndim=3),
                         buffers: wp.array(dtype=Any, ndim=3), centres: int, H: int, W: int, L: int, GH: int,
                         GW: int, P: int):
    i = wp.tid()
    first = items[i, 1]  # the item's slot's first image in `order`
    for q in range(items[i, 2], items[i, 3]):
        b = order[first + q / P]
        p = q % P
        r = rgb[b, p, 0]
        gg = rgb[b, p, 1]
        bb = rgb[b, p, 2]
        ix0, ix1, tx, gx, iy0, iy1, ty, gy, iz0, iz1, tz, gz = pixel_taps(rgb, xy, centres, b, p, H, W, L, GH, GW)
        for c in range(8):
            w = (factor((c >> 2) & 1, tz) * factor((c >> 1) & 1, ty)) * factor(c & 1, tx)
            cell = corner(c, ix0, ix1, iy0, iy1, iz0, iz1, GH, GW)
            for k in range(3):
                go = gout[b, p, k]
                buffers[i, cell, 4 * k + 0] = buffers[i, cell, 4 * k + 0] + w * (go * r)
                buffers[i, cell, 4 * k + 1] = buffers[i, cell, 4 * k + 1] + w * (go * gg)
                buffers[i, cell, 4 * k + 2] = buffers[i, cell, 4 * k + 2] + w * (go * bb)
                buffers[i, cell, 4 * k + 3] = buffers[i, cell, 4 * k + 3] + w * go


@wp.kernel
def bilagrid_reduce_kernel(buffers: wp.array(dtype=Any, ndim=3), first_item: wp.array(dtype=wp.int32),
                  grad: wp.array(dtype=Any, ndim=3)):
    s, cell, c = wp.tid()
    v0 = buffers[0, cell, c]
    total = type(v0)(0.0)
    for i in range(first_item[s], first_item[s + 1]):
        total += buffers[i, cell, c]
    grad[s, cell, c] = total


def _slots(grid_index):
    """The used grids (sorted), each image's slot, the images in slot order (stable) and
    each slot's first image in that order."""
    used, slot = torch.unique(grid_index, sorted=True, return_inverse=True)
    order = torch.sort(slot, stable=True).indices
    counts = torch.bincount(slot, minlength=used.numel())
    starts = torch.cumsum(counts, 0) - counts
    return used, slot, order, counts, starts


def _items(counts, starts, P):
    """Work items (slot, first image, begin, end) and each slot's first item: the same
    plan for a given shape on every device (computed on the host)."""
    counts, starts = counts.tolist(), starts.tolist()
    run = max(_MIN_RUN, -(-sum(counts) * P // _MAX_ITEMS))
    items, first = [], []
    for s, (n, start) in enumerate(zip(counts, starts)):
        first.append(len(items))
        total = n * P
        for begin in range(0, max(total, 1), run):
            items.append((s, start, begin, min(total, begin + run)))
    first.append(len(items))
    return items, first


def _gridT(grids, used):
    return grids.index_select(0, used).permute(0, 2, 3, 4, 1).reshape(used.numel(), -1, 12).contiguous()


def _canonical(rgb, xy):
    common._check_size(rgb)
    return rgb.contiguous(), (xy.contiguous() if xy.numel() else rgb.new_zeros(1, 1, 2))


def forward(grids, rgb, xy, grid_index, height, width):
    common._init(rgb.device)
    B, P, _ = rgb.shape
    out = rgb.new_empty(B, P, 3)
    if B * P == 0:
        return out
    used, slot, *_ = _slots(grid_index)
    rgb_c, xy_c = _canonical(rgb, xy)
    N, _, L, GH, GW = grids.shape
    common._launch(bilagrid_forward_kernel, (B, P), rgb.device, rgb.dtype,
                   [common._wp(_gridT(grids, used)), wp.from_torch(slot.int()), common._wp(rgb_c),
                    common._wp(xy_c), common._wp(out), int(xy.numel() == 0), height, width, L, GH, GW])
    return out


def backward(gout, grids, rgb, xy, grid_index, height, width, output_mask):
    common._init(rgb.device)
    need_grids, need_rgb, need_xy = output_mask
    B, P, _ = rgb.shape
    N, _, L, GH, GW = grids.shape
    grad_grids = torch.zeros_like(grids, memory_format=torch.contiguous_format) if need_grids else grids.new_empty(0)
    grad_rgb = rgb.new_empty(B, P, 3) if need_rgb else rgb.new_empty(0)
    grad_xy = rgb.new_empty(B, P, 2) if need_xy else rgb.new_empty(0)
    if B * P == 0:
        return grad_grids, grad_rgb, grad_xy
    used, slot, order, counts, starts = _slots(grid_index)
    rgb_c, xy_c = _canonical(rgb, xy)
    go = gout.to(rgb.dtype).contiguous()
    centres = int(xy.numel() == 0)
    device, dtype = rgb.device, rgb.dtype
    ws = wp.from_torch(slot.int())
    if need_rgb or need_xy:
        _launch_pixels = [common._wp(_gridT(grids, used)), ws, common._wp(rgb_c), common._wp(xy_c),
                          common._wp(go), common._wp(grad_rgb if need_rgb else rgb_c),
                          common._wp(grad_xy if need_xy else xy_c), centres, height, width, L, GH, GW,
                          int(need_rgb), int(need_xy)]
        common._launch(bilagrid_backward_pixels_kernel, (B, P), device, dtype, _launch_pixels)
    if need_grids:
        items, first = _items(counts, starts, P)
        cells = L * GH * GW
        buffers = rgb.new_zeros(len(items), cells, 12)
        table = torch.tensor(items, dtype=torch.int32, device=device)
        common._launch(bilagrid_backward_grid_kernel, (len(items),), device, dtype,
                       [ws, wp.from_torch(order.int()), wp.from_torch(table), common._wp(rgb_c),
                        common._wp(xy_c), common._wp(go), common._wp(buffers), centres, height, width, L, GH,
                        GW, P])
        gradT = rgb.new_empty(used.numel(), cells, 12)
        common._launch(bilagrid_reduce_kernel, (used.numel(), cells, 12), device, dtype,
                       [common._wp(buffers), wp.from_torch(torch.tensor(first, dtype=torch.int32, device=device)),
                        common._wp(gradT)])
        grad_grids.index_copy_(0, used, gradT.view(used.numel(), L, GH, GW, 12).permute(0, 4, 1, 2, 3))
    return grad_grids, grad_rgb, grad_xy
