"""Warp kernels of bilateral_slice (CPU and CUDA), with hand-written backward kernels.

The same geometry as csrc/bilateral_slice/geometry.h (docs/semantics.md):
- forward: one thread per pixel (on a GPU, per pixel and chunk of groups where pixels
  alone give too few threads), the coefficients blended from the eight grid taps
  channel by channel and applied at once, never stored;
- backward_pixels: one thread per pixel for the input and guide gradients;
- backward_grid: a gather, one thread per (image, output channel, cell) summing the
  output channel's K grid channels over the pixels whose taps touch that cell, in a
  fixed order (on a GPU, over row ranges of the footprint summed afterwards): no
  atomics, no races, the same bits every run.
Kernels are generic over float32/float64 and compile on first use into Warp's cache.
"""

from typing import Any

import torch
import warp as wp

# No banner or per-module compile messages in users' logs (quiet: warp 1.0; log_level: newer).
wp.config.quiet = True
if hasattr(wp, "LOG_WARNING"):
    wp.config.log_level = wp.LOG_WARNING

_INT32_MAX = 2**31 - 1
_initialized = False


def _init(device=None):
    global _initialized
    if not _initialized:
        wp.init()
        _initialized = True
    if device is not None and device.type == "cuda" and not wp.is_cuda_available():
        raise RuntimeError(
            "bilateral_slice: warp-lang sees no CUDA device (a CPU-only warp build, or no "
            "driver it can load); use backend='native' or 'reference' on CUDA tensors"
        )


@wp.func
def axis_tap(x: int, size: int, cells: int, one: Any):
    """Taps (i0, i1) and the weight t of i1 on one spatial axis (weight of i0 is 1 - t)."""
    u = (type(one)(x) + one * type(one)(0.5)) * type(one)(cells) / type(one)(size) - one * type(one)(0.5)
    f = wp.floor(u)
    k = int(f)
    return wp.clamp(k, 0, cells - 1), wp.clamp(k + 1, 0, cells - 1), u - f


@wp.func
def depth_taps(guide: Any, GD: int, llt: int):
    """(i0, i1, w0, w1, dw0, dw1) on the depth axis; dw = d weight / d z, the slope in the
    depth position z (the guide gradient takes z's slope GD once, at its end)."""
    one = type(guide)(1.0)
    zero = type(guide)(0.0)
    gd = type(guide)(GD)
    z = guide * gd
    i0 = int(0)
    i1 = int(0)
    w0 = zero
    w1 = zero
    dw0 = zero
    dw1 = zero
    if z != z:  # NaN guide: NaN out
        w0 = z
        w1 = z
        dw0 = z
        dw1 = z
    elif llt != 0:
        if z > -one and z < gd:
            f = wp.floor(z)
            t = z - f
            k = int(f)
            if k >= 0:
                i0 = k
                w0 = one - t
                dw0 = -one
            if k + 1 < GD:
                i1 = k + 1
                w1 = t
                dw1 = one
    else:
        z = wp.clamp(z - one * type(guide)(0.5), -one, gd)
        f = wp.floor(z)
        t = z - f
        k = int(f)
        i0 = wp.clamp(k, 0, GD - 1)
        i1 = wp.clamp(k + 1, 0, GD - 1)
        w0 = one - t
        w1 = t
        dw0 = -one
        dw1 = one
    return i0, i1, w0, w1, dw0, dw1


@wp.func
def pixel_cells(y: int, x: int, H: int, W: int, GH: int, GW: int, one: Any):
    """A pixel's spatial taps: row offsets y0*GW, y1*GW into the flattened cells, the
    columns x0, x1 and the weights ty, tx of y1 and x1."""
    y0, y1, ty = axis_tap(y, H, GH, one)
    x0, x1, tx = axis_tap(x, W, GW, one)
    return y0 * GW, y1 * GW, ty, x0, x1, tx


@wp.func
def depth_bins(grid: wp.array(dtype=Any, ndim=4), b: int, c: int, z0: int, z1: int, y0: int,
               y1: int, x0: int, x1: int, ty: Any, tx: Any):
    """Channel c bilinearly interpolated at the pixel in its two depth bins z0, z1 (the
    grid is (B, Cg, GD, GH*GW); y0, y1 come premultiplied by GW)."""
    one = type(ty)(1.0)
    row00 = (one - tx) * grid[b, c, z0, y0 + x0] + tx * grid[b, c, z0, y0 + x1]
    row01 = (one - tx) * grid[b, c, z0, y1 + x0] + tx * grid[b, c, z0, y1 + x1]
    row10 = (one - tx) * grid[b, c, z1, y0 + x0] + tx * grid[b, c, z1, y0 + x1]
    row11 = (one - tx) * grid[b, c, z1, y1 + x0] + tx * grid[b, c, z1, y1 + x1]
    return (one - ty) * row00 + ty * row01, (one - ty) * row10 + ty * row11


@wp.kernel
def forward_kernel(grid: wp.array(dtype=Any, ndim=4), guide: wp.array(dtype=Any, ndim=3),
                   inp: wp.array(dtype=Any, ndim=4), out: wp.array(dtype=Any, ndim=4),
                   GH: int, GW: int, kin: int, kout: int, has_offset: int, llt: int,
                   groups_per_chunk: int):
    chunk, b, y, x = wp.tid()
    GD = grid.shape[2]
    H = guide.shape[1]
    W = guide.shape[2]
    g_val = guide[b, y, x]
    y0, y1, ty, x0, x1, tx = pixel_cells(y, x, H, W, GH, GW, type(g_val)(1.0))
    z0, z1, wz0, wz1, dw0, dw1 = depth_taps(g_val, GD, llt)
    K = kin + has_offset
    g_begin = chunk * groups_per_chunk
    g_end = wp.min(g_begin + groups_per_chunk, inp.shape[1] / kin)
    for g in range(g_begin, g_end):
        for o in range(kout):
            co = g * kout + o
            acc = type(g_val)(0.0)
            for i in range(kin):
                lo, hi = depth_bins(grid, b, co * K + i, z0, z1, y0, y1, x0, x1, ty, tx)
                acc += (wz0 * lo + wz1 * hi) * inp[b, g * kin + i, y, x]
            if has_offset != 0:
                lo, hi = depth_bins(grid, b, co * K + kin, z0, z1, y0, y1, x0, x1, ty, tx)
                acc += wz0 * lo + wz1 * hi
            out[b, co, y, x] = acc


@wp.kernel
def backward_pixels_kernel(grid: wp.array(dtype=Any, ndim=4), guide: wp.array(dtype=Any, ndim=3),
                           inp: wp.array(dtype=Any, ndim=4), gout: wp.array(dtype=Any, ndim=4),
                           grad_input: wp.array(dtype=Any, ndim=4),
                           grad_guide: wp.array(dtype=Any, ndim=3), kin: int, kout: int,
                           has_offset: int, llt: int, need_input: int, need_guide: int,
                           GH: int, GW: int):
    b, y, x = wp.tid()
    GD = grid.shape[2]
    H = guide.shape[1]
    W = guide.shape[2]
    g_val = guide[b, y, x]
    y0, y1, ty, x0, x1, tx = pixel_cells(y, x, H, W, GH, GW, type(g_val)(1.0))
    z0, z1, wz0, wz1, dw0, dw1 = depth_taps(g_val, GD, llt)
    K = kin + has_offset
    groups = inp.shape[1] / kin
    gg = type(g_val)(0.0)
    for g in range(groups):
        for i in range(K):
            v = type(g_val)(1.0)  # the offset "input"
            if i < kin:
                v = inp[b, g * kin + i, y, x]
            acc = type(g_val)(0.0)
            for o in range(kout):
                co = g * kout + o
                go = gout[b, co, y, x]
                c = co * K + i
                lo, hi = depth_bins(grid, b, c, z0, z1, y0, y1, x0, x1, ty, tx)
                if need_input != 0 and i < kin:
                    acc += (wz0 * lo + wz1 * hi) * go
                # The slope times the coefficient's gradient, in the reference's order
                # (docs/semantics.md): no partial result larger than the reference's.
                gg += (dw0 * lo + dw1 * hi) * (go * v)
            if need_input != 0 and i < kin:
                grad_input[b, g * kin + i, y, x] = acc
    if need_guide != 0:
        grad_guide[b, y, x] = gg * type(g_val)(GD)  # z's slope in the guide


@wp.func
def pixel_range(cell: int, size: int, cells: int):
    """Pixels [lo, hi] whose taps may touch `cell`: a bound a pixel or two wide, since
    pixel u = (x + 0.5) * cells / size - 0.5 touches cells floor(u) and floor(u) + 1;
    callers weigh each pixel by its exact taps."""
    scale = float(size) / float(cells)
    lo = int(wp.floor((float(cell) - 0.5) * scale - 0.5)) - 1
    hi = int(wp.ceil((float(cell) + 1.5) * scale - 0.5)) + 1
    if cell == 0:
        lo = 0
    if cell == cells - 1:
        hi = size - 1
    return wp.max(lo, 0), wp.min(hi, size - 1)


@wp.func
def tap_k(k: int, i0: int, i1: int, t: Any):
    """Tap k (0: the lower, 1: the upper) of an axis' two: its index and weight."""
    if k == 1:
        return i1, t
    return i0, type(t)(1.0) - t


@wp.kernel
def backward_grid_kernel(guide: wp.array(dtype=Any, ndim=3), inp: wp.array(dtype=Any, ndim=4),
                         gout: wp.array(dtype=Any, ndim=4), partial: wp.array(dtype=Any, ndim=4),
                         GH: int, GW: int, kin: int, kout: int, has_offset: int, llt: int,
                         rows_per_part: int):
    """One thread per (part, image, output channel, cell): the K grid channels of output
    channel co at one cell, summed over the part's rows of the cell's footprint. A pixel's
    taps and output gradient are computed once for the K channels (not once per channel).
    partial is (parts * B, Cg, GD, GH*GW); the caller sums the parts in a fixed order."""
    pb, co, cell = wp.tid()
    B = guide.shape[0]
    part = pb / B
    b = pb - part * B
    GD = partial.shape[2]
    H = guide.shape[1]
    W = guide.shape[2]
    gy = cell / GW
    gx = cell - gy * GW
    K = kin + has_offset
    first_in = (co / kout) * kin
    ylo, yhi = pixel_range(gy, H, GH)
    xlo, xhi = pixel_range(gx, W, GW)
    y_begin = ylo + part * rows_per_part
    y_end = wp.min(yhi, y_begin + rows_per_part - 1)
    for y in range(y_begin, y_end + 1):
        g0 = guide[b, y, 0]
        one = type(g0)(1.0)
        y0, y1, ty = axis_tap(y, H, GH, one)
        # Each of the pixel's taps that is this cell adds on its own (two where a tap is
        # clamped onto it), also with weight zero, as the semantics read both taps: 0 * Inf
        # and 0 * NaN are NaN there. A pixel whose taps miss the cell adds nothing.
        for ky in range(2):
            yk, wy = tap_k(ky, y0, y1, ty)
            if yk == gy:
                for x in range(xlo, xhi + 1):
                    x0, x1, tx = axis_tap(x, W, GW, one)
                    for kx in range(2):
                        xk, wx = tap_k(kx, x0, x1, tx)
                        if xk == gx:
                            z0, z1, wz0, wz1, dw0, dw1 = depth_taps(guide[b, y, x], GD, llt)
                            d = wy * wx * gout[b, co, y, x]
                            for i in range(K):
                                v = one
                                if i < kin:
                                    v = inp[b, first_in + i, y, x]
                                c = co * K + i
                                partial[pb, c, z0, cell] = partial[pb, c, z0, cell] + wz0 * d * v
                                partial[pb, c, z1, cell] = partial[pb, c, z1, cell] + wz1 * d * v


# Threads the kernels aim at on a GPU where images x channels x cells (or x pixels) give
# too few to hide memory latency: the grid gradient splits each cell's footprint into row
# ranges ("parts", summed afterwards in a fixed order), of at least _MIN_ROWS_PER_PART
# rows; the forward splits the groups into chunks. (Measured on an H100, docs/design.md:
# shorter parts were slower at HDRNet's large footprints; chunks made backward_pixels
# slower, so it has none.) Warp runs a CPU launch as one loop: there, more threads only
# cost partial sums.
_GRID_GRAD_THREADS_CUDA = 1 << 19
_MIN_ROWS_PER_PART = 11
_PIXEL_THREADS_CUDA = 1 << 20


def _grid_grad_parts(device, B, Cout, cells, footprint_rows):
    if device.type != "cuda":
        return 1
    wanted = -(-_GRID_GRAD_THREADS_CUDA // max(1, B * Cout * cells))
    return max(1, min(wanted, footprint_rows // _MIN_ROWS_PER_PART))


def _groups_per_chunk(device, pixels, groups):
    if device.type != "cuda":
        return groups
    chunks = max(1, min(groups, -(-_PIXEL_THREADS_CUDA // max(1, pixels))))
    return -(-groups // chunks)


def _check_size(*tensors):
    for t in tensors:
        if t.numel() > _INT32_MAX:
            raise ValueError(
                f"bilateral_slice: the warp backend indexes with 32-bit integers; a tensor of "
                f"shape {tuple(t.shape)} is too large for it (use backend='native')"
            )


def _wp(t):
    return wp.from_torch(t.detach().contiguous(), requires_grad=False)


def _wp_grid(t):
    """Warp arrays have at most 4 dimensions: the grid travels as (B, Cg, GD, GH*GW)."""
    return _wp(t.detach().contiguous().flatten(3))


_DTYPES = {torch.float32: wp.float32, torch.float64: wp.float64}
_overloads = {}


def _kernel(kernel, dtype):
    """The kernel's overload for one dtype, resolved once: a launch of a generic kernel
    would infer it from the arguments on every call, a large part of Warp's host time."""
    key = (kernel.module.name, kernel.key, dtype)  # kernels of two modules may share a name
    if key not in _overloads:
        arrays = {a.label: wp.array(dtype=_DTYPES[dtype], ndim=a.type.ndim)
                  for a in kernel.adj.args if isinstance(a.type, wp.array) and a.type.dtype is Any}
        _overloads[key] = wp.overload(kernel, arrays)
    return _overloads[key]


_streams = {}


def _launch(kernel, dim, device, dtype, inputs):
    """Launches on torch's current stream (on a GPU), so that ordering with torch holds.
    Warp's view of a torch stream is kept per stream: making one registers the stream
    with Warp each time."""
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        torch_stream = torch.cuda.current_stream(index)
        key = (index, torch_stream.cuda_stream)
        if key not in _streams:
            _streams[key] = wp.stream_from_torch(torch_stream)
        stream = _streams[key]
        wp.launch(_kernel(kernel, dtype), dim=dim, inputs=inputs, stream=stream)
    else:
        wp.launch(_kernel(kernel, dtype), dim=dim, inputs=inputs, device="cpu")


def _shape(grid, inp, groups, has_offset):
    B, Cin, H, W = inp.shape
    kin = Cin // groups
    kout = grid.shape[1] // (groups * (kin + int(has_offset)))
    return B, H, W, kin, kout


def forward(grid, guide, inp, groups, has_offset, mode):
    _init(inp.device)
    _check_size(grid, guide, inp)
    B, H, W, kin, kout = _shape(grid, inp, groups, has_offset)
    out = inp.new_empty(B, groups * kout, H, W)
    if B == 0:
        return out
    per_chunk = _groups_per_chunk(inp.device, B * H * W, groups)
    chunks = -(-groups // per_chunk)
    _launch(forward_kernel, (chunks, B, H, W), inp.device, inp.dtype,
            [_wp_grid(grid), _wp(guide), _wp(inp), _wp(out), grid.shape[3], grid.shape[4], kin,
             kout, int(has_offset), int(mode == "llt"), per_chunk])
    return out


def backward(gout, grid, guide, inp, groups, has_offset, mode, output_mask):
    _init(inp.device)
    _check_size(grid, guide, inp, gout)
    B, H, W, kin, kout = _shape(grid, inp, groups, has_offset)
    need_grid, need_guide, need_input = output_mask
    device, dtype = inp.device, inp.dtype
    GH, GW = grid.shape[3], grid.shape[4]
    # A bound on the rows of any cell's footprint (pixel_range spans 2*H/GH + 5).
    rows = 2 * -(-H // GH) + 6
    parts = _grid_grad_parts(device, B, groups * kout, GH * GW, rows)
    grad_grid = grid.new_empty(0)
    if need_grid:  # accumulated into: zeros (the parts' partial sums when there are several)
        grad_grid = torch.zeros_like(grid, memory_format=torch.contiguous_format) if parts == 1 \
            else grid.new_zeros(parts * B, *grid.shape[1:])
    grad_guide = torch.empty_like(guide, memory_format=torch.contiguous_format) if need_guide \
        else guide.new_empty(0)
    grad_input = torch.empty_like(inp, memory_format=torch.contiguous_format) if need_input \
        else inp.new_empty(0)
    if B == 0:
        return grad_grid, grad_guide, grad_input
    g, gd, x, go = _wp_grid(grid), _wp(guide), _wp(inp), _wp(gout.to(dtype))
    llt = int(mode == "llt")
    if need_grid:  # first: the longest kernel, whose run hides the next launch's host time
        _launch(backward_grid_kernel, (parts * B, groups * kout, GH * GW), device, dtype,
                [gd, x, go, _wp_grid(grad_grid), GH, GW, kin, kout, int(has_offset), llt,
                 -(-rows // parts)])
        if parts > 1:
            grad_grid = grad_grid.view(parts, *grid.shape).sum(0)  # a fixed order: deterministic
    if need_guide or need_input:
        # Unused outputs still need arrays of the right rank: pass the inputs.
        _launch(backward_pixels_kernel, (B, H, W), device, dtype,
                [g, gd, x, go, _wp(grad_input) if need_input else x,
                 _wp(grad_guide) if need_guide else gd, kin, kout, int(has_offset), llt,
                 int(need_input), int(need_guide), GH, GW])
    return grad_grid, grad_guide, grad_input
