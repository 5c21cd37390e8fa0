"""The Open3D baselines (RGB-D odometry, FPFH + RANSAC, each refined by ICP) on real pairs
of the shared 7-Scenes frames, and their rows in gave.evaluate and gave.compare."""

import json
import os

import numpy as np
import pytest
import torch

from gave import compare, evaluate, open3d_baselines
from gave.config import DataConfig
from gave.data import build_dataset
from gave.metrics import rotation_error, translation_error

pytest.importorskip("open3d", reason="the Open3D baselines need open3d (pip install -e '.[baselines]', "
                                     "on Debian also apt-get install libusb-1.0-0)")


def _errors(Rt, Rt_gt):
    Rt = torch.tensor(np.array(Rt), dtype=torch.float64)[None]
    Rt_gt = Rt_gt.double()[None]
    return rotation_error(Rt[:, :, :3], Rt_gt[:, :, :3]).item(), translation_error(Rt[:, :, 3], Rt_gt[:, :, 3]).item()


def _real_pair(root):
    return build_dataset(DataConfig(dataset="3dmatch", root=root, frames="0.7:1"))[0]


@pytest.mark.parametrize("name", ["o3d-odometry", "o3d-odometry+icp", "o3d-fpfh+icp"])
def test_odometry_and_refined_registration_are_accurate_on_a_real_pair(name, seven_scenes):
    """A held-out pair 20 frames apart at 128x128 (the identity is 7 degrees, 10 cm off):
    RGB-D odometry and either registration refined by ICP land within a degree or two
    and a few centimetres, and return a rotation."""
    item = _real_pair(seven_scenes)
    Rt = open3d_baselines.register(name, item["rgb0"], item["depth0"], item["rgb1"], item["depth1"], item["K"])
    assert Rt.shape == (3, 4) and Rt.dtype == np.float64
    R = torch.tensor(Rt[:, :3])
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-6, rtol=0)
    assert torch.det(R) > 0
    rot, trans = _errors(Rt, item["Rt"])
    assert rot < 1.5 and trans < 3, (rot, trans)


def test_fpfh_ransac_is_a_coarse_global_registration_that_icp_refines(seven_scenes):
    """FPFH + RANSAC at its 5 cm voxel: far better than the identity in rotation, a coarse
    start in translation, which ICP then refines."""
    item = _real_pair(seven_scenes)
    pair = (item["rgb0"], item["depth0"], item["rgb1"], item["depth1"], item["K"])
    coarse = _errors(open3d_baselines.register("o3d-fpfh", *pair), item["Rt"])
    refined = _errors(open3d_baselines.register("o3d-fpfh+icp", *pair), item["Rt"])
    identity = _errors(torch.eye(3, 4), item["Rt"])
    assert coarse[0] < identity[0] / 1.5 and coarse[1] < 20, (coarse, identity)
    assert refined[0] < coarse[0] and refined[1] < coarse[1], (refined, coarse)


def test_an_icp_that_slides_off_the_surfaces_keeps_its_starting_pose():
    """A synthetic room at 64x64 from FPFH + RANSAC's pose: Open3D's point-to-plane ICP
    slides along the walls until no point pair is left (kilometres away); the refinement
    returns the pose it started from instead."""
    from gave.data import SyntheticPairs
    from gave.geometry import backproject

    o3d = open3d_baselines.require()
    reg = o3d.pipelines.registration
    item = SyntheticPairs(12, 4, 64, 0, "test")[3]
    p0, p1 = (backproject(item[f"depth{k}"][None].double(), item["K"][None].double())[0]
              [item[f"depth{k}"].flatten() > 0].numpy() for k in (0, 1))
    start = open3d_baselines.fpfh_ransac(p0, p1)
    init = np.eye(4)
    init[:3] = start
    raw = reg.registration_icp(open3d_baselines._cloud(p0, open3d_baselines.ICP_VOXEL),
                               open3d_baselines._cloud(p1, open3d_baselines.ICP_VOXEL), open3d_baselines.ICP_DISTANCE,
                               init, reg.TransformationEstimationPointToPlane())
    if raw.fitness > 0:
        pytest.skip("this Open3D's ICP does not slide off on this pair")
    assert np.abs(np.asarray(raw.transformation)[:3, 3]).max() > 100  # metres
    np.testing.assert_array_equal(open3d_baselines.icp_refine(p0, p1, start), start)


def test_odometry_and_icp_are_repeatable(seven_scenes):
    """Open3D's odometry and ICP repeat to the last bits but for its parallel sums (1e-16),
    far below the tables' digits. (Its RANSAC runs on several threads and, seeded alike,
    has differed between two runs of the demo on one of 48 pairs: not tested here.)"""
    item = build_dataset(DataConfig(dataset="3dmatch", root=seven_scenes, frames="0.7:1"))[1]
    pair = (item["rgb0"], item["depth0"], item["rgb1"], item["depth1"], item["K"])
    for name in ("o3d-odometry", "o3d-odometry+icp"):
        first, again = (open3d_baselines.register(name, *pair, seed=3) for _ in range(2))
        np.testing.assert_allclose(first, again, rtol=0, atol=1e-12)


def test_the_full_resolution_pairs_are_the_frames_own(tmp_path, seven_scenes):
    data = DataConfig(dataset="3dmatch", root=seven_scenes, frames="0.7:1")
    item = build_dataset(data, full_resolution=True)[0]
    full = item["full"]
    assert full["rgb0"].shape == (3, 480, 640) and full["depth0"].shape == (1, 480, 640)
    intrinsics = np.loadtxt(os.path.join(seven_scenes, "camera-intrinsics.txt"))
    np.testing.assert_allclose(full["K"].numpy(), intrinsics, rtol=1e-6)  # the recording's own camera
    assert item["K"][0, 0] < full["K"][0, 0] / 3
    rows = evaluate.run(["--dataset", "3dmatch", "--root", seven_scenes, "--frames", "0.7:1", "--limit", "2",
                         "--baselines", "o3d-odometry", "--open3d-resolution", "full", "--out", str(tmp_path)])
    assert list(rows) == ["o3d-odometry (full resolution)"]
    assert rows["o3d-odometry (full resolution)"]["pairs"] == 2


def test_evaluate_writes_a_row_per_baseline(tmp_path, seven_scenes):
    names = ",".join(open3d_baselines.NAMES)
    rows = evaluate.run(["--dataset", "3dmatch", "--root", seven_scenes, "--frames", "0.7:1", "--limit", "3",
                         "--baselines", f"identity,{names}", "--out", str(tmp_path)])
    assert list(rows) == ["identity", *open3d_baselines.NAMES]
    table = (tmp_path / "results.md").read_text()
    for name in open3d_baselines.NAMES:
        assert f"| {name} |" in table
        assert rows[name]["rotation_mean"] < rows["identity"]["rotation_mean"]


def test_full_resolution_of_synthetic_pairs_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        evaluate.run(["--baselines", "o3d-fpfh", "--open3d-resolution", "full"])
    assert e.value.code == 2
    assert "evaluation size only" in capsys.readouterr().err


def test_compare_has_the_open3d_rows(tmp_path):
    compare.run(["--datasets", "synthetic", "--methods", "gave", "--seeds", "0", "--steps", "2", "--batch-size", "2",
                 "--size", "32", "--limit", "2", "--quiet", "--runs", str(tmp_path / "runs"),
                 "--out", str(tmp_path / "out")])
    table = json.loads((tmp_path / "out" / "comparison.json").read_text())["table"]["synthetic"]
    assert set(open3d_baselines.LABELS.values()) <= set(table)
    assert (tmp_path / "out" / "error_cdfs.png").is_file()
