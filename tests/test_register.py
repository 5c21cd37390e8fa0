"""gave.register: a pair's pose equals gave.evaluate's for the same pair, model and seed;
every method runs on a real pair; the pose maps frame 0's points into frame 1 (a synthetic
pair with a known motion); the shipped checkpoint is the committed GAVE; a sequence run
writes its trajectory, metrics, picture and cloud; each expected error of the command
line is one line with its exit status (2 options, 1 data), no traceback."""

import json
import math
import os

import numpy as np
import pytest
import torch
from PIL import Image

from gave import evaluate, register, trajectory
from gave.checkpoint import load_model
from gave.clone import COMMITTED_GAVE_128, SHARED_DATA
from gave.config import DataConfig
from gave.data import build_dataset, synthetic
from gave.data.io import read_color, read_depth
from gave.metrics import rotation_error, translation_error

pytest.importorskip("cv2", reason="the SIFT method needs opencv-python-headless")


def _needs(method):
    if method.startswith("o3d") or method == "gave+icp":
        pytest.importorskip("open3d", reason=f"{method} needs open3d")


def _scene(name):
    root = os.path.join(SHARED_DATA, name)
    if not os.path.isdir(root):
        pytest.skip(f"the shared {name} frames are not at {root}")
    return root


def _errors(pose, Rt):
    R, Rg = torch.tensor(pose[None, :3, :3]), torch.as_tensor(np.asarray(Rt)[None, :3, :3], dtype=torch.float64)
    t, tg = torch.tensor(pose[None, :3, 3]), torch.as_tensor(np.asarray(Rt)[None, :3, 3], dtype=torch.float64)
    return rotation_error(R, Rg).item(), translation_error(t, tg).item()


def _files(frame):
    return read_color(frame.color), read_depth(frame.depth, 1.0).astype(np.uint16)


def test_the_shipped_checkpoint_is_the_committed_128px_gave():
    with open(register.default_checkpoint(), "rb") as a, open(COMMITTED_GAVE_128, "rb") as b:
        assert a.read() == b.read()


@pytest.mark.parametrize("scene, spacing", [("7scenes-redkitchen", 20), ("realsense-tabletop", 10)])
def test_pair_pose_equals_gave_evaluates_for_the_same_pair(scene, spacing):
    """The files as the user has them (uint8 colour, uint16 millimetres) through
    register_pair, and the same pair through gave.data and gave.evaluate's ModelMethod:
    the same bits of the pose."""
    root = _scene(scene)
    dataset = build_dataset(DataConfig(dataset="3dmatch", root=root, frames="0.7:1", spacing=spacing))
    item = dataset[0]
    method = evaluate.ModelMethod(load_model(COMMITTED_GAVE_128), "boost", seed=0)
    batch = {k: v[None] for k, v in item.items() if torch.is_tensor(v)}
    Rt_eval = method(batch, 0)[0][0].double().numpy()
    f0, f1 = dataset.pairs[0]
    (rgb0, d0), (rgb1, d1) = _files(f0), _files(f1)
    pose, result = register.register_pair(rgb0, d0, rgb1, d1, f0.K, method="gave", depth_scale=1000, seed=0)
    assert pose.dtype == np.float64 and pose.shape == (4, 4)
    np.testing.assert_array_equal(pose[:3], Rt_eval)
    np.testing.assert_array_equal(pose[3], [0, 0, 0, 1])
    assert result.method == "gave" and 0 < result.inliers <= result.matches and 0 < result.fitness <= 1
    rot, trans = _errors(pose, item["Rt"])
    assert rot < 5 and trans < 5, (rot, trans)  # and it is a good pose


@pytest.fixture(scope="module")
def realsense_pair():
    root = _scene("realsense-tabletop")
    frames = build_dataset(DataConfig(dataset="3dmatch", root=root, spacing=10)).pairs[0]
    return [*_files(frames[0]), *_files(frames[1])], frames[0].K, np.linalg.inv(frames[1].pose) @ frames[0].pose


@pytest.mark.parametrize("method", register.METHODS)
def test_each_method_runs_on_a_real_pair(method, realsense_pair):
    """The RealSense frames 15 and 25 (8 degrees, 5 cm apart): every method returns a rigid
    pose; those but Open3D's odometry from the identity (it diverges on this pair) land
    within 3 degrees and 3 cm."""
    _needs(method)
    images, K, rel = realsense_pair
    pose, result = register.register_pair(*images, K, method=method)
    R = pose[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(R) > 0 and result.method == method and 0 <= result.fitness <= 1 and result.seconds > 0
    assert (result.inliers is None) == (method.startswith("o3d"))
    if method != "o3d-odometry":
        rot, trans = _errors(pose, rel)
        assert rot < 3 and trans < 3, (rot, trans)


def _synthetic_pair(size=128, degrees=6.0, step=(0.08, -0.03, 0.05)):
    """A synthetic room (gave.data.synthetic) ray-cast from two poses: uint8 colour, exact
    float depth, K and the true motion inv(P1) P0."""
    scene = synthetic.Scene(np.random.default_rng(3))
    W, D, _ = scene.room
    K = synthetic.intrinsics(size)
    p0 = synthetic.look_at(np.array([W * 0.25, D * 0.25, 1.5]), np.array([W * 0.75, D * 0.7, 0.8]))
    p1 = p0.copy()
    p1[:3, :3] = p0[:3, :3] @ synthetic.axis_angle(np.array([0.3, 1.0, 0.2]), math.radians(degrees))
    p1[:3, 3] = p0[:3, 3] + np.array(step)
    images = []
    for pose in (p0, p1):
        colour, depth, _ = synthetic.ray_cast(scene, pose, K, size)
        images.append((colour.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
        images.append(np.where(np.isfinite(depth.numpy()), depth.numpy(), 0).astype(np.float32))
    return images, K, np.linalg.inv(p1) @ p0


@pytest.fixture(scope="module")
def synthetic_pair():
    return _synthetic_pair()


def test_the_pose_maps_frame_0_into_frame_1(synthetic_pair):
    """A known motion of 6 degrees and 10 cm: GAVE's pose is within 1 degree and 2 cm of
    it (its inverse would be 12 degrees off)."""
    images, K, rel = synthetic_pair
    pose, _ = register.register_pair(*images, K, method="gave")
    rot, trans = _errors(pose, rel)
    assert rot < 1 and trans < 2, (rot, trans)
    assert _errors(np.linalg.inv(pose), rel)[0] > 10


# --- sequences, through the command line

def _write_frames(folder, images, K, poses):
    """A 3DMatch-layout folder of frames (colour PNG, 16-bit millimetre depth, pose)."""
    os.makedirs(folder, exist_ok=True)
    np.savetxt(os.path.join(folder, "camera-intrinsics.txt"), K)
    for k, ((rgb, depth), pose) in enumerate(zip(images, poses)):
        stem = os.path.join(folder, f"frame-{k:06d}")
        Image.fromarray(rgb).save(stem + ".color.png")
        Image.fromarray(np.round(np.asarray(depth) * 1000).astype(np.uint16)).save(stem + ".depth.png")
        if pose is not None:
            np.savetxt(stem + ".pose.txt", pose)


def test_sequence_writes_trajectory_metrics_picture_and_cloud(tmp_path, synthetic_pair):
    """Three frames of a synthetic room (0 -> 1 -> 0 again), GAVE, GAVE + ICP (refining
    GAVE's poses of the same run) and SIFT side by side: the TUM trajectory holds the
    chained poses, metrics.json the ATE and RPE of each method (equal to gave.trajectory's
    on those poses), cloud.ply opens in Open3D."""
    o3d = pytest.importorskip("open3d")
    images, K, rel = synthetic_pair
    frames = [(images[0], images[1]), (images[2], images[3]), (images[0], images[1])]
    truth = [np.eye(4), np.linalg.inv(rel), np.eye(4)]
    _write_frames(str(tmp_path / "seq"), frames, K, truth)
    out = str(tmp_path / "run")
    info = register.run(["sequence", str(tmp_path / "seq"), "--methods", "sift,gave+icp,gave", "--out", out,
                         "--quiet"])
    with open(os.path.join(out, "metrics.json"), encoding="utf-8") as f:
        saved = json.load(f)
    assert saved["frames"] == 3 and saved["ground_truth"] and list(saved["methods"]) == ["sift", "gave+icp", "gave"]
    for method in ("gave", "gave+icp", "sift"):
        stamps, poses = trajectory.read_tum(os.path.join(out, method, "trajectory.txt"))
        np.testing.assert_array_equal(stamps, [0, 1, 2])
        m = saved["methods"][method]
        assert m["ate"]["rmse"] == pytest.approx(trajectory.ate(poses, np.stack(truth))[0]["rmse"], abs=1e-6)
        assert m["rpe"]["rotation_rmse"] == pytest.approx(trajectory.rpe(poses, np.stack(truth))[0]["rotation_rmse"],
                                                          abs=1e-3)
        assert m["pairs"] == 2 and m["pairs_per_s"] > 0
        cloud = o3d.io.read_point_cloud(os.path.join(out, method, "cloud.ply"))
        assert 100 < len(cloud.points) < 3 * 128 * 128
    assert saved["methods"]["gave"]["ate"]["rmse"] < 0.02
    assert info["methods"]["gave"]["rpe"]["rotation_rmse"] < 1
    assert Image.open(os.path.join(out, "trajectory.png")).size[0] > 400


def test_a_sequence_without_poses_has_a_trajectory_and_no_errors(tmp_path):
    images, K, rel = _synthetic_pair(size=32)
    _write_frames(str(tmp_path / "seq"), [(images[0], images[1]), (images[2], images[3])], K, [None, None])
    out = str(tmp_path / "run")
    info = register.run(["sequence", str(tmp_path / "seq"), "--method", "sift", "--size", "32", "--out", out,
                         "--quiet"])
    assert not info["ground_truth"] and "ate" not in info["methods"]["sift"]
    assert len(trajectory.read_tum(os.path.join(out, "trajectory.txt"))[1]) == 2
    assert os.path.isfile(os.path.join(out, "trajectory.png")) and os.path.isfile(os.path.join(out, "cloud.ply"))


# --- the command line's expected errors

@pytest.fixture
def frames(tmp_path):
    """Two small frames on disk (64x48, a textured plane at 1 m) and their intrinsics."""
    rng = np.random.default_rng(0)
    paths = []
    for k in range(2):
        rgb = str(tmp_path / f"rgb{k}.png")
        depth = str(tmp_path / f"depth{k}.png")
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(rgb)
        Image.fromarray(np.full((48, 64), 1000, np.uint16)).save(depth)
        paths += [rgb, depth]
    return paths, "60,60,32,24"


def _fails(capsys, argv, status, *words):
    with pytest.raises(SystemExit) as e:
        register.main(argv)
    err = capsys.readouterr().err
    assert e.value.code == status, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("python -m gave.register") and "error:" in last, err
    for w in words:
        assert w in last, last
    return last


def test_frames_of_different_sizes(capsys, frames, tmp_path):
    paths, K = frames
    Image.fromarray(np.full((40, 64), 1000, np.uint16)).save(paths[3])
    _fails(capsys, ["pair", *paths, "--intrinsics", K, "--method", "sift"], 1, "different sizes", paths[3])


def test_a_missing_file(capsys, frames):
    paths, K = frames
    os.remove(paths[2])
    _fails(capsys, ["pair", *paths, "--intrinsics", K, "--method", "sift"], 1, "missing file", paths[2])


def test_an_unreadable_file(capsys, frames):
    paths, K = frames
    with open(paths[1], "wb") as f:
        f.write(b"not a png")
    _fails(capsys, ["pair", *paths, "--intrinsics", K, "--method", "sift"], 1, "unreadable", paths[1])


def test_a_depth_image_without_valid_pixels(capsys, frames):
    paths, K = frames
    Image.fromarray(np.zeros((48, 64), np.uint16)).save(paths[1])
    _fails(capsys, ["pair", *paths, "--intrinsics", K, "--method", "sift"], 1, "no valid depth", paths[1])


@pytest.mark.parametrize("intrinsics", ["60,60,80,24", "60,60,32,-3"])
def test_intrinsics_outside_the_image(capsys, frames, intrinsics):
    paths, _ = frames
    _fails(capsys, ["pair", *paths, "--intrinsics", intrinsics, "--method", "sift"], 2, "--intrinsics",
           "outside the 64x48 image")


def test_malformed_intrinsics(capsys, frames):
    paths, _ = frames
    _fails(capsys, ["pair", *paths, "--intrinsics", "60,60,32", "--method", "sift"], 2, "--intrinsics", "fx,fy,cx,cy")


@pytest.mark.parametrize("scale, words", [("1", ["1000 m", "depth scale 1 "]), ("100000", ["0.01 m", "100000"])])
def test_a_depth_scale_beyond_20_m_or_inside_5_cm(capsys, frames, scale, words):
    paths, K = frames
    _fails(capsys, ["pair", *paths, "--intrinsics", K, "--method", "sift", "--depth-scale", scale], 2,
           "--depth-scale", *words)


def test_an_unknown_method(capsys, frames):
    paths, K = frames
    _fails(capsys, ["pair", *paths, "--intrinsics", K, "--method", "orb"], 2, "--method", "orb")
    _fails(capsys, ["sequence", ".", "--methods", "sift,orb", "--out", "x"], 2, "--methods", "orb")


def test_a_sequence_with_fewer_than_two_frames(capsys, tmp_path):
    images, K, _ = _synthetic_pair(size=32)
    _write_frames(str(tmp_path / "seq"), [(images[0], images[1])], K, [np.eye(4)])
    out = str(tmp_path / "run")
    _fails(capsys, ["sequence", str(tmp_path / "seq"), "--method", "sift", "--out", out], 1, "at least two")
    assert not os.path.exists(out)  # no run folder left behind


def test_an_existing_out_is_not_overwritten(capsys, frames, tmp_path):
    paths, K = frames
    out = tmp_path / "pose.json"
    out.write_text("mine")
    _fails(capsys, ["pair", *paths, "--intrinsics", K, "--method", "sift", "--out", str(out)], 1, "--out",
           "--overwrite")
    assert out.read_text() == "mine"
    run = tmp_path / "run"
    run.mkdir()
    (run / "notes.txt").write_text("mine")
    _fails(capsys, ["sequence", str(tmp_path), "--method", "sift", "--out", str(run)], 1, "--out", "exists")
    assert (run / "notes.txt").read_text() == "mine"


def test_register_benchmark_times_each_method_frame_to_frame(seven_scenes):
    from bench import register as bench_register

    result = bench_register.run(["sift"], seven_scenes, torch.device("cpu"), warmup=1, repeat=2, progress=lambda m: None)
    r = result["sift"]
    assert r["pairs"] == 2 and r["median_s"] > 0 and r["pairs_per_s"] == pytest.approx(1 / r["median_s"])
    assert 0 < r["median_cpu_s"]
    assert "| sift |" in bench_register.markdown(result)
