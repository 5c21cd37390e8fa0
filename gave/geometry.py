"""Camera geometry: back-projection of depth maps and rigid transforms (B, 3, 4)."""

import torch


def pixel_grid(H, W, device=None, dtype=torch.float32):
    """Pixel centres (x + 0.5, y + 0.5) as (H*W, 2), row-major."""
    ys, xs = torch.meshgrid(torch.arange(H, device=device, dtype=dtype) + 0.5,
                            torch.arange(W, device=device, dtype=dtype) + 0.5, indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)


def backproject(depth, K):
    """Points (B, H*W, 3) of a depth map (B, 1, H, W) in metres with intrinsics K (B, 3, 3):
    pixel centres through K^-1 scaled by depth. Pixels without depth (0) land at the
    origin, as in UR&R."""
    B, _, H, W = depth.shape
    uv1 = torch.cat([pixel_grid(H, W, depth.device, depth.dtype),
                     depth.new_ones(H * W, 1)], -1)  # (HW, 3)
    rays = uv1 @ torch.linalg.inv(K).transpose(1, 2)  # (B, HW, 3)
    return rays * depth.reshape(B, H * W, 1)


def transform(Rt, points):
    """Rt (B, 3, 4) applied to points (B, N, 3)."""
    return points @ Rt[:, :, :3].transpose(1, 2) + Rt[:, None, :, 3]


def project(points, K):
    """Pixel coordinates (B, N, 2) and depths (B, N) of camera-frame points."""
    z = points[..., 2]
    uvw = points @ K.transpose(1, 2)
    return uvw[..., :2] / z.clamp_min(1e-8)[..., None], z


def invert(Rt):
    R, t = Rt[:, :, :3], Rt[:, :, 3:]
    Ri = R.transpose(1, 2)
    return torch.cat([Ri, -Ri @ t], -1)


def compose(a, b):
    """a after b."""
    R = a[:, :, :3] @ b[:, :, :3]
    t = a[:, :, :3] @ b[:, :, 3:] + a[:, :, 3:]
    return torch.cat([R, t], -1)
