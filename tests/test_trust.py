"""What a user can get wrong, and what the system then does: one process owns a run folder,
output folders are checked before the work, checkpoints are named and read with errors
that name the file, every numeric option works at its minimum, bad values are usage errors,
data files with wrong contents are refused naming file and line, and the command lines
report expected errors in one line without a traceback."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from gave.checkpoint import LAST, CheckpointError, SaveError, load_model, save_atomic
from gave.config import ConfigError, DataConfig, TrainConfig, read_file
from gave.data import DataError, threedmatch, tum
from gave.run_folder import LOCK, OWNER, RunFolderBusy, owned
from gave.train import train

from .test_data import _write_threedmatch, _write_tum

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = DataConfig(dataset="synthetic", size=16, scenes=1, pairs_per_scene=2)
TINY = dict(data=DATA, batch_size=2, device="cpu", log_every=1, checkpoint_every=1)


def _cli(module, *args, cwd=None):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=600,
                          cwd=cwd or ROOT, env=dict(os.environ, PYTHONPATH=ROOT))


def _one_line_error(done, *words):
    """Exit status non-zero, no traceback, one error line naming the words."""
    assert done.returncode != 0, done.stdout
    assert "Traceback" not in done.stderr, done.stderr[-2000:]
    errors = [line for line in done.stderr.splitlines() if "error" in line]
    assert len(errors) == 1, done.stderr[-2000:]
    for w in words:
        assert w in errors[0], errors[0]


# --- run folders

def test_a_second_run_into_a_busy_folder_is_refused_naming_the_owner(tmp_path):
    out = str(tmp_path / "run")
    with owned(out):
        assert os.path.exists(os.path.join(out, LOCK)) and f"pid {os.getpid()}" in open(os.path.join(out, OWNER)).read()
        with owned(out):  # reentrant within the process that holds it
            pass
        script = ("import sys; from gave.run_folder import owned\n"
                  f"with owned({out!r}): pass\n")
        other = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                               cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT))
        assert other.returncode != 0 and "RunFolderBusy" in other.stderr
        assert f"{out} is in use by another run (pid {os.getpid()}" in other.stderr
    assert not os.path.exists(out)  # the lock made the folder; nothing else was written: gone again


def test_two_trainings_into_one_folder_at_once_one_is_refused_and_the_other_intact(tmp_path):
    out = str(tmp_path / "run")
    with owned(out):  # as a first run holds it while it trains
        done = _cli("gave.train", "--dataset", "synthetic", "--size", "16", "--scenes", "1", "--pairs-per-scene", "2",
                    "--batch-size", "2", "--steps", "1", "--device", "cpu", "--out", out)
        _one_line_error(done, "is in use by another run")
        assert not os.path.exists(os.path.join(out, LAST)) and not os.path.exists(os.path.join(out, "log.csv"))
    train(TrainConfig(**TINY, steps=1, out=out), progress=False)
    assert os.path.exists(os.path.join(out, LAST)) and not os.path.exists(os.path.join(out, OWNER))
    with pytest.raises(FileExistsError, match="holds a checkpoint at step 1"):
        train(TrainConfig(**TINY, steps=1, out=out), progress=False)


def test_evaluation_into_a_read_only_folder_fails_before_the_work(tmp_path):
    if os.geteuid() == 0:
        out = "/proc/no-such-folder/eval"  # root may write anywhere else
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        out = str(ro / "eval")
    done = _cli("gave.evaluate", "--baselines", "identity", "--size", "16", "--scenes", "1", "--pairs-per-scene", "1",
                "--device", "cpu", "--out", out)
    _one_line_error(done, "--out", "cannot write there")
    assert "identity" not in done.stdout  # no evaluation ran


def test_a_failed_checkpoint_save_names_the_file_and_the_cause(tmp_path, monkeypatch):
    path = str(tmp_path / LAST)
    save_atomic({"step": 1}, path)

    def full_disk(obj, f, *args, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(SaveError, match=rf"could not write {path} .*MiB free there\); the previous file is kept"):
        save_atomic({"step": 2}, path)
    monkeypatch.undo()
    assert torch.load(path)["step"] == 1 and os.listdir(tmp_path) == [LAST]


def test_tensorboard_has_each_step_once_after_a_resume_over_logged_steps(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from gave.checkpoint import load_checkpoint

    out = str(tmp_path / "run")
    train(TrainConfig(**dict(TINY, checkpoint_every=2), steps=3, out=out), progress=False)
    ckpt = load_checkpoint(os.path.join(out, LAST))  # as a kill after step 3's log, before its checkpoint
    ckpt["step"] = 2
    save_atomic(ckpt, os.path.join(out, LAST))
    train(TrainConfig(**TINY, steps=4, out=out, resume=True), progress=False)
    events = EventAccumulator(os.path.join(out, "tensorboard"))
    events.Reload()
    assert [e.step for e in events.Scalars("train/loss")] == [1, 2, 3, 4]


# --- checkpoints

def _trained(tmp_path, name="run"):
    out = str(tmp_path / name / "train")
    train(TrainConfig(**TINY, steps=1, out=out), progress=False)
    return os.path.join(out, LAST)


def test_checkpoint_paths_with_an_equals_sign_and_row_names(tmp_path):
    from gave.evaluate import checkpoint_rows

    path = _trained(tmp_path, "lr=1e-4")
    assert checkpoint_rows([path]) == {"train": path}
    assert checkpoint_rows([f"GAVE={path}"]) == {"GAVE": path}
    rel = os.path.relpath(path)
    assert checkpoint_rows([rel]) == {"train": rel}
    with pytest.raises(ConfigError, match="no file nope.pt"):
        checkpoint_rows(["GAVE=nope.pt"])


def test_two_checkpoints_of_one_default_name_are_refused_naming_both(tmp_path):
    from gave.evaluate import checkpoint_rows

    a, b = _trained(tmp_path, "a"), _trained(tmp_path, "b")
    with pytest.raises(ConfigError, match=rf"two rows would be named 'train' \({a} and {b}\)"):
        checkpoint_rows([a, b])
    assert checkpoint_rows([f"A={a}", f"B={b}"]) == {"A": a, "B": b}


def test_damaged_checkpoints_are_named_errors(tmp_path):
    good = _trained(tmp_path)
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"empty.pt is empty \(0 bytes\)"):
        load_model(str(empty))
    ckpt = torch.load(good, weights_only=True)
    no_model = dict(ckpt)
    del no_model["model"]
    torch.save(no_model, tmp_path / "no_model.pt")
    with pytest.raises(CheckpointError, match=r"no_model.pt: its 'model' entry .* is missing"):
        load_model(str(tmp_path / "no_model.pt"))
    misfit = dict(ckpt, config=dict(ckpt["config"], n_grid=5))
    torch.save(misfit, tmp_path / "misfit.pt")
    with pytest.raises(CheckpointError, match=r"misfit.pt: its weights do not fit the model its config describes"):
        load_model(str(tmp_path / "misfit.pt"))
    bad_value = dict(ckpt, config=dict(ckpt["config"], fusion="bogus"))
    torch.save(bad_value, tmp_path / "bad_value.pt")
    with pytest.raises(CheckpointError, match=r"bad_value.pt's config.*'fusion' must be one of"):
        load_model(str(tmp_path / "bad_value.pt"))
    for name in ("empty.pt", "no_model.pt"):  # and the command lines say so in one line
        _one_line_error(_cli("gave.evaluate", "--checkpoint", str(tmp_path / name), "--baselines", "",
                             "--size", "16", "--device", "cpu", "--out", str(tmp_path / "e")), name)
    os.replace(empty, good)
    _one_line_error(_cli("gave.train", "--out", os.path.dirname(good), "--resume", "--device", "cpu"),
                    "is empty (0 bytes)")


# --- options

def test_every_numeric_option_works_at_its_minimum(tmp_path):
    """Training at the smallest size, one scene, one pair a scene, batch 1, one step, no
    workers, log and checkpoint every step, spacing 1, seed 0; then evaluation and the
    demo at the smallest size."""
    out = str(tmp_path / "min")
    cfg = TrainConfig(data=DataConfig(dataset="synthetic", size=16, scenes=1, pairs_per_scene=1, spacing=1),
                      batch_size=1, steps=1, workers=0, log_every=1, checkpoint_every=1, seed=0, device="cpu",
                      n_grid=1, n_group=1, scales=1, weight_decay=0.0, out=out)
    train(cfg, progress=False)
    done = _cli("gave.evaluate", "--checkpoint", os.path.join(out, LAST), "--baselines", "identity", "--size", "16",
                "--scenes", "1", "--pairs-per-scene", "1", "--limit", "1", "--batch-size", "1", "--device", "cpu",
                "--out", str(tmp_path / "eval"))
    assert done.returncode == 0, done.stderr[-2000:]
    done = _cli("gave.demo", "--steps", "1", "--batch-size", "1", "--size", "16", "--scenes", "1",
                "--eval-scenes", "1", "--pretrained", "", "--device", "cpu", "--out", str(tmp_path / "demo"))
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.parametrize("module, args, words", [
    ("gave.train", ["--device", "bogus"], ["--device", "expected auto, cpu, cuda or cuda:N"]),
    ("gave.evaluate", ["--device", "bogus"], ["--device", "expected auto, cpu, cuda or cuda:N"]),
    ("gave.demo", ["--device", "cuda:x"], ["--device", "expected auto, cpu, cuda or cuda:N"]),
    ("gave.train", ["--split", "bogus"], ["split", "bogus"]),
    ("gave.train", ["--dataset", "synthetic", "--split", "valid"], ["'split' must be one of ['train', 'test']"]),
    ("gave.evaluate", ["--split", "bogus"], ["split", "bogus"]),
    ("gave.train", ["--out", ""], ["--out", "must name a folder"]),
    ("gave.train", ["--intrinsics", "500,500,1e300,240"], ["--intrinsics", "within 1e+06 pixels"]),
])
def test_bad_options_are_usage_errors_without_a_traceback(module, args, words):
    done = _cli(module, *args)
    assert done.returncode == 2
    _one_line_error(done, *words)


def test_a_yaml_key_given_twice_is_an_error_naming_it(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("steps: 10\nlr: 0.001\nsteps: 20\n")
    with pytest.raises(ConfigError, match=r"run.yaml, line 3: option 'steps' is given twice \(first on line 1\)"):
        read_file(str(path))
    path.write_text("data:\n  size: 32\n  size: 64\n")
    with pytest.raises(ConfigError, match="option 'size' is given twice"):
        read_file(str(path))


def test_the_shipped_7scenes_config_names_only_options_that_exist():
    text = open(os.path.join(ROOT, "configs", "gave_7scenes.toml"), encoding="utf-8").read()
    assert "--boost-alignment" not in text
    import argparse

    from gave.config import add_arguments
    from gave.evaluate import _parser

    flags = [w for w in text.split() if w.startswith("--")]
    known = {a for p in (_parser(), add_arguments(argparse.ArgumentParser())) for action in p._actions
             for a in action.option_strings}
    assert flags and set(flags) <= known, set(flags) - known


# --- data files

@pytest.mark.parametrize("bottom, words", [("5 5 0", "pinhole matrix"), ("0 0 2", "pinhole matrix"),
                                           ("0 0 1", None)])
def test_intrinsics_whose_bottom_row_is_not_0_0_1_are_refused(tmp_path, bottom, words):
    _write_threedmatch(tmp_path, n=2)
    path = tmp_path / "kitchen" / "camera-intrinsics.txt"
    path.write_text(f"60 0 40\n0 60 30\n{bottom}\n")
    if words is None:
        assert threedmatch(tmp_path)
    else:
        with pytest.raises(DataError, match=rf"camera-intrinsics.txt: expected a {words}"):
            threedmatch(tmp_path)


def test_intrinsics_beyond_any_camera_are_refused(tmp_path):
    _write_threedmatch(tmp_path, n=2)
    (tmp_path / "kitchen" / "camera-intrinsics.txt").write_text("60 0 1e300\n0 60 30\n0 0 1\n")
    with pytest.raises(DataError, match="within 1e\\+06 pixels"):
        threedmatch(tmp_path)


def test_a_tum_list_that_is_not_utf8_is_named(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    _write_tum(root)
    (root / "rgb.txt").write_bytes(b"# \xff\xfe latin-1 \xe9\n" + (root / "rgb.txt").read_bytes())
    with pytest.raises(DataError, match=r"rgb.txt: not UTF-8 text"):
        tum(root)


def test_a_zero_quaternion_names_the_file_and_line(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    _write_tum(root)
    lines = (root / "groundtruth.txt").read_text().splitlines()
    lines[2] = "100.2 0.2 0 0 0 0 0 0"
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"groundtruth.txt, line 3: the quaternion .* is zero"):
        tum(root)


def test_a_data_error_prints_one_line_and_debug_shows_the_traceback(tmp_path):
    from PIL import Image

    seq = _write_threedmatch(tmp_path / "data", n=3)
    depths = list(seq.glob("*.depth.png"))
    for depth in depths:
        shape = np.asarray(Image.open(depth)).shape
        Image.fromarray(np.zeros(shape, np.uint16)).save(depth)
    assert len(depths) == 3
    args = ["--dataset", "3dmatch", "--root", str(tmp_path / "data"), "--spacing", "1", "--size", "16",
            "--batch-size", "1", "--steps", "1", "--device", "cpu", "--out", str(tmp_path / "run")]
    _one_line_error(_cli("gave.train", *args), "depth at 0.0% of the pixels")
    debug = _cli("gave.train", *args, "--debug")
    assert debug.returncode != 0 and "Traceback" in debug.stderr


# --- the op and the build

def test_the_warp_op_refuses_half_precision_by_name():
    pytest.importorskip("warp")
    grid, guide, inp = torch.randn(1, 12, 2, 2, 2), torch.rand(1, 4, 4), torch.randn(1, 3, 4, 4)
    with pytest.raises(TypeError, match="the warp kernels support .*float32.*not torch.float16"):
        torch.ops.bilateral_slice.warp_forward(grid.half(), guide.half(), inp.half(), 1, True, "hdrnet")


@pytest.mark.parametrize("name", ["BILATERAL_SLICE_NO_EXTENSION", "BILATERAL_SLICE_FORCE_CUDA",
                                  "BILATERAL_SLICE_NATIVE_ARCH"])
@pytest.mark.parametrize("value, ok", [("yes", False), ("2", False), ("1", True), ("0", True), ("", True)])
def test_build_switches_take_0_or_1_only(monkeypatch, name, value, ok):
    import importlib.util

    spec = importlib.util.spec_from_file_location("build_config", os.path.join(ROOT, "bilateral_slice", "_build_config.py"))
    cfg = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cfg)
    monkeypatch.setenv(name, value)
    if ok:
        assert cfg.switch(name) == {"1": True, "0": False, "": None}[value]
    else:
        with pytest.raises(ValueError, match=rf"{name}='{value}': expected 1 \(on\) or 0 \(off\), or unset"):
            cfg.switch(name)


def test_setup_refuses_a_bad_build_switch_in_one_line():
    done = subprocess.run([sys.executable, "setup.py", "--name"], capture_output=True, text=True, timeout=120,
                          cwd=ROOT, env=dict(os.environ, BILATERAL_SLICE_FORCE_CUDA="yes"))
    assert done.returncode != 0 and "Traceback" not in done.stderr
    assert "BILATERAL_SLICE_FORCE_CUDA='yes': expected 1 (on) or 0 (off), or unset" in done.stderr
