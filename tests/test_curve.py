"""gave.curve: gave.train's learning curve on held-out pairs (--curve-every): its rows and
plot, a point that is gave.evaluate's result with that step's weights, a training that the
curve leaves as it was, and a resume (after a kill too) that continues the curve exactly."""

import csv
import dataclasses
import os
import shutil

import pytest
import torch

from gave import curve
from gave.checkpoint import LAST, load_checkpoint, save_atomic
from gave.clone import SHARED_DATA
from gave.config import DataConfig, TrainConfig
from gave.errors import UserError
from gave.train import train

# 9 pairs (two of gave.evaluate's batches, all measured) and 12 (9 of them measured).
HELD = {"near": DataConfig(split="test", size=32, scenes=1, pairs_per_scene=9),
        "far": DataConfig(split="test", size=32, scenes=2, pairs_per_scene=6)}
TINY = TrainConfig(data=DataConfig(size=32, scenes=2, pairs_per_scene=4), heldout=HELD, curve_every=2, curve_pairs=9,
                   batch_size=2, device="cpu", log_every=1, checkpoint_every=2)


def _run(out, **changes):
    return train(dataclasses.replace(TINY, out=str(out), **changes), progress=False)


def _rows(out):
    with open(os.path.join(out, curve.CURVE), newline="") as f:
        return list(csv.DictReader(f))


def _losses(out):
    with open(os.path.join(out, "log.csv"), newline="") as f:
        return [r["loss"] for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """A 4-step run with its curve at steps 0, 2 and 4."""
    out = tmp_path_factory.mktemp("curve") / "full"
    _run(out, steps=4)
    return out


def test_the_curve_holds_a_row_per_set_and_point_and_its_plot(full_run):
    rows = _rows(full_run)
    assert list(rows[0]) == list(curve.FIELDS)
    assert [(r["step"], r["set"], r["pairs"]) for r in rows] == [
        (str(s), name, "9") for s in (0, 2, 4) for name in ("near", "far")]
    for r in rows:
        assert 0 <= float(r["rotation_acc@5"]) <= 100 and 0 <= float(r["translation_acc@5"]) <= 100
        assert float(r["rotation_median"]) >= 0 and float(r["translation_median"]) >= 0
    assert len({r["rotation_median"] for r in rows}) > 1  # it measures the model as it changes
    with open(os.path.join(full_run, curve.PLOT), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    assert not [name for name in os.listdir(full_run) if ".tmp" in name]


def test_a_point_is_what_gave_evaluate_gives_with_that_steps_weights(full_run, tmp_path, capsys):
    from gave.evaluate import run

    results = run(["--checkpoint", f"ckpt={os.path.join(full_run, LAST)}", "--baselines", "", "--split", "test",
                   "--scenes", "1", "--pairs-per-scene", "9", "--size", "32", "--device", "cpu",
                   "--out", str(tmp_path / "eval")])["ckpt"]
    last = {r["set"]: r for r in _rows(full_run) if r["step"] == "4"}["near"]
    assert int(last["pairs"]) == results["pairs"] == 9
    for key in curve.KEYS:
        assert float(last[key]) == results[key], key


def test_the_curve_leaves_the_training_as_it_was(full_run, tmp_path):
    _run(tmp_path / "plain", steps=4, curve_every=0, heldout={})
    assert _losses(tmp_path / "plain") == _losses(full_run)
    a, b = (load_checkpoint(os.path.join(out, LAST))["model"] for out in (full_run, tmp_path / "plain"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not os.path.exists(tmp_path / "plain" / curve.CURVE)


def test_a_resume_continues_the_curve_exactly(full_run, tmp_path):
    out = tmp_path / "resumed"
    _run(out, steps=2)
    _run(out, steps=4, resume=True)
    assert _rows(out) == _rows(full_run)


def test_a_resume_after_a_kill_measures_what_the_checkpoint_lacks_and_drops_what_came_after(full_run, tmp_path):
    out = tmp_path / "killed"
    _run(out, steps=2)
    # Killed while measuring step 2 (after its checkpoint): a row of one set only, and one
    # of a step after the checkpoint from an earlier life of the folder.
    path = os.path.join(out, curve.CURVE)
    rows = _rows(out)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, curve.FIELDS)
        w.writeheader()
        w.writerows([r for r in rows if r["step"] == "0"] + [rows[2], dict(rows[0], step="3")])
    _run(out, steps=4, resume=True)
    assert _rows(out) == _rows(full_run)
    # A checkpoint older than the curve (as a kill between them leaves it): the later rows go.
    ckpt = load_checkpoint(os.path.join(out, LAST))
    save_atomic(dict(ckpt, step=2), os.path.join(out, LAST))
    _run(out, steps=2, resume=True)
    assert [r["step"] for r in _rows(out)] == ["0", "0", "2", "2"]


def test_a_damaged_curve_is_named_on_resume_and_overwrite_removes_the_curve(full_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(full_run, out)
    (out / curve.CURVE).write_text("step,loss\n1,0.5\n")
    with pytest.raises(UserError, match=rf"--resume: {out / curve.CURVE} does not start with the header step,set"):
        _run(out, steps=6, resume=True)
    _run(out, steps=1, overwrite=True, curve_every=0)
    assert not (out / curve.CURVE).exists() and not (out / curve.PLOT).exists()


def test_the_measured_pairs_are_spread_over_the_set():
    assert curve.spread(10, 4) == [0, 2, 5, 7] and curve.spread(3, 16) == [0, 1, 2]
    assert curve.spread(12, 9) == [0, 1, 2, 4, 5, 6, 8, 9, 10]


def test_a_curve_on_real_held_out_frames(tmp_path):
    root = os.path.join(SHARED_DATA, "tum-fr3-cabinet")
    if not os.path.isdir(root):
        pytest.skip(f"the shared real RGB-D data is not at {SHARED_DATA}")
    held = {"tum@1": DataConfig(dataset="3dmatch", root=root, frames="0.7:1", spacing=1, size=32)}
    _run(tmp_path / "run", steps=1, heldout=held, curve_every=1, curve_pairs=2)
    assert [(r["step"], r["set"], r["pairs"]) for r in _rows(tmp_path / "run")] == [("0", "tum@1", "2"),
                                                                                      ("1", "tum@1", "2")]
