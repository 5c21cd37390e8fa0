"""--refine (gave.refinement): one ICP refinement of any method's pose, in gave.evaluate,
gave.compare, gave.register and the demo. Refine none leaves every result as it was; icp
takes a perturbed pose of a synthetic pair with a known motion to within a degree and 2 cm;
the "+icp" method names are the same mechanism as the option; a bad --refine, and icp
without Open3D, are one line without a traceback."""

import json
import math
import sys

import numpy as np
import pytest
import torch

from gave import compare, evaluate, open3d_baselines, refinement, register
from gave.data import SyntheticPairs, synthetic
from gave.metrics import rotation_error, translation_error

from .test_user_inputs import _in_process, _one_line_error

CPU = torch.device("cpu")


def _needs_open3d():
    pytest.importorskip("open3d", reason="ICP refinement needs open3d (pip install -e '.[baselines]')")


def _errors(Rt, truth):
    Rt, truth = (torch.tensor(np.array(x, dtype=np.float64)[:3])[None] for x in (Rt, truth))
    return rotation_error(Rt[:, :, :3], truth[:, :, :3]).item(), translation_error(Rt[:, :, 3], truth[:, :, 3]).item()


# --- a synthetic pair ICP can hold on to: a bumpy surface 0.8-1 m below the camera (the
# synthetic rooms are boxes metres away, along whose walls point-to-plane ICP slides)

def _height(x, y):
    return 0.06 * np.sin(7 * x + 1) * np.cos(5 * y) + 0.04 * np.cos(11 * y - 3 * x) + 0.03 * np.sin(13 * x * y)


def _looking_down(centre, yaw_deg, tilt_deg=0.0):
    """A camera-to-world pose looking down the world's -z from `centre`."""
    pose = np.eye(4)
    pose[:3, :3] = (synthetic.axis_angle(np.array([0.0, 0.0, 1.0]), math.radians(yaw_deg)) @ np.diag([1.0, -1, -1])
                    @ synthetic.axis_angle(np.array([1.0, 0.3, 0.0]), math.radians(tilt_deg)))
    pose[:3, 3] = centre
    return pose


def _depth(pose, K, size):
    """The surface's depth map (size x size, float32 metres) seen from pose: each pixel's ray
    bisected to where it meets the surface."""
    v, u = np.mgrid[0:size, 0:size] + 0.5
    rays = (np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T) @ pose[:3, :3].T  # camera z = 1: t is depth
    lo, hi = np.full(u.shape, 0.2), np.full(u.shape, 3.0)
    for _ in range(50):
        t = (lo + hi) / 2
        p = pose[:3, 3] + t[..., None] * rays
        above = p[..., 2] > _height(p[..., 0], p[..., 1])
        lo, hi = np.where(above, t, lo), np.where(above, hi, t)
    return ((lo + hi) / 2).astype(np.float32)


@pytest.fixture(scope="module")
def bumpy_pair():
    """An evaluation item (gave.data's keys) of the surface from two poses 7 degrees and
    8 cm apart, 64x64, colour blank."""
    size = 64
    K = synthetic.intrinsics(size)
    P0, P1 = _looking_down([0.0, 0.0, 0.9], 0.0), _looking_down([0.06, -0.04, 0.93], 6.0, 4.0)
    rel = np.linalg.inv(P1) @ P0
    item = {"K": torch.tensor(K, dtype=torch.float32), "Rt": torch.tensor(rel[:3], dtype=torch.float32)}
    for v, P in enumerate((P0, P1)):
        item[f"rgb{v}"] = torch.zeros(3, size, size)
        item[f"depth{v}"] = torch.tensor(_depth(P, K, size))[None]
    return item


def _perturbed(Rt, degrees=3.0, step=(0.03, 0.0, -0.02)):
    """Rt (3, 4) moved by a rotation of `degrees` and a translation `step` (m): 3 degrees
    and 3.6 cm by default."""
    off = np.eye(4)
    off[:3, :3] = synthetic.axis_angle(np.array([0.2, -0.5, 1.0]), math.radians(degrees))
    off[:3, 3] = step
    Rt4 = np.eye(4)
    Rt4[:3] = np.asarray(Rt, dtype=np.float64)
    return (off @ Rt4)[:3]


def test_icp_refines_a_perturbed_pose_of_a_synthetic_pair(bumpy_pair):
    _needs_open3d()
    p0, p1 = (open3d_baselines.points(bumpy_pair[f"depth{v}"], bumpy_pair["K"]) for v in (0, 1))
    truth = bumpy_pair["Rt"].double().numpy()
    start = _perturbed(truth)
    before, after = _errors(start, truth), _errors(refinement.refine_pose("icp", p0, p1, start), truth)
    assert before[0] > 2.9 and before[1] > 3, before
    assert after[0] < min(1, before[0]) and after[1] < min(2, before[1]), (before, after)
    np.testing.assert_array_equal(refinement.refine_pose("none", p0, p1, start), start)


def test_evaluate_reports_each_method_and_its_refined_row(bumpy_pair):
    """A method whose poses are the truth perturbed, and its Refined row: run once a batch
    for both rows, the refined row under 1 degree and 2 cm, its record saying so."""
    _needs_open3d()
    calls = []

    def perturbed(b, batch_index):
        calls.append(batch_index)
        return torch.stack([torch.tensor(_perturbed(Rt.double().numpy())) for Rt in b["Rt"]]), None

    methods = evaluate.with_refined({"perturbed": perturbed}, "icp")
    assert list(methods) == ["perturbed", "perturbed + ICP"]
    rows = evaluate.evaluate(methods, [bumpy_pair, bumpy_pair], CPU, batch_size=2, progress=False)
    assert calls == [0]
    raw, refined = rows["perturbed"], rows["perturbed + ICP"]
    assert raw["rotation_mean"] > 2.9 and refined["rotation_mean"] < 1 and refined["translation_mean"] < 2, rows
    assert refined["refine"] == "icp" and "refine" not in raw


def _eval_argv(out):
    return ["--baselines", "identity,oracle", "--size", "32", "--scenes", "1", "--pairs-per-scene", "2", "--device",
            "cpu", "--out", str(out)]


def test_refine_none_changes_nothing_and_icp_only_adds_rows(tmp_path):
    """evaluate's files with --refine none are those without it, byte for byte; with icp
    every row is as it was, each followed by its "+ ICP" row."""
    plain = evaluate.run(_eval_argv(tmp_path / "plain"))
    none = evaluate.run(_eval_argv(tmp_path / "none") + ["--refine", "none"])
    assert none == plain
    for name in ("results.md", "results.json", "results.csv"):
        assert (tmp_path / "plain" / name).read_bytes() == (tmp_path / "none" / name).read_bytes()
    _needs_open3d()
    icp = evaluate.run(_eval_argv(tmp_path / "icp") + ["--refine", "icp"])
    assert list(icp) == ["identity", "identity + ICP", "oracle", "oracle + ICP"]
    for name in plain:
        assert icp[name] == plain[name]
        assert icp[f"{name} + ICP"]["refine"] == "icp" and icp[f"{name} + ICP"]["pairs"] == 2
    assert "| identity + ICP |" in (tmp_path / "icp" / "results.md").read_text(encoding="utf-8")


def test_the_open3d_icp_baselines_are_their_baselines_refined():
    """o3d-odometry+icp is o3d-odometry's method Refined, run once a batch for both rows,
    and its poses are those open3d_baselines.register gives each pair (as before --refine);
    --refine icp adds no second row of that refinement."""
    _needs_open3d()
    methods = evaluate.methods_for({}, ["o3d-odometry", "o3d-odometry+icp", "identity"], CPU, seed=2, refine="icp")
    assert list(methods) == ["o3d-odometry", "o3d-odometry+icp", "identity", "identity + ICP"]
    refined = methods["o3d-odometry+icp"]
    assert isinstance(refined, evaluate.Refined) and refined.method is methods["o3d-odometry"]
    ds = SyntheticPairs(1, 2, 32, seed=4, split="test")
    batch = next(iter(torch.utils.data.DataLoader(ds, 2)))
    poses = refined(batch, 0)[0]
    for k in range(2):
        item = ds[k]
        direct = open3d_baselines.register("o3d-odometry+icp", item["rgb0"], item["depth0"], item["rgb1"],
                                           item["depth1"], item["K"], seed=2 + k)
        np.testing.assert_allclose(poses[k].numpy(), direct, rtol=0, atol=1e-12)


def test_a_refined_row_named_as_another_row_is_refused_before_any_model_loads():
    """A checkpoint's row named as identity's refined row: a ConfigError naming both rows,
    raised before the (missing) checkpoint is read."""
    _needs_open3d()
    from gave.config import ConfigError

    with pytest.raises(ConfigError, match=r"--refine icp: the row 'identity' refined is the row 'identity \+ ICP', "
                                          r"a name another row has"):
        evaluate.methods_for({"identity + ICP": "/no/such/checkpoint.pt"}, ["identity"], CPU, refine="icp")


# --- compare and the demo

def test_compare_refines_every_method_and_baseline_once(tmp_path, capsys):
    """--refine icp: the "+ ICP" row of each trained model and of each baseline; the Open3D
    odometry's is its "+icp" baseline's row, not a second one. (Two methods of one seed:
    one training set, two trainings.)"""
    _needs_open3d()
    out = tmp_path / "out"
    table, _ = compare.run(["--datasets", "synthetic", "--methods", "gave,urr-rgb", "--seeds", "3", "--steps", "1",
                            "--batch-size", "2", "--size", "32", "--limit", "2", "--device", "cpu", "--quiet",
                            "--runs", str(tmp_path / "runs"), "--out", str(out), "--refine", "icp",
                            "--baselines", "identity,o3d-odometry,o3d-odometry+icp"])
    assert list(table["synthetic"]) == ["GAVE", "GAVE + ICP", "UR&R (RGB)", "UR&R (RGB) + ICP", "identity",
                                        "identity + ICP", "Open3D RGB-D odometry", "Open3D RGB-D odometry + ICP"]
    assert table["synthetic"]["GAVE + ICP"]["seeds"] == 1
    err = capsys.readouterr().err
    assert "[compare] 2/2: synthetic / urr-rgb / seed 3" in err and "3/2" not in err  # trainings counted, not rows
    runs = json.loads((out / "runs.json").read_text())
    refined = [r for r in runs if r["method"] == "GAVE + ICP"]
    assert len(refined) == 1 and refined[0]["seed"] == 3 and refined[0]["refine"] == "icp"
    assert refined[0]["refines"] == "GAVE" and refined[0]["metrics"]["refine"] == "icp"
    saved = json.loads((out / "comparison.json").read_text())
    assert saved["args"]["refine"] == "icp" and len(saved["per_pair"]["synthetic"]["GAVE + ICP"]["rotation"]) == 2
    assert "(--refine icp)" in (out / "comparison.md").read_text(encoding="utf-8")


_DEMO = ["--steps", "1", "--batch-size", "1", "--size", "16", "--scenes", "1", "--eval-scenes", "1", "--pretrained",
         "", "--device", "cpu"]


def test_the_demo_has_a_gave_icp_row(tmp_path, capsys):
    _needs_open3d()
    done = _in_process(capsys, "gave.demo", *_DEMO, "--out", str(tmp_path / "demo"))
    assert done.returncode == 0, done.stderr[-2000:]
    rows = json.loads((tmp_path / "demo" / "eval" / "results.json").read_text())
    assert list(rows)[:3] == ["GAVE", "GAVE + ICP", "identity"] and rows["GAVE + ICP"]["refine"] == "icp"
    assert "| GAVE + ICP |" in done.stdout


# --- the registration API: refine= and the "+icp" names, one mechanism

@pytest.fixture(scope="module")
def room_pair():
    from .test_register import _synthetic_pair

    return _synthetic_pair(size=64)


def test_register_refine_icp_is_the_icp_names(room_pair):
    """gave with refine icp is gave+icp (the same pose), gave+icp with it too (one ICP);
    sift with it is sift+icp, sift's pose refined on the pair's points."""
    _needs_open3d()
    pytest.importorskip("cv2", reason="the SIFT method needs opencv-python-headless")
    images, K, _ = room_pair
    made = {(m, r): register.Registrar(m, size=64, refine=r)
            for m, r in (("gave", "icp"), ("gave+icp", "none"), ("gave+icp", "icp"), ("sift", "none"),
                         ("sift", "icp"))}
    assert {k: (g.method, g.base, g.refine) for k, g in made.items()} == {
        ("gave", "icp"): ("gave+icp", "gave", "icp"), ("gave+icp", "none"): ("gave+icp", "gave", "icp"),
        ("gave+icp", "icp"): ("gave+icp", "gave", "icp"), ("sift", "none"): ("sift", "sift", "none"),
        ("sift", "icp"): ("sift+icp", "sift", "icp")}
    poses = {k: g.register(*images, K) for k, g in made.items()}
    for k in (("gave", "icp"), ("gave+icp", "icp")):
        np.testing.assert_allclose(poses[k][0], poses[("gave+icp", "none")][0], rtol=0, atol=1e-12)
    views = [register.prepare_frame(images[2 * v], images[2 * v + 1], K, 1000.0, 64) for v in (0, 1)]
    p0, p1 = (open3d_baselines.points(view[1], view[2]) for view in views)
    expected = refinement.refine_pose("icp", p0, p1, poses[("sift", "none")][0][:3])
    pose, result = poses[("sift", "icp")]
    np.testing.assert_allclose(pose[:3], expected, rtol=0, atol=1e-12)
    assert result.method == "sift+icp" and result.matches == poses[("sift", "none")][1].matches
    pose, result = register.register_pair(*images, K, method="sift", size=64, refine="icp")
    assert result.method == "sift+icp"
    with pytest.raises(ValueError, match="refine: expected one of none, icp, got 'fpfh'"):
        register.Registrar("sift", refine="fpfh")


def test_a_sequence_refined(tmp_path):
    _needs_open3d()
    pytest.importorskip("cv2", reason="the SIFT method needs opencv-python-headless")
    from .test_register import _synthetic_pair, _write_frames

    images, K, rel = _synthetic_pair(size=32)
    _write_frames(str(tmp_path / "seq"), [(images[0], images[1]), (images[2], images[3])], K,
                  [np.eye(4), np.linalg.inv(rel)])
    info = register.run(["sequence", str(tmp_path / "seq"), "--method", "sift", "--refine", "icp", "--size", "32",
                         "--out", str(tmp_path / "run"), "--quiet"])
    assert list(info["methods"]) == ["sift+icp"] and info["methods"]["sift+icp"]["pairs"] == 1
    assert "| sift+icp |" in (tmp_path / "run" / "metrics.md").read_text(encoding="utf-8")


# --- the command lines' errors: one line, no traceback

def _frames_on_disk(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(0)
    paths = []
    for k in range(2):
        paths += [str(tmp_path / f"rgb{k}.png"), str(tmp_path / f"depth{k}.png")]
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(paths[-2])
        Image.fromarray(np.full((48, 64), 1000, np.uint16)).save(paths[-1])
    return paths + ["--intrinsics", "60,60,32,24"]


@pytest.mark.parametrize("module", ["gave.evaluate", "gave.compare", "gave.register"])
def test_an_unknown_refinement_is_a_usage_error(tmp_path, capsys, module):
    args = ["pair", *_frames_on_disk(tmp_path), "--method", "sift"] if module == "gave.register" else []
    done = _in_process(capsys, module, *args, "--refine", "fpfh")
    _one_line_error(done, "--refine", "invalid choice: 'fpfh'", status=2)


def test_two_methods_that_refine_into_one_are_a_usage_error(capsys):
    done = _in_process(capsys, "gave.register", "sequence", ".", "--methods", "gave,sift,gave+icp", "--refine", "icp",
                       "--out", "/proc/never-made")
    _one_line_error(done, "--refine icp: --methods: gave and gave+icp refined by icp are one method, gave+icp",
                    status=2)


@pytest.fixture
def no_open3d(monkeypatch):
    """open3d made unimportable, as where it is not installed."""
    monkeypatch.setitem(sys.modules, "open3d", None)


NEEDS = "refine icp: point-to-plane ICP needs open3d: pip install 'bilateral-slice-gave[baselines]'"


def test_icp_without_open3d_is_named_not_skipped(no_open3d, tmp_path):
    with pytest.raises(refinement.Unavailable, match=NEEDS.replace("[", r"\[").replace("]", r"\]")) as e:
        refinement.require("icp")
    assert isinstance(e.value, ImportError)
    refinement.require("none")
    with pytest.raises(refinement.Unavailable):
        refinement.refine_pose("icp", np.zeros((3, 3)), np.zeros((3, 3)), np.eye(3, 4))
    with pytest.raises(refinement.Unavailable, match="refine icp"):
        register.Registrar("sift", refine="icp")
    with pytest.raises(ImportError, match="method gave\\+icp: .*or choose a method without Open3D"):
        register.Registrar("gave+icp")
    with pytest.raises(refinement.Unavailable):
        evaluate.with_refined({"identity": evaluate.fixed_pose_method("identity")}, "icp")
    with pytest.raises(refinement.Unavailable):
        evaluate.methods_for({}, ["identity"], CPU, refine="icp")


@pytest.mark.parametrize("module, args, prefix", [
    ("gave.evaluate", ["--baselines", "identity", "--size", "16"], "--"),
    ("gave.compare", ["--datasets", "synthetic", "--size", "16", "--runs", "/proc/never-made"], "argument --"),
    ("gave.register", ["pair", "FRAMES", "--method", "sift"], "--"),
    ("gave.register", ["sequence", ".", "--method", "sift"], "--"),
])
def test_icp_without_open3d_is_one_line_naming_the_option(no_open3d, tmp_path, capsys, module, args, prefix):
    """Before any work: the --out that cannot be written is not reached."""
    if "FRAMES" in args:
        args = [args[0], *_frames_on_disk(tmp_path), *args[2:]]
    done = _in_process(capsys, module, *args, "--device", "cpu", "--refine", "icp", "--out", "/proc/never-made")
    _one_line_error(done, prefix + NEEDS, status=2)
    assert "[compare] 1/" not in done.stderr


def test_the_demo_without_open3d_says_it_has_no_icp_row(no_open3d, tmp_path, capsys):
    pytest.importorskip("cv2", reason="the demo's SIFT row needs opencv-python-headless")
    done = _in_process(capsys, "gave.demo", *_DEMO, "--out", str(tmp_path / "demo"))
    assert done.returncode == 0, done.stderr[-2000:]
    assert "[demo] no Open3D rows (nor GAVE + ICP): the Open3D baselines need open3d" in done.stderr
    rows = json.loads((tmp_path / "demo" / "eval" / "results.json").read_text())
    assert list(rows) == ["GAVE", "identity", "sift"]
