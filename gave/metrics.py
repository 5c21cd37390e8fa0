"""Registration metrics of the paper (UR&R's definitions)."""

import numpy as np
import torch

from .geometry import transform

ROTATION_THRESHOLDS = (5.0, 10.0, 45.0)  # degrees
TRANSLATION_THRESHOLDS = (5.0, 10.0, 25.0)  # cm
CHAMFER_THRESHOLDS = (1.0, 5.0, 10.0)  # x 1e-3 m^2
PIXEL_THRESHOLDS = (2.0, 4.0, 10.0)


def rotation_error(R_est, R_gt):
    """Degrees: the angle of R_est R_gt^T, acos((trace - 1) / 2) clamped to [-1, 1] for
    rotations, computed in the equal chord form 2 asin(|R_est - R_gt|_F / sqrt(8)),
    which stays exact near zero (acos of 1 - 1e-8 is already 0.008 degrees)."""
    chord = (R_est - R_gt).flatten(-2).norm(dim=-1) / 8 ** 0.5
    return torch.rad2deg(2 * torch.asin(chord.clamp(0, 1)))


def translation_error(t_est, t_gt):
    """Centimetres."""
    return (t_est - t_gt).norm(dim=-1) * 100


def _nn_sq(a, b):
    """Squared distance from each point of a (B, N, 3) to its nearest neighbour in b
    (B, M, 3): exact, by a k-d tree (clouds of 30k points would need a 30k x 30k
    distance matrix otherwise), its queries on every core."""
    from scipy.spatial import cKDTree

    out = [cKDTree(y.detach().cpu().double().numpy()).query(x.detach().cpu().double().numpy(), workers=-1)[0]
           for x, y in zip(a, b)]
    return torch.tensor(np.stack(out), device=a.device).square().to(a.dtype)


def chamfer(p0, p1, Rt_est, Rt_gt):
    """UR&R's Chamfer measure, x 1000: the two views' points brought into view 1 by the
    estimated and by the true pose, joined, then the sum of the two directional means
    of squared nearest-neighbour distances between the estimated and the true clouds.
    p0, p1 (B, N, 3) valid points of each view."""
    est = torch.cat([transform(Rt_est, p0), p1], 1)
    gt = torch.cat([transform(Rt_gt, p0), p1], 1)
    return (_nn_sq(est, gt).mean(-1) + _nn_sq(gt, est).mean(-1)) * 1000


def accuracies(errors, thresholds):
    """Share (percent) of errors under each threshold."""
    return {t: 100.0 * (errors < t).float().mean().item() for t in thresholds}


def summary(rot, trans, cham=None):
    """Means, medians and accuracies at the paper's thresholds, as a flat dict."""
    out = {}
    for name, err, ths in (("rotation", rot, ROTATION_THRESHOLDS), ("translation", trans, TRANSLATION_THRESHOLDS),
                           ("chamfer", cham, CHAMFER_THRESHOLDS)):
        if err is None:
            continue
        err = err.flatten().float()
        out[f"{name}_mean"] = err.mean().item()
        out[f"{name}_median"] = err.median().item()
        for t, acc in accuracies(err, ths).items():
            out[f"{name}_acc@{t:g}"] = acc
    return out


def correspondence_accuracy(uv1, points0, Rt_gt, K):
    """Share (percent) of matches whose view-0 point, moved by the true pose and
    projected, lands within each pixel threshold of its matched view-1 pixel.
    uv1 (B, M, 2) matched pixel centres in view 1, points0 (B, M, 3) the view-0 points."""
    moved = transform(Rt_gt, points0)
    proj = moved @ K.transpose(1, 2)
    uv = proj[..., :2] / proj[..., 2:].clamp_min(1e-8)
    dist = (uv - uv1).norm(dim=-1)
    return {t: 100.0 * (dist < t).float().mean().item() for t in PIXEL_THRESHOLDS}


def feature_match_recall(p0, p1, Rt_gt, inlier_distance=0.05, inlier_ratio=0.5):
    """Per pair: 1 when at least `inlier_ratio` of the matches (p0_i, p1_i) are within
    `inlier_distance` metres under the true pose; the recall is the mean over pairs."""
    dist = (transform(Rt_gt, p0) - p1).norm(dim=-1)
    ratio = (dist < inlier_distance).float().mean(-1)
    return 100.0 * (ratio >= inlier_ratio).float().mean().item()
