"""Differentiable point rendering in pure PyTorch (vectorised), as UR&R renders: each
point covers the pixels whose centre lies within `radius` pixels of its projection; per
pixel the `k` nearest points in depth are composited by the normalised weighted sum
with alpha = clamp(exp(-d^2 / r^2), 0, 0.99), d the distance to the pixel centre.

No step asks the host for a value or makes a shape that depends on the data (no host
synchronisation on CUDA, one graph under torch.compile): every candidate fragment stays,
and those that cover no pixel, or are not among their pixel's k nearest, are summed
into a dump pixel past the images, which is dropped."""

import math

import torch

from .geometry import project

RADIUS = 2.0
POINTS_PER_PIXEL = 16
MAX_ALPHA = 0.99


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
    dx, dy = (torch.tensor(o, device=points.device) for o in _offsets(float(radius)))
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
    index = torch.int32 if dump < 2**31 else torch.int64  # (int32 sorts faster)
    pixel, order = torch.sort(pixel.to(index), stable=True)
    position = torch.arange(pixel.numel(), device=pixel.device, dtype=index)
    first = torch.ones_like(pixel, dtype=torch.bool)
    first[1:] = pixel[1:] != pixel[:-1]
    rank = position - torch.cummax(torch.where(first, position, 0), 0).values
    keep = (rank < k) & (pixel < dump)
    pixel = torch.where(keep, pixel, dump).long()  # (index_add is slower with int32 indices)
    alpha = torch.exp(-d2.flatten().index_select(0, order) / radius**2).clamp(0, MAX_ALPHA)
    # where, not a product: a dropped fragment's gradient is exactly 0, even where its
    # point's value is not finite.
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    carried = torch.cat([values.reshape(B * N, C), z.reshape(B * N, 1)], 1).index_select(0, by_depth)
    frag = carried.index_select(0, order // d2.shape[1]) * alpha[:, None]
    num = frag.new_zeros(dump + 1, C + 1).index_add(0, pixel, frag)[:dump]
    den = alpha.new_zeros(dump + 1).index_add(0, pixel, alpha)[:dump]
    out = (num / den.clamp_min(1e-8)[:, None]).reshape(B, H, W, C + 1).permute(0, 3, 1, 2)
    mask = (den > 0).reshape(B, 1, H, W)
    return out[:, :C], mask, out[:, C:]
