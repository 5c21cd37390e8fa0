"""gave.data: the on-disk readers on fixtures written in each format's exact layout, the
pair geometry (crop, scale, relative pose), the synthetic dataset, the real 7-Scenes
sequence when present, and clear errors for bad data."""

import math
import os

import numpy as np
import pytest
import torch
from PIL import Image

from gave.config import DataConfig
from gave.data import (DataError, FramePairs, InMemory, SyntheticPairs, build_dataset, loader_workers, scannet,
                       threedmatch, tum)
from gave.data.pairs import resize_crop
from gave.data.readers import quaternion_matrix
from gave.geometry import backproject, project, transform
from gave.metrics import rotation_error
from tests.conftest import NO_CUDA

K_FIX = np.array([[60.0, 0, 40.0], [0, 60.0, 30.0], [0, 0, 1]])


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * Kx + (1 - math.cos(t)) * Kx @ Kx


def _pose(k):
    P = np.eye(4)
    P[:3, :3] = _rot([0.2, 1, 0.1], 3 * k)
    P[:3, 3] = [0.05 * k, -0.02 * k, 0.01 * k]
    return P


def _write_rgbd(color_path, depth_path, k, size=(80, 60), color_size=None, scale=1000):
    W, H = size
    rng = np.random.default_rng(k)
    cw, ch = color_size or size
    Image.fromarray(rng.integers(0, 255, (ch, cw, 3), dtype=np.uint8)).save(color_path)
    depth = (rng.uniform(0.8, 3.0, (H, W)) * scale).astype(np.uint16)
    depth[:5, :5] = 0
    Image.fromarray(depth).save(depth_path)


def _write_threedmatch(root, n=6, scene="kitchen", ext="png"):
    seq = root / scene / "seq-01"
    seq.mkdir(parents=True)
    np.savetxt(root / scene / "camera-intrinsics.txt", K_FIX)
    for k in range(n):
        stem = seq / f"frame-{k:06d}"
        _write_rgbd(f"{stem}.color.{ext}", f"{stem}.depth.png", k)
        np.savetxt(f"{stem}.pose.txt", _pose(k))
    return seq


def _write_scannet(root, scenes=("scene0000_00", "scene0001_00"), n=5, inf_frame=2):
    for s in scenes:
        d = root / "scans" / s
        for sub in ("color", "depth", "pose", "intrinsic"):
            (d / sub).mkdir(parents=True)
        K4 = np.eye(4)
        K4[:3, :3] = K_FIX * np.array([[2], [2], [1]])  # colour intrinsics at 2x the depth size
        np.savetxt(d / "intrinsic" / "intrinsic_color.txt", K4)
        for k in range(n):
            _write_rgbd(d / "color" / f"{k}.jpg", d / "depth" / f"{k}.png", k, color_size=(160, 120))
            pose = np.full((4, 4), np.inf) if k == inf_frame else _pose(k)
            np.savetxt(d / "pose" / f"{k}.txt", pose)
    (root / "scannetv2_train.txt").write_text(scenes[0] + "\n")
    (root / "scannetv2_val.txt").write_text(scenes[1] + "\n")


def _check_relative_pose(item, P0, P1):
    expected = (np.linalg.inv(P1) @ P0)[:3]
    np.testing.assert_allclose(item["Rt"].numpy(), expected, atol=1e-6)


def test_threedmatch_pairs_and_relative_pose(tmp_path):
    _write_threedmatch(tmp_path, n=6)
    seqs = threedmatch(tmp_path)
    assert len(seqs) == 1 and [f.number for f in seqs[0]] == list(range(6))
    ds = FramePairs(seqs, spacing=2, size=32)
    assert len(ds) == 4
    item = ds[1]
    _check_relative_pose(item, _pose(1), _pose(3))
    assert item["rgb0"].shape == (3, 32, 32) and item["depth0"].shape == (1, 32, 32)
    assert -1 <= item["rgb0"].min() and item["rgb0"].max() <= 1
    # 60 px of height -> 32: scale 32/60 (width 80 -> 43, cropped by 5 px on the left)
    s = 32 / 60
    np.testing.assert_allclose(item["K"].numpy(), [[60 * 43 / 80, 0, 40 * 43 / 80 - 5], [0, 60 * s, 30 * s], [0, 0, 1]],
                               rtol=1e-5)


def test_threedmatch_jpg_colour_and_a_sequence_folder_as_root(tmp_path):
    seq = _write_threedmatch(tmp_path, n=3, ext="jpg")
    np.savetxt(seq / "camera-intrinsics.txt", K_FIX)
    assert len(threedmatch(seq)[0]) == 3


def test_scannet_split_skips_inf_poses_and_resizes_colour(tmp_path):
    _write_scannet(tmp_path)
    train = scannet(tmp_path, "train")
    assert len(train) == 1 and [f.number for f in train[0]] == [0, 1, 3, 4]  # frame 2: inf pose
    valid = scannet(tmp_path, "valid")
    assert os.path.basename(os.path.dirname(os.path.dirname(valid[0][0].color))) == "scene0001_00"
    ds = FramePairs(train, spacing=1, size=32)
    assert len(ds) == 2  # (0, 1) and (3, 4): frame 2 is gone
    item = ds[0]
    _check_relative_pose(item, _pose(0), _pose(1))
    # Colour K (at 160x120) scaled to the depth's 80x60, then to the crop: as for 3DMatch above.
    np.testing.assert_allclose(item["K"][1, 1].item(), 60 * 32 / 60, rtol=1e-5)
    assert len(scannet(tmp_path, "all")) == 2


def test_resize_crop_keeps_projection_consistent():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    depth = rng.uniform(1, 2, (60, 80)).astype(np.float32)
    _, _, K2 = resize_crop(rgb, depth, K_FIX, 32)
    X = np.array([0.3, -0.2, 1.7])
    u = K_FIX @ X
    u = u[:2] / u[2]
    u2 = K2 @ X
    u2 = u2[:2] / u2[2]
    np.testing.assert_allclose(u2, [u[0] * 43 / 80 - 5, u[1] * 32 / 60], rtol=1e-9)


def _write_tum(root, n=8):
    root.mkdir(parents=True)
    (root / "rgb").mkdir()
    (root / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# ground truth"]
    for k in range(n):
        t = 100.0 + 0.1 * k
        _write_rgbd(root / "rgb" / f"{t:.6f}.png", root / "depth" / f"{t + 0.005:.6f}.png", k, scale=5000)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
    for k in range(n + 1):  # ground truth at 10 Hz, rotating about z at 10 degrees/s
        t = 100.0 + 0.1 * k
        half = math.radians(1.0 * k) / 2
        gt_lines.append(f"{t:.4f} {0.1 * k:.6f} 0 0 0 0 {math.sin(half):.9f} {math.cos(half):.9f}")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")


def test_tum_association_interpolation_and_depth_scale(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    _write_tum(root)
    frames = tum(root)[0]
    assert len(frames) == 8 and frames[0].depth_scale == 5000
    assert frames[0].K[0, 0] == pytest.approx(517.3)  # freiburg1's published calibration
    # depth at t = 100.005: 5% of the way from the first ground-truth sample to the second
    np.testing.assert_allclose(frames[0].pose[:3, 3], [0.005, 0, 0], atol=1e-9)
    np.testing.assert_allclose(frames[0].pose[:3, :3], quaternion_matrix(
        np.array([0, 0, math.sin(math.radians(0.05) / 2), math.cos(math.radians(0.05) / 2)])), atol=1e-9)
    K = np.array([[500.0, 0, 40], [0, 500, 30], [0, 0, 1]])
    ds = FramePairs(tum(root, K), spacing=2, size=32)
    item = ds[0]
    d = np.asarray(Image.open(frames[0].depth)).astype(np.float64) / 5000
    assert item["depth0"].max().item() == pytest.approx(d.max(), rel=1e-5) or item["depth0"].max().item() <= d.max()


def test_tum_without_known_camera_asks_for_its_intrinsics(tmp_path):
    root = tmp_path / "my_sequence"
    _write_tum(root)
    with pytest.raises(DataError, match="pass its intrinsics, --intrinsics fx,fy,cx,cy"):
        tum(root)
    ds = build_dataset(DataConfig(dataset="tum", root=str(root), spacing=2, size=32, intrinsics="500,500,40,30"))
    assert ds.pairs[0][0].K[0, 0] == 500


@pytest.mark.parametrize("list_file, line, bad", [("groundtruth.txt", 2, "0.1 nan 0 0 0 0 0 1"),
                                                  ("groundtruth.txt", 3, "100.1 0.1 inf 0 0 0 0 1"),
                                                  ("groundtruth.txt", 2, "100.0 zero 0 0 0 0 0 1"),
                                                  ("rgb.txt", 3, "one rgb/x.png")])
def test_tum_lists_with_bad_numbers_name_the_file_and_line(tmp_path, list_file, line, bad):
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    _write_tum(root)
    lines = (root / list_file).read_text().splitlines()
    lines[line - 1] = bad
    (root / list_file).write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=rf"{list_file}, line {line}, column \d+: expected a finite number"):
        tum(root)


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_non_finite_intrinsics_name_the_file_and_line(tmp_path, value):
    _write_threedmatch(tmp_path, n=2)
    path = tmp_path / "kitchen" / "camera-intrinsics.txt"
    path.write_text(f"60 0 40\n0 {value} 30\n0 0 1\n")
    with pytest.raises(DataError, match=r"camera-intrinsics.txt, line 2: intrinsics must be finite"):
        threedmatch(tmp_path)


def test_missing_intrinsics_name_where_they_were_looked_for(tmp_path):
    _write_threedmatch(tmp_path, n=2)
    os.remove(tmp_path / "kitchen" / "camera-intrinsics.txt")
    scene = tmp_path / "kitchen"
    with pytest.raises(DataError, match=rf"missing {scene / 'camera-intrinsics.txt'}"):
        threedmatch(scene)  # a scene folder given as the root
    with pytest.raises(DataError, match=rf"missing {scene / 'camera-intrinsics.txt'}"):
        threedmatch(tmp_path)  # a folder of scenes
    with pytest.raises(DataError, match=rf"missing {scene / 'seq-01' / 'camera-intrinsics.txt'}: .* holds frames"):
        threedmatch(scene / "seq-01")  # one sequence folder


def test_missing_file_is_named(tmp_path):
    seq = _write_threedmatch(tmp_path, n=3)
    os.remove(seq / "frame-000001.depth.png")
    with pytest.raises(DataError, match="frame-000001.depth.png"):
        threedmatch(tmp_path)


def test_unreadable_image_is_named(tmp_path):
    seq = _write_threedmatch(tmp_path, n=3)
    (seq / "frame-000000.color.png").write_bytes(b"not a png")
    ds = FramePairs(threedmatch(tmp_path), spacing=1, size=32)
    with pytest.raises(DataError, match="frame-000000.color.png"):
        ds[0]


def test_depth_colour_size_mismatch_is_an_error(tmp_path):
    seq = _write_threedmatch(tmp_path, n=2)
    _write_rgbd(seq / "frame-000000.color.png", seq / "frame-000000.depth.png", 0, color_size=(100, 60))
    ds = FramePairs(threedmatch(tmp_path), spacing=1, size=32)
    with pytest.raises(DataError, match="same size"):
        ds[0]


def test_non_rigid_pose_is_named(tmp_path):
    seq = _write_threedmatch(tmp_path, n=2)
    bad = _pose(1)
    bad[:3, :3] *= 1.5
    np.savetxt(seq / "frame-000001.pose.txt", bad)
    with pytest.raises(DataError, match="frame-000001.pose.txt.*rigid"):
        threedmatch(tmp_path)


def test_empty_scene_is_an_error(tmp_path):
    (tmp_path / "empty" / "seq-01").mkdir(parents=True)
    np.savetxt(tmp_path / "empty" / "camera-intrinsics.txt", K_FIX)
    with pytest.raises(DataError, match="no frame"):
        threedmatch(tmp_path)
    _write_scannet(tmp_path / "sn", n=1, inf_frame=0)
    with pytest.raises(DataError, match="no frames with a valid pose"):
        scannet(tmp_path / "sn", "train")


def test_synthetic_is_deterministic_and_held_out_scenes_differ():
    a, b = SyntheticPairs(2, 2, 32, seed=3), SyntheticPairs(2, 2, 32, seed=3)
    for k in ("rgb0", "depth0", "rgb1", "depth1", "Rt"):
        assert torch.equal(a[1][k], b[1][k])
    test = SyntheticPairs(2, 2, 32, seed=3, split="test")
    assert not torch.equal(a[0]["rgb0"], test[0]["rgb0"])
    assert not torch.equal(a[0]["rgb0"], SyntheticPairs(2, 2, 32, seed=4)[0]["rgb0"])


@pytest.mark.parametrize("workers", [0, 2])
def test_in_memory_copy_holds_the_same_pairs(workers):
    data = SyntheticPairs(scenes=2, pairs_per_scene=2, size=32, seed=3)
    cached = InMemory(data, workers=workers, progress=False)
    assert len(cached) == len(data)
    for i in range(len(data)):
        a, b = data[i], cached[i]
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]) if torch.is_tensor(a[k]) else a[k] == b[k]


def test_pairs_made_on_a_gpu_or_held_in_memory_load_without_worker_processes(monkeypatch):
    import gave.train

    class OnGPU(torch.utils.data.Dataset):  # stands for SyntheticPairs(device="cuda"): touches no device
        device = torch.device("cuda")

        def __len__(self):
            return 4

        def __getitem__(self, i):
            return {"x": torch.tensor(i)}

    cpu = SyntheticPairs(1, 4, 16)
    assert [loader_workers(d, 3) for d in (cpu, OnGPU(), InMemory(OnGPU(), workers=3, progress=False))] == [3, 0, 0]
    made = []
    real = gave.train.DataLoader
    monkeypatch.setattr(gave.train, "DataLoader", lambda *a, **kw: made.append(kw["num_workers"]) or real(*a, **kw))
    from gave.config import TrainConfig

    next(gave.train.batches(OnGPU(), TrainConfig(batch_size=2, workers=3), 1, 0, 0))
    assert made == [0]


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason=NO_CUDA)
def test_synthetic_pairs_ray_cast_on_cuda_agree_with_the_cpu():
    """The same scenes, cameras and noise (NumPy's, on the CPU); the casting's rounding may
    move a pixel across a hole threshold or a millimetre step of the depth."""
    cpu, gpu = SyntheticPairs(2, 2, 48, seed=3), SyntheticPairs(2, 2, 48, seed=3, device="cuda")
    for i in range(len(cpu)):
        a, b = cpu[i], gpu[i]
        assert all(b[k].device.type == "cuda" for k in b if torch.is_tensor(b[k]))
        assert torch.equal(a["K"], b["K"].cpu()) and torch.equal(a["Rt"], b["Rt"].cpu())
        for view in "01":
            torch.testing.assert_close(b["rgb" + view].cpu(), a["rgb" + view], rtol=0, atol=1e-4)
            da, db = a["depth" + view], b["depth" + view].cpu()
            both = (da > 0) & (db > 0)
            assert ((da > 0) != (db > 0)).float().mean() < 0.005
            assert (da[both] - db[both]).abs().max() <= 1e-3 + 1e-6


def test_synthetic_motion_holes_and_geometry():
    ds = SyntheticPairs(4, 2, 64, seed=0)
    for i in range(len(ds)):
        item = ds[i]
        Rt = item["Rt"].double()
        angle = rotation_error(Rt[None, :, :3], torch.eye(3, dtype=torch.float64)[None]).item()
        assert 5 - 1e-3 <= angle <= 15 + 1e-3
        # |t| of Rt mixes the camera step with the rotation; the camera centre moves 10-30 cm.
        centre_step = (-Rt[:, :3].T @ Rt[:, 3]).norm().item()
        assert 0.10 - 1e-4 <= centre_step <= 0.30 + 1e-4
        valid = (item["depth0"] > 0).float().mean().item()
        assert 0.5 < valid < 1.0  # sensor-like holes, mostly measured
        # View-0 points moved by Rt land on view 1 where view 1 measures the same depth.
        K = item["K"][None]
        p0 = backproject(item["depth0"][None], K)[0][item["depth0"].flatten() > 0]
        moved = transform(item["Rt"][None], p0[None])[0]
        uv, z = project(moved[None], K)
        uv, z = uv[0], z[0]
        x, y = uv[:, 0].floor().long(), uv[:, 1].floor().long()
        inside = (x >= 0) & (x < 64) & (y >= 0) & (y < 64) & (z > 0)
        d1 = item["depth1"][0][y[inside], x[inside]]
        ok = d1 > 0
        close = ((d1[ok] - z[inside][ok]).abs() < 0.05 * z[inside][ok]).float().mean().item()
        assert close > 0.8, f"pair {i}: only {close:.0%} of reprojected points agree with view 1's depth"


def test_build_dataset_errors():
    with pytest.raises(ValueError, match="dataset must be one of"):
        build_dataset(DataConfig(dataset="kitti"))
    with pytest.raises(ValueError, match="needs a root"):
        build_dataset(DataConfig(dataset="3dmatch"))
    with pytest.raises(ValueError, match="frame range"):
        build_dataset(DataConfig(dataset="3dmatch", root="x", frames="0.7"))


def test_7scenes_sequence_reads_in_the_3dmatch_layout(seven_scenes):
    seqs = threedmatch(seven_scenes)
    assert len(seqs) == 1 and len(seqs[0]) == 250
    ds = FramePairs(seqs, spacing=20, size=64)
    assert len(ds) == 245  # every frame but the last five has a partner 20 frames on
    angles = []
    for i in range(0, len(ds), 35):
        item = ds[i]
        f0, f1 = ds.pairs[i]
        _check_relative_pose(item, f0.pose, f1.pose)
        angles.append(rotation_error(item["Rt"][None, :, :3], torch.eye(3)[None]).item())
    assert 2 < np.mean(angles) < 15  # the README: about 7 degrees between frames 20 apart
    train, held_out = (build_dataset(DataConfig(dataset="3dmatch", root=seven_scenes, frames=f, size=64))
                       for f in ("0:0.7", "0.7:1"))
    assert {p[0].number for p in train.pairs}.isdisjoint(p[0].number for p in held_out.pairs)
