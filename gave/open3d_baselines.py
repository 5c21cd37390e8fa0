"""The classical baselines a user tries first, from Open3D (pip install .[baselines]):
RGB-D odometry (the hybrid photometric and geometric term) from the identity, FPFH
features with RANSAC global registration, and either refined by point-to-plane ICP
(icp_refine, the one ICP of gave, which gave.refinement applies to any method's pose).

Each takes one pair as the rest of gave holds it (rgb (3, H, W) in [-1, 1], depth (1, H, W)
in metres with 0 for holes, K (3, 3) with pixel centres at +0.5) and returns Rt (3, 4) that
maps view-0 points into view 1, in float64. Settings are Open3D's defaults and those of its
global registration tutorial, in metres."""

import numpy as np
import torch

from .geometry import backproject
from .refinement import REFINEMENTS, join, refine_pose, row, split

# FPFH + RANSAC (Open3D's global registration tutorial at a 5 cm voxel).
VOXEL = 0.05
RANSAC_ITERATIONS, RANSAC_CONFIDENCE = 100_000, 0.999
# ICP on the clouds thinned to ICP_VOXEL, pairs up to ICP_DISTANCE apart (as SIFT's inliers).
ICP_VOXEL = 0.01
ICP_DISTANCE = 0.05
# Each baseline as it is and refined (gave.refinement's names: o3d-fpfh+icp, "... + ICP").
_BASE_LABELS = {"o3d-odometry": "Open3D RGB-D odometry", "o3d-fpfh": "Open3D FPFH + RANSAC"}
LABELS = {join(b, r): row(label, r) for b, label in _BASE_LABELS.items() for r in REFINEMENTS}
NAMES = tuple(LABELS)


def available():
    """Whether open3d imports here (the baselines' rows are then on by default)."""
    try:
        require()
    except ImportError:
        return False
    return True


def require(needs="the Open3D baselines need"):
    """The open3d module, or an ImportError that says how to install it ("`needs` open3d: ...")."""
    try:
        import open3d
    except ImportError as e:
        raise ImportError(f"{needs} open3d: pip install 'bilateral-slice-gave[baselines]' "
                          "(open3d-cpu; on Debian also apt-get install libusb-1.0-0)"
                          + (f" ({e})" if "libusb" in str(e) else "")) from None
    return open3d


def _intrinsic(K, H, W):
    """Open3D's camera: pixel centres on integers, so the principal point moves by half a pixel."""
    K = np.asarray(K, dtype=np.float64)
    return require().camera.PinholeCameraIntrinsic(W, H, K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5)


def _rgbd(rgb, depth):
    o3d = require()
    colour = ((rgb.float().cpu().permute(1, 2, 0).numpy() + 1) * 127.5).clip(0, 255).round().astype(np.uint8)
    d = np.ascontiguousarray(depth[0].float().cpu().numpy())
    # Depth in metres as it is (scale 1); the odometry's own depth range applies.
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(colour)), o3d.geometry.Image(d), depth_scale=1.0,
        depth_trunc=float(np.inf), convert_rgb_to_intensity=True)


def rgbd_odometry(rgb0, depth0, rgb1, depth1, K):
    """Open3D's RGB-D odometry (hybrid term, default options) from the identity."""
    o3d = require()
    H, W = depth0.shape[1:]
    _, trans, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
        _rgbd(rgb0, depth0), _rgbd(rgb1, depth1), _intrinsic(K, H, W), np.eye(4),
        o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(), o3d.pipelines.odometry.OdometryOption())
    return np.asarray(trans)[:3]


def points(depth, K):
    """The points (N, 3) float64 of a depth map (1, H, W) where it has depth, with K (3, 3):
    the clouds that FPFH and ICP register."""
    p = backproject(depth[None].double().cpu(), torch.as_tensor(K).double().cpu()[None])[0]
    return p[depth.flatten().cpu() > 0].numpy()


def _cloud(points, voxel):
    """An Open3D cloud of points (N, 3), thinned to one point per voxel, with normals."""
    o3d = require()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    return cloud


def fpfh_ransac(p0, p1, seed=0):
    """FPFH features of each cloud, matched mutually, and RANSAC over 3-point fits."""
    o3d = require()
    reg = o3d.pipelines.registration
    clouds = [_cloud(p, VOXEL) for p in (p0, p1)]
    if min(len(c.points) for c in clouds) < 3:
        return np.eye(4)[:3]
    feats = [reg.compute_fpfh_feature(c, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * VOXEL, max_nn=100))
             for c in clouds]
    o3d.utility.random.seed(seed)  # RANSAC runs on several threads: a run may still differ on a pair or two
    distance = 1.5 * VOXEL
    result = reg.registration_ransac_based_on_feature_matching(
        clouds[0], clouds[1], feats[0], feats[1], True, distance,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance)],
        reg.RANSACConvergenceCriteria(RANSAC_ITERATIONS, RANSAC_CONFIDENCE))
    return np.asarray(result.transformation)[:3]


def icp_refine(p0, p1, Rt):
    """Point-to-plane ICP of view 0's points onto view 1's, from the pose Rt (3, 4). A
    refinement that ends with no pair of points within ICP_DISTANCE (Open3D's fitness 0)
    has slid off the surfaces, as point-to-plane can along the walls of a box-like room
    (then to kilometres away): the pose it started from is kept."""
    o3d = require()
    reg = o3d.pipelines.registration
    init = np.eye(4)
    init[:3] = Rt
    source, target = _cloud(p0, ICP_VOXEL), _cloud(p1, ICP_VOXEL)
    if min(len(source.points), len(target.points)) < 3:
        return np.asarray(Rt, dtype=np.float64)
    result = reg.registration_icp(source, target, ICP_DISTANCE, init, reg.TransformationEstimationPointToPlane())
    if result.fitness == 0:
        return np.asarray(Rt, dtype=np.float64)
    return np.asarray(result.transformation)[:3]


def register(name, rgb0, depth0, rgb1, depth1, K, seed=0):
    """Rt (3, 4) float64 of the baseline `name` (one of NAMES) for one pair."""
    if name not in NAMES:
        raise ValueError(f"unknown Open3D baseline {name!r}; choose from {NAMES}")
    method, refine = split(name)
    p0, p1 = points(depth0, K), points(depth1, K)
    if method == "o3d-odometry":
        Rt = rgbd_odometry(rgb0, depth0, rgb1, depth1, K.cpu())
    else:
        Rt = fpfh_ransac(p0, p1, seed)
    return refine_pose(refine, p0, p1, Rt)
