"""gave.trajectory and gave.cloud: ATE and RPE equal a direct transcription of the TUM RGB-D
benchmark's definitions (its evaluate_ate.py and evaluate_rpe.py, alignment included), the
TUM trajectory file round-trips and reads as the benchmark's format, and a fused cloud's
PLY opens in Open3D with the points expected."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gave import cloud, trajectory
from gave.data.readers import _read_tum_list


def _poses(n, seed):
    """A smooth random camera path (camera-to-world, 4x4)."""
    rng = np.random.default_rng(seed)
    rot = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.05, (n, 3)), 0)).as_matrix()
    pos = np.cumsum(rng.normal(0, 0.05, (n, 3)), 0)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3], P[:, :3, 3] = rot, pos
    return P


def _estimate(truth, seed):
    """The truth seen in another world frame (a rigid transform) with noise per pose."""
    rng = np.random.default_rng(seed)
    world = np.eye(4)
    world[:3, :3] = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    world[:3, 3] = [2.0, -1.0, 0.5]
    noise = np.tile(np.eye(4), (len(truth), 1, 1))
    noise[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.02, (len(truth), 3))).as_matrix()
    noise[:, :3, 3] = rng.normal(0, 0.01, (len(truth), 3))
    return world @ truth @ noise


# --- the TUM benchmark's definitions, transcribed (positions as 3xN columns, as there)

def tum_align(model, data):
    """evaluate_ate.py's align(model, data): Horn's alignment by the SVD of the correlation
    of the zero-centred positions, a reflection undone."""
    model_zc = model - model.mean(1, keepdims=True)
    data_zc = data - data.mean(1, keepdims=True)
    W = np.zeros((3, 3))
    for column in range(model.shape[1]):
        W += np.outer(model_zc[:, column], data_zc[:, column])
    U, d, Vh = np.linalg.svd(W.transpose())
    S = np.identity(3)
    if np.linalg.det(U) * np.linalg.det(Vh) < 0:
        S[2, 2] = -1
    rot = U @ S @ Vh
    trans = data.mean(1, keepdims=True) - rot @ model.mean(1, keepdims=True)
    aligned = rot @ model + trans
    trans_error = np.sqrt(np.sum((aligned - data) ** 2, 0))
    return rot, trans, trans_error


def tum_rpe(traj_gt, traj_est, delta):
    """evaluate_rpe.py's evaluate_trajectory for a delta in frames: each pair (i, i + delta),
    error44 = ominus(ominus(est_j, est_i), ominus(gt_j, gt_i)), ominus(a, b) = inv(b) a."""
    ominus = lambda a, b: np.linalg.inv(b) @ a  # noqa: E731
    trans, rot = [], []
    for i in range(len(traj_gt) - delta):
        j = i + delta
        error44 = ominus(ominus(traj_est[j], traj_est[i]), ominus(traj_gt[j], traj_gt[i]))
        trans.append(np.linalg.norm(error44[:3, 3]))
        rot.append(np.arccos(min(1, max(-1, (np.trace(error44[:3, :3]) - 1) / 2))))
    return np.array(trans), np.degrees(np.array(rot))


def test_ate_is_the_tum_benchmarks_after_horns_alignment():
    truth = _poses(40, 0)
    est = _estimate(truth, 1)
    got, per_frame, aligned = trajectory.ate(est, truth)
    rot, trans, err = tum_align(est[:, :3, 3].T, truth[:, :3, 3].T)
    np.testing.assert_allclose(per_frame, err, rtol=0, atol=1e-10)
    np.testing.assert_allclose(aligned, (rot @ est[:, :3, 3].T + trans).T, rtol=0, atol=1e-10)
    assert got["rmse"] == pytest.approx(np.sqrt(np.dot(err, err) / len(err)), abs=1e-12)
    assert got["mean"] == pytest.approx(np.mean(err), abs=1e-12)
    assert got["median"] == pytest.approx(np.median(err), abs=1e-12)
    assert 0.003 < got["rmse"] < 0.03  # the noise, not the world transform (2 m, 80 degrees)
    R, t = trajectory.horn_alignment(est[:, :3, 3], truth[:, :3, 3])
    np.testing.assert_allclose(R, rot, atol=1e-10)


def test_ate_of_a_rigidly_moved_truth_is_zero():
    truth = _poses(10, 2)
    world = np.eye(4)
    world[:3, :3] = Rotation.from_rotvec([0, 0, 3.0]).as_matrix()  # near a half turn
    assert trajectory.ate(world @ truth, truth)[0]["rmse"] < 1e-9


@pytest.mark.parametrize("delta", [1, 3])
def test_rpe_is_the_tum_benchmarks(delta):
    truth = _poses(30, 3)
    est = _estimate(truth, 4)
    got, trans, rot = trajectory.rpe(est, truth, delta)
    want_t, want_r = tum_rpe(truth, est, delta)
    np.testing.assert_allclose(trans, want_t, rtol=0, atol=1e-10)
    np.testing.assert_allclose(rot, want_r, rtol=0, atol=1e-5)  # arccos's precision near 0
    assert got["translation_rmse"] == pytest.approx(np.sqrt(np.mean(want_t ** 2)), abs=1e-10)
    assert got["rotation_rmse"] == pytest.approx(np.sqrt(np.mean(want_r ** 2)), abs=1e-5)
    assert got["rotation_median"] == pytest.approx(np.median(want_r), abs=1e-5)


def test_chained_relative_poses_give_back_the_trajectory():
    truth = _poses(6, 5)
    truth = np.linalg.inv(truth[0]) @ truth
    relative = [np.linalg.inv(truth[k + 1]) @ truth[k] for k in range(5)]  # frame k's points into k + 1
    np.testing.assert_allclose(trajectory.chain(relative), truth, atol=1e-12)


def test_tum_file_round_trips_in_the_benchmarks_format(tmp_path):
    poses = _poses(12, 6)
    stamps = 1305031102.175304 + 0.0333 * np.arange(12)  # TUM's seconds since 1970
    path = str(tmp_path / "trajectory.txt")
    trajectory.write_tum(path, stamps, poses)
    got_t, got_p = trajectory.read_tum(path)
    np.testing.assert_allclose(got_t, stamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(got_p, poses, rtol=0, atol=1e-7)
    rows = _read_tum_list(path, 8, numeric=8, quaternion=4)  # the reader of TUM's groundtruth.txt
    assert len(rows) == 12 and float(rows[3][0]) == pytest.approx(stamps[3], abs=1e-6)


def _plane(n=12, z=1.0, f=10.0):
    """A fronto-parallel plane: pixels 0.1 m apart at z = 1 m (f = 10 px), every 5th a hole."""
    depth = np.full((n, n), z, np.float32)
    depth.flat[::5] = 0
    rgb = np.arange(n * n * 3, dtype=np.uint8).reshape(n, n, 3)
    return rgb, depth, np.array([[f, 0, n / 2], [0, f, n / 2], [0, 0, 1]])


@pytest.mark.parametrize("use_open3d", [True, False], ids=["open3d", "plain"])
def test_fused_cloud_ply_opens_in_open3d_with_one_point_per_voxel(tmp_path, use_open3d):
    o3d = pytest.importorskip("open3d")
    rgb, depth, K = _plane()
    fusion = cloud.Fusion(0.01, use_open3d=use_open3d)
    shift = np.eye(4)
    shift[0, 3] = 1.0  # a second frame 1 m to the side: 10 pixels of overlap each row
    for pose in (np.eye(4), np.eye(4), shift):  # the same view twice: its points fall in the same voxels
        fusion.add(rgb, depth, K, pose)
    points, colours = fusion.result()
    one = {tuple(np.round(p, 6)) for p in cloud.frame_points(rgb, depth, K, np.eye(4))[0]}
    both = one | {tuple(np.round(p, 6)) for p in cloud.frame_points(rgb, depth, K, shift)[0]}
    assert len(points) == len(both) < 2 * len(one)
    path = str(tmp_path / "cloud.ply")
    cloud.write_ply(path, points, colours, use_open3d=use_open3d)
    read = o3d.io.read_point_cloud(path)
    assert len(read.points) == len(both) and read.has_colors()
    np.testing.assert_allclose(np.asarray(read.points), points, atol=1e-6)
    np.testing.assert_allclose(np.asarray(read.colors) * 255, colours, atol=0.51)
