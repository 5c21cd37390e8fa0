"""The paper's first baseline: SIFT matches (OpenCV) back-projected to 3D, then RANSAC
over rigid fits and a least-squares refit on the inliers."""

import numpy as np
import torch

from .alignment import residuals, weighted_procrustes

RATIO = 0.8  # Lowe's ratio test
ITERATIONS = 1000
INLIER_M = 0.05


def _cv2():
    try:
        import cv2
    except ImportError:
        raise ImportError("the SIFT baseline needs OpenCV: pip install opencv-python-headless") from None
    return cv2


def _gray(rgb):
    return ((rgb.float().mean(0) + 1) * 127.5).clamp(0, 255).round().to(torch.uint8).cpu().numpy()


def sift_matches(rgb0, depth0, rgb1, depth1, K):
    """Ratio-test SIFT matches with depth at both ends: (p0 (M, 3), p1 (M, 3), uv1 (M, 2))
    in metres / continuous pixel coordinates (pixel x spans [x, x+1))."""
    cv2 = _cv2()
    sift = cv2.SIFT_create()
    kp0, des0 = sift.detectAndCompute(_gray(rgb0), None)
    kp1, des1 = sift.detectAndCompute(_gray(rgb1), None)
    empty = torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0, 2)
    if des0 is None or des1 is None or len(kp0) < 2 or len(kp1) < 2:
        return empty
    pairs = [m for m, n in (p for p in cv2.BFMatcher(cv2.NORM_L2).knnMatch(des0, des1, k=2) if len(p) == 2)
             if m.distance < RATIO * n.distance]
    if not pairs:
        return empty
    # OpenCV puts pixel centres on integers; gave.geometry puts them at +0.5.
    uv0 = np.array([kp0[m.queryIdx].pt for m in pairs], dtype=np.float64) + 0.5
    uv1 = np.array([kp1[m.trainIdx].pt for m in pairs], dtype=np.float64) + 0.5
    Kinv = np.linalg.inv(K.double().cpu().numpy())

    def lift(uv, depth):
        d = depth[0].cpu().numpy()
        x = np.clip(np.floor(uv[:, 0]).astype(int), 0, d.shape[1] - 1)
        y = np.clip(np.floor(uv[:, 1]).astype(int), 0, d.shape[0] - 1)
        z = d[y, x]
        return (np.c_[uv, np.ones(len(uv))] @ Kinv.T) * z[:, None], z > 0

    p0, ok0 = lift(uv0, depth0)
    p1, ok1 = lift(uv1, depth1)
    ok = ok0 & ok1
    as_t = lambda a: torch.tensor(a[ok], dtype=torch.float32)  # noqa: E731
    return as_t(p0), as_t(p1), as_t(uv1)


def ransac_rigid(p0, p1, iterations=ITERATIONS, threshold=INLIER_M, generator=None):
    """Rt (3, 4) with the most matches within `threshold` metres among `iterations`
    three-point fits, refitted on those inliers; the identity with fewer than 3 matches."""
    if len(p0) < 3:
        return torch.eye(3, 4)
    idx = torch.randint(len(p0), (iterations, 3), generator=generator)
    hyps = weighted_procrustes(p0[idx], p1[idx], torch.ones(iterations, 3))
    inliers = residuals(hyps[None], p0[None], p1[None])[0] < threshold  # (iterations, M)
    best = inliers[inliers.sum(1).argmax()]
    if best.sum() < 3:
        return hyps[inliers.sum(1).argmax()]
    return weighted_procrustes(p0[best], p1[best], torch.ones(int(best.sum())))
