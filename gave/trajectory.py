"""Camera trajectories: the TUM RGB-D format (timestamp tx ty tz qx qy qz qw, camera to
world), chaining relative poses, and the TUM RGB-D benchmark's errors (Sturm et al.,
IROS 2012): the absolute trajectory error (ATE: RMSE of the positions after the rigid
alignment of the estimate to the ground truth, Horn's closed form) and the relative pose
error (RPE: of the motion between poses `delta` apart). Poses are 4x4 float64 numpy."""

import os

import numpy as np
from scipy.spatial.transform import Rotation

from .data.io import DataError


def chain(relative, start=None):
    """Camera-to-world poses (N + 1, 4, 4) from N relative poses, each mapping frame k's
    points into frame k + 1's camera (what registration returns), from `start` (default:
    the identity, the first camera as the world)."""
    poses = [np.eye(4) if start is None else np.asarray(start, dtype=np.float64)]
    for rel in relative:
        poses.append(poses[-1] @ np.linalg.inv(rel))
    return np.stack(poses)


def write_tum(path, timestamps, poses):
    """The TUM trajectory file, written to a temporary file and renamed (never half a file)."""
    poses = np.asarray(poses, dtype=np.float64)
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for ts, pose, qk in zip(timestamps, poses, q):
            f.write(f"{ts:.6f} " + " ".join(f"{v:.9g}" for v in (*pose[:3, 3], *qk)) + "\n")
    os.replace(tmp, path)


def read_tum(path):
    """(timestamps (N,), camera-to-world poses (N, 4, 4)) of a TUM trajectory file."""
    try:
        rows = np.loadtxt(path, comments="#", ndmin=2, dtype=np.float64)
    except ValueError as e:
        raise DataError(f"{path}: not a TUM trajectory (timestamp tx ty tz qx qy qz qw a line): {e}") from None
    if rows.shape[1:] != (8,) or not np.isfinite(rows).all():
        raise DataError(f"{path}: expected 8 finite numbers a line (timestamp tx ty tz qx qy qz qw)")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:]).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], poses


def horn_alignment(model, data):
    """The rotation R (3, 3) and translation t (3,) minimising sum |R model_i + t - data_i|^2
    over positions (N, 3): Horn's closed form with unit quaternions (J. Opt. Soc. Am. A,
    1987): the quaternion is the eigenvector of the largest eigenvalue of the symmetric
    4x4 matrix built from the cross-covariance of the centred positions."""
    model, data = np.asarray(model, dtype=np.float64), np.asarray(data, dtype=np.float64)
    mc, dc = model.mean(0), data.mean(0)
    S = (model - mc).T @ (data - dc)
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = S
    N = np.array([[xx + yy + zz, yz - zy, zx - xz, xy - yx],
                  [yz - zy, xx - yy - zz, xy + yx, zx + xz],
                  [zx - xz, xy + yx, -xx + yy - zz, yz + zy],
                  [xy - yx, zx + xz, yz + zy, -xx - yy + zz]])
    w, v = np.linalg.eigh(N)
    q0, qx, qy, qz = v[:, np.argmax(w)]
    R = Rotation.from_quat([qx, qy, qz, q0]).as_matrix()
    return R, dc - R @ mc


def ate(estimate, truth):
    """The absolute trajectory error of camera-to-world poses (N, 4, 4): the estimate's
    positions aligned rigidly to the truth's (horn_alignment), then each one's distance.
    Returns {rmse, mean, median, max} in metres, the per-frame errors and the aligned
    positions (N, 3)."""
    est, gt = np.asarray(estimate)[:, :3, 3], np.asarray(truth)[:, :3, 3]
    R, t = horn_alignment(est, gt)
    aligned = est @ R.T + t
    err = np.linalg.norm(aligned - gt, axis=1)
    return {"rmse": float(np.sqrt(np.mean(err ** 2))), "mean": float(err.mean()), "median": float(np.median(err)),
            "max": float(err.max())}, err, aligned


def rpe(estimate, truth, delta=1):
    """The relative pose error of camera-to-world poses (N, 4, 4) over every pair (i, i +
    delta): E = inv(inv(Q_i) Q_j) inv(P_i) P_j (Q the truth, P the estimate), its
    translation's length (metres) and its rotation's angle (degrees). Returns
    {translation_rmse, _mean, _median, rotation_rmse, _mean, _median} and the per-pair
    (translation, rotation) errors."""
    P, Q = np.asarray(estimate, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    if len(P) <= delta:
        raise ValueError(f"rpe: {len(P)} poses have no pair {delta} apart")
    moved_gt = np.linalg.inv(Q[:-delta]) @ Q[delta:]
    moved_est = np.linalg.inv(P[:-delta]) @ P[delta:]
    E = np.linalg.inv(moved_gt) @ moved_est
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = np.degrees(Rotation.from_matrix(E[:, :3, :3]).magnitude())
    out = {}
    for name, err in (("translation", trans), ("rotation", rot)):
        out.update({f"{name}_rmse": float(np.sqrt(np.mean(err ** 2))), f"{name}_mean": float(err.mean()),
                    f"{name}_median": float(np.median(err))})
    return out, trans, rot


def plot(path, estimates, truth=None, title=""):
    """trajectory.png: each estimate ({label: poses (N, 4, 4)}) and the truth seen from
    above (the plane of the truth's, else the first estimate's, two main axes), each
    estimate aligned to the truth as the ATE aligns it; beside it, each one's position
    error per frame (with a truth)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = {}
    errors = {}
    for label, poses in estimates.items():
        if truth is not None:
            _, errors[label], paths[label] = ate(poses, truth)
        else:
            paths[label] = np.asarray(poses)[:, :3, 3]
    ref = np.asarray(truth)[:, :3, 3] if truth is not None else next(iter(paths.values()))
    centre = ref.mean(0)
    axes = np.linalg.svd(ref - centre)[2][:2]  # the two main directions of motion
    fig, panels = plt.subplots(1, 2 if truth is not None else 1, figsize=(11 if truth is not None else 5.5, 4.8),
                               squeeze=False)
    top = panels[0, 0]
    if truth is not None:
        xy = (ref - centre) @ axes.T
        top.plot(xy[:, 0], xy[:, 1], "k-", lw=2.5, alpha=0.5, label="ground truth")
    for label, pos in paths.items():
        xy = (pos - centre) @ axes.T
        top.plot(xy[:, 0], xy[:, 1], "-", lw=1.2, label=label)
    top.plot(*((ref[0] - centre) @ axes.T), "ko", ms=5)
    xy = (ref - centre) @ axes.T  # the view holds the reference path; a path far off leaves it
    span = max(np.ptp(xy, 0).max(), 0.05)
    top.set_xlim(xy[:, 0].min() - span / 2, xy[:, 0].max() + span / 2)
    top.set_ylim(xy[:, 1].min() - span / 2, xy[:, 1].max() + span / 2)
    top.set_aspect("equal", adjustable="box")
    top.set_xlabel("m (main axis of motion)")
    top.set_ylabel("m (second axis)")
    top.set_title("seen from above" + (" (aligned to the truth)" if truth is not None else ""))
    top.legend(fontsize=8)
    if truth is not None:
        ax = panels[0, 1]
        for label, err in errors.items():
            ax.plot(err * 100, lw=1.2, label=label)
        ax.set_yscale("log")  # a method that fails shows beside one within millimetres
        ax.set_xlabel("frame")
        ax.set_ylabel("position error after alignment (cm, log)")
        ax.set_title("error per frame (the ATE's terms)")
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    tmp = f"{path}.tmp-{os.getpid()}.png"
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    os.replace(tmp, path)
