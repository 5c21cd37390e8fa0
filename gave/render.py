"""Differentiable point rendering in pure PyTorch (vectorised), as UR&R renders: each
point covers the pixels whose centre lies within `radius` pixels of its projection; per
pixel the `k` nearest points in depth are composited by the normalised weighted sum
with alpha = clamp(exp(-d^2 / r^2), 0, 0.99), d the distance to the pixel centre."""

import math

import torch

from .geometry import project

RADIUS = 2.0
POINTS_PER_PIXEL = 16
MAX_ALPHA = 0.99


def render_points(points, values, K, H, W, radius=RADIUS, k=POINTS_PER_PIXEL):
    """Renders camera-frame points (B, N, 3) carrying values (B, N, C) into (B, C, H, W),
    with the coverage mask (B, 1, H, W) and the composited depth (B, 1, H, W).
    Gradients flow to the points' positions (through alpha and depth) and values."""
    B, N, _ = points.shape
    C = values.shape[-1]
    uv, z = project(points, K)
    r = int(math.ceil(radius))
    offs = torch.arange(-r, r + 1, device=points.device)
    dy, dx = torch.meshgrid(offs, offs, indexing="ij")
    base = torch.floor(uv.detach()).long()  # (B, N, 2)
    px = base[..., 0, None] + dx.reshape(1, 1, -1)  # (B, N, F) candidate pixels
    py = base[..., 1, None] + dy.reshape(1, 1, -1)
    d2 = (px + 0.5 - uv[..., 0, None]) ** 2 + (py + 0.5 - uv[..., 1, None]) ** 2
    ok = (z[..., None] > 1e-6) & (d2 <= radius**2) & (px >= 0) & (px < W) & (py >= 0) & (py < H)
    batch = torch.arange(B, device=points.device).reshape(B, 1, 1).expand_as(px)
    point = torch.arange(N, device=points.device).reshape(1, N, 1).expand_as(px)
    pixel = (batch * H + py) * W + px
    pixel, point_b, point_n, frag_d2 = pixel[ok], batch[ok], point[ok], d2[ok]
    depth = z[point_b, point_n]
    # Fragments grouped by pixel, nearest first; keep the k nearest of each pixel.
    order = torch.argsort(depth.detach(), stable=True)
    order = order[torch.argsort(pixel[order], stable=True)]
    pixel, point_b, point_n, frag_d2, depth = (t[order] for t in (pixel, point_b, point_n, frag_d2, depth))
    _, counts = torch.unique_consecutive(pixel, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(pixel.numel(), device=pixel.device) - torch.repeat_interleave(starts, counts)
    keep = rank < k
    pixel, point_b, point_n, frag_d2, depth = (t[keep] for t in (pixel, point_b, point_n, frag_d2, depth))
    alpha = torch.exp(-frag_d2 / radius**2).clamp(0, MAX_ALPHA)
    frag = torch.cat([values[point_b, point_n], depth[:, None]], 1) * alpha[:, None]
    num = frag.new_zeros(B * H * W, C + 1).index_add(0, pixel, frag)
    den = alpha.new_zeros(B * H * W).index_add(0, pixel, alpha)
    out = (num / den.clamp_min(1e-8)[:, None]).reshape(B, H, W, C + 1).permute(0, 3, 1, 2)
    mask = (den > 0).reshape(B, 1, H, W)
    return out[:, :C], mask, out[:, C:]
