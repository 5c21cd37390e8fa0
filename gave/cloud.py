"""Point clouds of registered RGB-D frames: each frame's points moved into the world by
its pose, fused and thinned to one point per voxel (Open3D's voxel_down_sample where
open3d imports, else the same average per voxel in numpy), written as a binary PLY that
any viewer opens (Open3D's writer, else a plain one)."""

import os

import numpy as np

from .geometry import pixel_grid


def frame_points(rgb, depth, K, pose):
    """World points (M, 3) float64 and colours (M, 3) uint8 of a frame's pixels with depth:
    rgb (H, W, 3) uint8, depth (H, W) metres (0 = none), K (3, 3) with pixel centres at
    +0.5 (gave.geometry's convention), pose camera-to-world (4, 4)."""
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    uv = pixel_grid(H, W).double().numpy()
    valid = (depth > 0).reshape(-1)
    rays = np.c_[uv, np.ones(len(uv))][valid] @ np.linalg.inv(K).T
    points = rays * depth.reshape(-1)[valid, None]
    pose = np.asarray(pose, dtype=np.float64)
    return points @ pose[:3, :3].T + pose[:3, 3], np.asarray(rgb).reshape(-1, 3)[valid]


def _open3d():
    try:
        import open3d
    except ImportError:
        return None
    return open3d


def voxel_down(points, colours, voxel, use_open3d=True):
    """One point per occupied voxel (edge `voxel` metres): the mean of its points and of
    their colours."""
    o3d = _open3d() if use_open3d else None
    if o3d is not None:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud.colors = o3d.utility.Vector3dVector(np.asarray(colours, dtype=np.float64) / 255)
        cloud = cloud.voxel_down_sample(voxel)
        return np.asarray(cloud.points), (np.asarray(cloud.colors) * 255).round().astype(np.uint8)
    keys = np.floor((points - (points.min(0) - voxel / 2)) / voxel).astype(np.int64)  # Open3D's grid
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    mean = lambda x: np.stack([np.bincount(inverse, x[:, k]) for k in range(3)], 1) / counts[:, None]  # noqa: E731
    return mean(points), mean(np.asarray(colours, dtype=np.float64)).round().astype(np.uint8)


class Fusion:
    """Adds frames one at a time (each thinned at once, so memory stays that of the
    voxels, not of every pixel), and thins the union at the end."""

    def __init__(self, voxel, use_open3d=True):
        self.voxel, self.use_open3d = voxel, use_open3d
        self.points, self.colours = [], []

    def add(self, rgb, depth, K, pose):
        p, c = frame_points(rgb, depth, K, pose)
        if len(p):
            p, c = voxel_down(p, c, self.voxel, self.use_open3d)
            self.points.append(p)
            self.colours.append(c)

    def result(self):
        if not self.points:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        return voxel_down(np.concatenate(self.points), np.concatenate(self.colours), self.voxel, self.use_open3d)


def write_ply(path, points, colours, use_open3d=True):
    """A binary little-endian PLY of float32 x y z and uint8 red green blue, written to a
    temporary file and renamed."""
    points = np.asarray(points, dtype=np.float64)
    colours = np.asarray(colours, dtype=np.uint8)
    tmp = f"{path}.tmp-{os.getpid()}.ply"
    o3d = _open3d() if use_open3d else None
    if o3d is not None:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud.colors = o3d.utility.Vector3dVector(colours / 255.0)
        if not o3d.io.write_point_cloud(tmp, cloud, write_ascii=False):
            raise OSError(f"Open3D could not write {tmp}")
    else:
        rows = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                            ("red", "u1"), ("green", "u1"), ("blue", "u1")])
        for k, name in enumerate("xyz"):
            rows[name] = points[:, k]
        for k, name in enumerate(("red", "green", "blue")):
            rows[name] = colours[:, k]
        header = ("ply\nformat binary_little_endian 1.0\n"
                  f"element vertex {len(points)}\n"
                  "property float x\nproperty float y\nproperty float z\n"
                  "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(rows.tobytes())
    os.replace(tmp, path)
