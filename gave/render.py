"""Differentiable point rendering in pure PyTorch (vectorised), as UR&R renders: each
point covers the pixels whose centre lies within `radius` pixels of its projection; per
pixel the `k` nearest points in depth are composited by the normalised weighted sum
with alpha = clamp(exp(-d^2 / r^2), 0, 0.99), d the distance to the pixel centre.

No step asks the host for a value or makes a shape that depends on the data (no host
synchronisation on CUDA, one graph under torch.compile): every candidate fragment stays,
and those that cover no pixel, or are not among their pixel's k nearest, are summed
into dump pixels past the images, which are dropped."""

import functools
import math

import torch

from .geometry import project

RADIUS = 2.0
POINTS_PER_PIXEL = 16
MAX_ALPHA = 0.99
# Dropped fragments are summed into this many dump pixels, fragment by fragment in turn: the
# million or so of a training batch added into one pixel serialised a card's atomic adds
# (the render took 15.9 ms of an H200's step against 4.5 ms for the compacting renderer).
DUMP_PIXELS = 4096


@functools.lru_cache(maxsize=None)
def _offset_tensors(radius, device):
    """_offsets on a GPU, made once: a copy to it waits for it, so a step makes none."""
    return tuple(torch.tensor(o, device=device) for o in _offsets(radius))


def _offsets(radius):
    """(dx, dy) of the pixels around a point's own pixel whose centre can lie within
    `radius` of the point: the nearest a centre dx pixels away gets is |dx| - 0.5 (the
    point anywhere in its pixel); the others (the corners, at radius 2) never count, and
    leaving them out changes no pixel's fragments nor their order."""
    r = int(math.ceil(radius))
    near = [max(abs(d) - 0.5, 0.0) for d in range(-r, r + 1)]
    pairs = [(dx, dy) for dy, ny in zip(range(-r, r + 1), near) for dx, nx in zip(range(-r, r + 1), near)
             if nx * nx + ny * ny <= radius * radius]
    return tuple(p[0] for p in pairs), tuple(p[1] for p in pairs)


def _run_starts(keys, position, search=None):
    """For each element of the sorted 1-D `keys`, the position of the first element equal to
    it. Two ways to the same integers: on a GPU a binary search per element (the running
    maximum's scan took 13.7 of the render's 29.1 ms on an H200), on the CPU the running
    maximum of the runs' first positions (there about half the search's time). `search`
    picks one (default: by device)."""
    if keys.is_cuda if search is None else search:
        return torch.searchsorted(keys, keys, out_int32=keys.dtype == torch.int32)
    first = torch.ones_like(keys, dtype=torch.bool)
    first[1:] = keys[1:] != keys[:-1]
    return torch.cummax(torch.where(first, position, 0), 0).values


def render_points(points, values, K, H, W, radius=RADIUS, k=POINTS_PER_PIXEL):
    """Renders camera-frame points (B, N, 3) carrying values (B, N, C) into (B, C, H, W),
    with the coverage mask (B, 1, H, W) and the composited depth (B, 1, H, W).
    Gradients flow to the points' positions (through alpha and depth) and values."""
    B, N, _ = points.shape
    C = values.shape[-1]
    uv, z = project(points, K)
    # Points nearest first (stably: ties keep their order), so that a stable sort of their
    # fragments by pixel alone leaves each pixel's fragments nearest first, ties in order.
    by_depth = torch.argsort(z.detach().reshape(B * N), stable=True)
    uv = uv.reshape(B * N, 2).index_select(0, by_depth)
    # On a GPU the offsets are copied there once (a copy waits for the device); elsewhere made
    # each call (a cached real tensor would meet fake ones under FakeTensorMode).
    dx, dy = (_offset_tensors(float(radius), points.device) if points.is_cuda else
              (torch.tensor(o, device=points.device) for o in _offsets(float(radius))))
    base = torch.floor(uv.detach()).long()  # (B*N, 2)
    px = base[:, 0, None] + dx  # (B*N, F) candidate pixels
    py = base[:, 1, None] + dy
    d2 = (px + 0.5 - uv[:, 0, None]) ** 2 + (py + 0.5 - uv[:, 1, None]) ** 2
    ok = (z.reshape(B * N).index_select(0, by_depth)[:, None] > 1e-6) & (d2 <= radius**2) & (px >= 0) & (px < W) \
        & (py >= 0) & (py < H)
    dump = B * H * W  # the pixel past the images
    pixel = torch.where(ok, ((by_depth // N)[:, None] * H + py) * W + px, dump).flatten()
    # Keep the k nearest of each pixel: a fragment's rank is its position in the sorted
    # fragments less that of its pixel's first.
    index = torch.int32 if dump + DUMP_PIXELS < 2**31 else torch.int64  # (int32 sorts faster)
    pixel, order = torch.sort(pixel.to(index), stable=True)
    position = torch.arange(pixel.numel(), device=pixel.device, dtype=index)
    rank = position - _run_starts(pixel, position)
    keep = (rank < k) & (pixel < dump)
    spread = dump + position.remainder(DUMP_PIXELS)
    pixel = torch.where(keep, pixel, spread).long()  # (index_add is slower with int32 indices)
    alpha = torch.exp(-d2.flatten().index_select(0, order) / radius**2).clamp(0, MAX_ALPHA)
    # where, not a product: a dropped fragment's gradient is exactly 0, even where its
    # point's value is not finite.
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    carried = torch.cat([values.reshape(B * N, C), z.reshape(B * N, 1)], 1).index_select(0, by_depth)
    frag = carried.index_select(0, order // d2.shape[1]) * alpha[:, None]
    num = frag.new_zeros(dump + DUMP_PIXELS, C + 1).index_add(0, pixel, frag)[:dump]
    den = alpha.new_zeros(dump + DUMP_PIXELS).index_add(0, pixel, alpha)[:dump]
    out = (num / den.clamp_min(1e-8)[:, None]).reshape(B, H, W, C + 1).permute(0, 3, 1, 2)
    mask = (den > 0).reshape(B, 1, H, W)
    return out[:, :C], mask, out[:, C:]
