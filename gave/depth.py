"""Depth preprocessing of GAVE: sigmoid of metric depth with holes filled by an
iterative joint bilateral filter guided by the grey image."""

import math

import torch
import torch.nn.functional as F

WINDOW = 5  # 5x5 neighbourhoods
SIGMA_SPACE = 8.0
SIGMA_GREY = 8.0
CHECK_EVERY = 4  # iterations between host-side checks for remaining holes


def _spatial_weights(device, dtype):
    r = WINDOW // 2
    dy, dx = torch.meshgrid(torch.arange(-r, r + 1), torch.arange(-r, r + 1), indexing="ij")
    dist = torch.sqrt((dy**2 + dx**2).to(dtype))
    return torch.exp(-dist / SIGMA_SPACE).reshape(1, WINDOW * WINDOW, 1).to(device)


def _neighbours(x):
    """(B, 1, H, W) -> (B, 25, H*W): each pixel's 5x5 neighbourhood, zero outside."""
    return F.unfold(x, WINDOW, padding=WINDOW // 2)


def preprocess_depth(depth, rgb, max_iters=None):
    """2*s - 1 with s = sigmoid(depth) where depth > 0 and holes filled.

    Args:
        depth: (B, 1, H, W) depth in metres, 0 marks a hole.
        rgb: (B, 3, H, W) in [-1, 1]; its channel mean guides the filling.
        max_iters: bound on filling rounds (default: enough to cross the image, as each
            round grows the filled region by two pixels).

    Each round fills every hole pixel that has a valid neighbour with
    sum(w*s) / sum(w*m) over its 5x5 window, w = exp(-|dp|/8) * exp(-|dgrey|/8) (|dp| the
    Euclidean pixel offset, m the validity mask). Rounds stop when no hole is left, when a
    round fills nothing (holes no valid pixel can reach stay at s = 0), or at max_iters.
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"preprocess_depth: depth must be (B, 1, H, W), got {tuple(depth.shape)}")
    if rgb.dim() != 4 or rgb.shape[1] != 3 or rgb.shape[2:] != depth.shape[2:] or rgb.shape[0] != depth.shape[0]:
        raise ValueError(f"preprocess_depth: rgb must be (B, 3, H, W) = ({depth.shape[0]}, 3, "
                         f"{depth.shape[2]}, {depth.shape[3]}), got {tuple(rgb.shape)}")
    B, _, H, W = depth.shape
    if max_iters is None:
        max_iters = math.ceil(max(H, W) / (WINDOW // 2)) + 1
    valid = depth > 0
    s = torch.where(valid, torch.sigmoid(depth), torch.zeros_like(depth))
    m = valid.to(depth.dtype)
    grey = rgb.mean(1, keepdim=True)
    # Weights of the grey differences do not change between rounds: compute them once.
    grey_n = _neighbours(grey)
    w = _spatial_weights(depth.device, depth.dtype) * torch.exp(
        -(grey_n - grey.reshape(B, 1, H * W)).abs() / SIGMA_GREY)
    filled_before = None
    for it in range(max_iters):
        if it % CHECK_EVERY == 0:
            filled = m.sum()
            # One host sync every few rounds: stop when done or stuck.
            if bool(filled == m.numel()) or (filled_before is not None and bool(filled == filled_before)):
                break
            filled_before = filled
        num = (w * _neighbours(s)).sum(1).reshape(B, 1, H, W)
        den = (w * _neighbours(m)).sum(1).reshape(B, 1, H, W)
        new = (m == 0) & (den > 0)
        s = torch.where(new, num / den.clamp_min(torch.finfo(den.dtype).tiny), s)
        m = torch.where(new, torch.ones_like(m), m)
    return 2 * s - 1
