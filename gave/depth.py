"""Depth preprocessing of GAVE: sigmoid of metric depth with holes filled by an
iterative joint bilateral filter guided by the grey image."""

import math

import torch
import torch.nn.functional as F

WINDOW = 5  # 5x5 neighbourhoods
SIGMA_SPACE = 8.0
SIGMA_GREY = 8.0
CHECK_EVERY = 4  # iterations between host-side checks for remaining holes
HOLE_BLOCK = 64  # hole pixels are filled in columns of this many (see preprocess_depth)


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

    The images of a batch are independent: each gets the bits it gets in a call of its own
    (a round that fills nothing in an image changes nothing there, and every hole's tap sum
    is ordered alike, see HOLE_BLOCK), so the training step preprocesses both views of its
    pairs in one call.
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
    grey = rgb.mean(1, keepdim=True)
    # Weights of the grey differences do not change between rounds: compute them once.
    grey_n = _neighbours(grey)
    w = _spatial_weights(depth.device, depth.dtype) * torch.exp(
        -(grey_n - grey.reshape(B, 1, H * W)).abs() / SIGMA_GREY)
    # Only holes change, so each round reads the windows of the holes alone: (25, holes)
    # gathers from the zero-padded images (the zeros outside, as unfold's), summed over
    # the taps as whole-image rounds sum them (a (25, n) sum over its first dimension, n a
    # multiple of HOLE_BLOCK: no remainder, whose sum torch orders differently), so that
    # both give the same bits where the image's pixel count is such a multiple too.
    holes = (~valid).flatten().nonzero()[:, 0]
    if len(holes) == 0:
        return 2 * s - 1
    count = len(holes)
    r = WINDOW // 2
    P = (H + 2 * r) * (W + 2 * r)  # pixels of one zero-padded image
    b, y, x = holes // (H * W), holes % (H * W) // W, holes % W
    ky, kx = torch.meshgrid(torch.arange(WINDOW, device=depth.device), torch.arange(WINDOW, device=depth.device),
                            indexing="ij")
    centre = b * P + (y + r) * (W + 2 * r) + x + r
    window = centre + ((ky.reshape(-1, 1) - r) * (W + 2 * r) + kx.reshape(-1, 1) - r)  # (25, holes)
    w = w.transpose(0, 1).reshape(WINDOW * WINDOW, -1)[:, holes]
    # Padding columns read the padded image's first (zero) pixel with weight 0: never filled.
    extra = -count % HOLE_BLOCK
    centre, window, w = F.pad(centre, (0, extra)), F.pad(window, (0, extra)), F.pad(w, (0, extra))
    s = F.pad(s, (r, r, r, r)).flatten()
    m = F.pad(valid.to(depth.dtype), (r, r, r, r)).flatten()
    tiny = torch.finfo(depth.dtype).tiny
    left_before = None
    for it in range(max_iters):
        if it % CHECK_EVERY == 0:
            left = int((m[centre[:count]] == 0).sum())  # one host sync every few rounds: stop when done or stuck
            if left == 0 or left == left_before:
                break
            left_before = left
        num = (w * s[window]).sum(0)
        den = (w * m[window]).sum(0)
        new = (m[centre] == 0) & (den > 0)
        s[centre] = torch.where(new, num / den.clamp_min(tiny), s[centre])
        m[centre] = torch.where(new, torch.ones_like(den), m[centre])
    s = s.reshape(B, 1, H + 2 * r, W + 2 * r)[:, :, r:-r, r:-r]
    return 2 * s - 1
