"""UR&R's training losses."""

import torch

CORRESPONDENCE_WEIGHT = 0.1


def photometric_loss(rendered, target, mask):
    """Mean L1 over covered pixels (normalised by the coverage), (B,)."""
    m = mask.to(rendered.dtype)
    per_pixel = (rendered - target).abs().mean(1, keepdim=True) * m
    return per_pixel.flatten(1).sum(1) / m.flatten(1).sum(1).clamp_min(1)


def depth_loss(rendered_depth, target_depth, mask):
    """Mean L1 of depth over covered pixels that have a measured depth, (B,)."""
    m = (mask & (target_depth > 0)).to(rendered_depth.dtype)
    err = (rendered_depth - target_depth).abs() * m
    return err.flatten(1).sum(1) / m.flatten(1).sum(1).clamp_min(1)


def pose_loss(Rt_est, Rt_gt):
    """Supervised variant: L1 between the estimated and true [R | t], (B,)."""
    return (Rt_est - Rt_gt).abs().flatten(1).mean(1)
