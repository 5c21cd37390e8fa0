"""Trust, third round (issue 56): inputs that were read wrong without a word, and user
errors that ended in a traceback. Each kind is covered where it lives: the image readers
by PIL mode, the evaluation's row names, bench's results writer, TUM's association of
text files by timestamp, run folders; then the one-line errors of the command lines."""

import os
import random
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from gave.data import DataError
from gave.data.io import read_color, read_depth

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(module, *args, env=None):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=600,
                          cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT, **(env or {})))


def _one_line_error(done, *words, status=None):
    """Exit status non-zero (or `status`), no traceback, one error line naming the words."""
    assert done.returncode != 0 if status is None else done.returncode == status, (done.returncode, done.stderr)
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    errors = [line for line in done.stderr.splitlines() if "error" in line.lower()]
    assert len(errors) == 1, done.stderr[-3000:]
    for w in words:
        assert w in errors[0], errors[0]


# --- 1. image readers, by PIL mode

_GREY8 = np.arange(48, dtype=np.uint8).reshape(6, 8) * 5  # 0..235
_GREY16 = (np.arange(48, dtype=np.uint32).reshape(6, 8) * 1393 + 7).astype(np.uint16)  # 7..65478
_GREY16[0, 0], _GREY16[0, 1] = 0, 65535
_RGB = np.random.default_rng(0).integers(0, 256, (6, 8, 3), dtype=np.uint8)


def _rgb_of_grey(g):
    return np.repeat(g[..., None], 3, axis=2)


def _grey16_to_8(g):
    return np.round(g.astype(np.float64) * 255 / 65535).astype(np.uint8)


def _colour_image(mode):
    """(an image of `mode`, the file suffix that keeps its mode, the uint8 RGB it shows)."""
    if mode == "L":
        return Image.fromarray(_GREY8), ".png", _rgb_of_grey(_GREY8)
    if mode == "LA":
        alpha = Image.fromarray(255 - _GREY8)
        return Image.merge("LA", (Image.fromarray(_GREY8), alpha)), ".png", _rgb_of_grey(_GREY8)
    if mode == "P":
        palette = np.random.default_rng(1).integers(0, 256, (256, 3), dtype=np.uint8)
        index = (np.arange(48).reshape(6, 8) * 5 % 256).astype(np.uint8)
        im = Image.fromarray(index, mode="L").convert("P")
        im.putpalette(palette.flatten().tolist())
        return im, ".png", palette[index]
    if mode == "RGB":
        return Image.fromarray(_RGB), ".png", _RGB
    if mode == "RGBA":
        rgba = np.concatenate([_RGB, _GREY8[..., None]], axis=2)
        return Image.fromarray(rgba), ".png", _RGB
    if mode == "I;16":
        return Image.fromarray(_GREY16), ".png", _rgb_of_grey(_grey16_to_8(_GREY16))
    if mode == "I;16B":
        return Image.fromarray(_GREY16.astype(">u2")), ".tiff", _rgb_of_grey(_grey16_to_8(_GREY16))
    if mode == "I":
        return Image.fromarray(_GREY16.astype(np.int32)), ".tiff", _rgb_of_grey(_grey16_to_8(_GREY16))
    if mode == "1":
        bits = _GREY8 > 100
        return Image.fromarray(bits), ".png", _rgb_of_grey(np.where(bits, 255, 0).astype(np.uint8))
    raise AssertionError(mode)


@pytest.mark.parametrize("mode", ["L", "LA", "P", "RGB", "RGBA", "I;16", "I;16B", "I", "1"])
def test_every_colour_mode_reads_as_the_rgb_it_shows(tmp_path, mode):
    """Issue 56, 1: a 16-bit grey PNG read as 255 everywhere (PIL's convert clips at 255)."""
    im, suffix, expected = _colour_image(mode)
    path = str(tmp_path / f"colour{suffix}")
    im.save(path)
    with Image.open(path) as back:
        assert back.mode == mode  # the file keeps the mode under test
    got = read_color(path)
    assert got.dtype == np.uint8 and got.shape == (6, 8, 3)
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("mode, values", [("F", np.linspace(0, 1, 48, dtype=np.float32).reshape(6, 8)),
                                          ("I", np.full((6, 8), 70000, np.int32)),
                                          ("I", np.full((6, 8), -1, np.int32))])
def test_colour_modes_without_a_known_range_are_refused_by_name(tmp_path, mode, values):
    path = str(tmp_path / "colour.tiff")
    Image.fromarray(values).save(path)
    with pytest.raises(DataError, match=rf"colour image {path}: PIL mode '?{mode}'?"):
        read_color(path)


@pytest.mark.parametrize("mode, suffix", [("I;16", ".png"), ("I;16B", ".tiff"), ("I", ".tiff")])
def test_every_16_bit_depth_mode_reads_in_metres(tmp_path, mode, suffix):
    raw = _GREY16.astype({"I;16": np.uint16, "I;16B": ">u2", "I": np.int32}[mode])
    path = str(tmp_path / f"depth{suffix}")
    Image.fromarray(raw).save(path)
    with Image.open(path) as back:
        assert back.mode == mode
    np.testing.assert_array_equal(read_depth(path, 1000.0), _GREY16.astype(np.float32) / np.float32(1000.0))


@pytest.mark.parametrize("mode", ["L", "RGB", "F", "I-negative"])
def test_depth_modes_that_are_not_16_bit_grey_are_refused_by_name(tmp_path, mode):
    path = str(tmp_path / "depth.tiff")
    values = {"L": _GREY8, "RGB": _RGB, "F": _GREY16.astype(np.float32),
              "I-negative": -_GREY16.astype(np.int32)}[mode]
    Image.fromarray(values).save(path)
    with pytest.raises(DataError, match=rf"depth image {path}: .*PIL mode '?{mode.split('-')[0]}'?"):
        read_depth(path, 1000.0)


# --- 2. evaluation rows: one name, one method

def _trained(tmp_path, name="run"):
    from gave.checkpoint import LAST
    from gave.config import DataConfig, TrainConfig
    from gave.train import train

    out = str(tmp_path / name)
    if not os.path.exists(os.path.join(out, LAST)):
        train(TrainConfig(data=DataConfig(dataset="synthetic", size=16, scenes=1, pairs_per_scene=2), batch_size=2,
                          steps=1, device="cpu", out=out), progress=False)
    return os.path.join(out, LAST)


def test_a_checkpoint_row_named_as_a_baseline_is_refused_not_lost(tmp_path):
    import torch

    from gave.config import ConfigError
    from gave.evaluate import ModelMethod, checkpoint_rows, methods_for

    path = _trained(tmp_path, "sift")  # its default row name is its folder's: "sift"
    cpu = torch.device("cpu")
    for specs, baselines, name in (([f"identity={path}"], ["identity"], "identity"), ([path], ["sift"], "sift"),
                                   ([f"oracle={path}"], ["identity", "oracle"], "oracle")):
        with pytest.raises(ConfigError, match=rf"row name '{name}' \(.*last.pt\) is also a baseline's row"):
            methods_for(checkpoint_rows(specs), baselines, cpu)
    with pytest.raises(ConfigError, match="--baselines: identity given twice"):
        methods_for({}, ["identity", "sift", "identity"], cpu)
    methods = methods_for(checkpoint_rows([f"mine={path}"]), ["identity", "sift"], cpu)
    assert list(methods) == ["mine", "identity", "sift"] and isinstance(methods["mine"], ModelMethod)
    done = _cli("gave.evaluate", "--checkpoint", f"identity={path}", "--baselines", "identity", "--size", "16",
                "--scenes", "1", "--pairs-per-scene", "1", "--device", "cpu", "--out", str(tmp_path / "eval"))
    _one_line_error(done, "--checkpoint", "'identity'", "also a baseline's row", status=2)
    assert not os.path.exists(tmp_path / "eval")


# --- 3. bench's results writer: never an empty table, never fewer rows over more unasked

COMMITTED_OP = os.path.join(ROOT, "bench", "results", "AMD-EPYC-2threads", "op_cpu.json")


def _committed_op_table(folder):
    """A copy of the committed op_cpu table (.md and .json) in `folder`: {suffix: bytes}."""
    import shutil

    folder.mkdir(exist_ok=True)
    for suffix in (".md", ".json"):
        shutil.copy(COMMITTED_OP[:-5] + suffix, folder / f"op_cpu{suffix}")
    return {s: (folder / f"op_cpu{s}").read_bytes() for s in (".md", ".json")}


def _unchanged(folder, before):
    return all((folder / f"op_cpu{s}").read_bytes() == b for s, b in before.items())


def test_the_results_writer_refuses_empty_and_smaller_tables_unless_asked(tmp_path):
    import json

    from bench.writer import RefusedWrite, write

    old = json.load(open(COMMITTED_OP, encoding="utf-8"))
    old.pop("system")  # no system.txt line in this test
    folder = tmp_path / "machine"
    before = _committed_op_table(folder)
    with pytest.raises(RefusedWrite, match="measured nothing"):
        write(str(folder), "op_cpu", "# empty\n", dict(old, rows=[]))
    with pytest.raises(RefusedWrite, match="measured nothing"):
        write(str(tmp_path / "new"), "op_cpu", "# empty\n", dict(old, rows=[]), replace=True)
    assert not (tmp_path / "new").exists()
    fewer = dict(old, rows=[r for r in old["rows"] if r["backend"] != "warp"])
    lost = len(old["rows"]) - len(fewer["rows"])
    assert lost > 0
    with pytest.raises(RefusedWrite, match=rf"holds {lost} rows this run did not measure \(e.g. rows .*backend=warp"):
        write(str(folder), "op_cpu", "# fewer\n", fewer)
    other = dict(old, configs={"llt": old["configs"]["llt"]}, rows=[r for r in old["rows"] if r["config"] == "llt"])
    with pytest.raises(RefusedWrite, match=r"other settings \(configs differ\)"):
        write(str(folder), "op_cpu", "# other\n", other)
    assert _unchanged(folder, before)
    rerun = dict(old, rows=[dict(r, forward_ms=r["forward_ms"] * 2) for r in old["rows"]])
    write(str(folder), "op_cpu", "# rerun\n", rerun)  # the same rows measured again replace the table
    assert json.load(open(folder / "op_cpu.json"))["rows"] == rerun["rows"]
    write(str(folder), "op_cpu", "# fewer, asked\n", fewer, replace=True)
    assert json.load(open(folder / "op_cpu.json"))["rows"] == fewer["rows"]
    assert (folder / "op_cpu.md").read_text() == "# fewer, asked\n"
    assert sorted(os.listdir(folder)) == ["op_cpu.json", "op_cpu.md"]  # no temporaries left


def test_bench_op_with_backends_that_measure_nothing_writes_nothing(tmp_path):
    folder = tmp_path / "machine"
    before = _committed_op_table(folder)
    done = _cli("bench", "op", "--backends", "foo", "--out", str(folder))
    _one_line_error(done, "--backends", "'foo'", status=2)
    done = _cli("bench", "op", "--configs", "llt", "--backends", "fused-bilagrid", "--out", str(folder))
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert "--backends: ['fused-bilagrid'] cannot run here" in done.stderr
    assert _unchanged(folder, before)


# --- 4. TUM's text files: associated by timestamp, whatever their line order

def _shuffle_lines(path, seed):
    lines = path.read_text().splitlines()
    head, body = [line for line in lines if line.startswith("#")], [line for line in lines if not line.startswith("#")]
    random.Random(seed).shuffle(body)
    path.write_text("\n".join(head + body) + "\n")


def test_tum_frames_and_pairs_follow_the_timestamps_not_the_line_order(tmp_path):
    from gave.data import FramePairs, tum

    from .test_data import _write_tum

    ordered, shuffled = tmp_path / "a" / "rgbd_dataset_freiburg1_xyz", tmp_path / "b" / "rgbd_dataset_freiburg1_xyz"
    _write_tum(ordered, n=8)
    _write_tum(shuffled, n=8)
    for k, name in enumerate(("rgb.txt", "depth.txt", "groundtruth.txt")):
        _shuffle_lines(shuffled / name, seed=k)
    assert (shuffled / "depth.txt").read_text() != (ordered / "depth.txt").read_text()
    want, got = tum(ordered)[0], tum(shuffled)[0]
    assert len(got) == len(want) == 8
    for a, b in zip(want, got):
        assert os.path.relpath(a.color, ordered) == os.path.relpath(b.color, shuffled)
        assert os.path.relpath(a.depth, ordered) == os.path.relpath(b.depth, shuffled)
        assert a.number == b.number
        np.testing.assert_array_equal(a.pose, b.pose)
    # each colour frame is the one 5 ms before its depth frame; pairs are 2 frames apart in time
    for f in got:
        t_rgb, t_depth = (float(os.path.basename(p)[:-4]) for p in (f.color, f.depth))
        assert t_depth - t_rgb == pytest.approx(0.005, abs=1e-6)
    times = [[float(os.path.basename(f.depth)[:-4]) for f in pair] for pair in FramePairs([got], 2, 32).pairs]
    assert times and all(t1 - t0 == pytest.approx(0.2, abs=1e-6) for t0, t1 in times)


def test_tum_association_is_nearest_first_and_one_to_one():
    from gave.data.readers import associate

    depth = np.array([10.03, 10.0, 10.011, 20.0])  # out of order; 10.011 is nearer 10.01 than 10.0 is
    rgb = np.array([10.01, 10.04, 9.99])
    assert associate(depth, rgb, 0.02) == [(1, 2), (2, 0), (0, 1)]  # 20.0 has none within 20 ms
    assert associate(np.array([1.0, 1.001]), np.array([1.0005]), 0.02) == [(0, 0)]  # once each


# --- 5. run folders: a run without a checkpoint is a run; a damaged log is named before the first step

def _tiny(out, **kw):
    from gave.config import DataConfig, TrainConfig

    return TrainConfig(data=DataConfig(dataset="synthetic", size=16, scenes=1, pairs_per_scene=2), batch_size=2,
                       device="cpu", log_every=1, checkpoint_every=1, out=str(out), **dict(dict(steps=1), **kw))


def _run_copy(tmp_path, name):
    """A copy of a one-step run (checkpoint, log.csv, tensorboard/), trained once per test."""
    import shutil

    from gave.train import train

    base = tmp_path / "base"
    if not base.exists():
        train(_tiny(base), progress=False)
    shutil.copytree(base, tmp_path / name)
    return tmp_path / name


def _events(out):
    return sorted(p for p in (out / "tensorboard").iterdir()) if (out / "tensorboard").is_dir() else []


def test_a_run_killed_before_its_first_checkpoint_is_not_replaced_unasked(tmp_path):
    from gave.checkpoint import LAST
    from gave.train import train

    out = _run_copy(tmp_path, "killed")
    (out / LAST).unlink()  # as a run killed after logging, before its first save
    log, events = (out / "log.csv").read_bytes(), _events(out)
    with pytest.raises(FileExistsError, match=r"holds a run without a checkpoint \(log.csv, tensorboard/"):
        train(_tiny(out), progress=False)
    assert (out / "log.csv").read_bytes() == log and _events(out) == events
    (out / "log.csv").unlink()  # tensorboard events alone are a run too
    with pytest.raises(FileExistsError, match=r"a run without a checkpoint \(tensorboard/"):
        train(_tiny(out), progress=False)
    train(_tiny(out, steps=2, overwrite=True), progress=False)  # asked: started again, one log, one event file
    rows = (out / "log.csv").read_text().splitlines()
    assert rows[0].startswith("step,loss") and [r.split(",")[0] for r in rows[1:]] == ["1", "2"]
    assert len(_events(out)) == 1


@pytest.mark.parametrize("damage", ["bytes", "folder", "no header", "empty"])
def test_a_damaged_log_on_resume_is_named_before_the_first_step(tmp_path, damage):
    from gave.checkpoint import LAST, load_checkpoint
    from gave.errors import UserError
    from gave.train import train

    out = _run_copy(tmp_path, "run")
    log = out / "log.csv"
    if damage == "bytes":
        log.write_bytes(b"\xff\xfe\x00\x01garbage\x80")
    elif damage == "folder":
        log.unlink()
        log.mkdir()
    elif damage == "no header":
        log.write_text("1,0.5,,,,3.0,1.0\n")
    else:
        log.write_bytes(b"")
    if damage == "empty":  # nothing to keep: the resumed run starts its log again, with its header
        train(_tiny(out, steps=2, resume=True), progress=False)
        rows = log.read_text().splitlines()
        assert rows[0].startswith("step,loss") and [r.split(",")[0] for r in rows[1:]] == ["2"]
        return
    with pytest.raises(UserError, match=rf"--resume: {log} (does not|is not)"):
        train(_tiny(out, steps=2, resume=True), progress=False)
    assert load_checkpoint(str(out / LAST))["step"] == 1  # no step was taken
    if damage == "bytes":  # and the command line says it in one line
        done = _cli("gave.train", "--out", str(out), "--resume", "--steps", "2", "--device", "cpu")
        _one_line_error(done, "log.csv", status=1)


# --- 8-10. options: a recorded dataset needs --root; an unused option is refused; the
# backend variable is checked at the start; YAML numbers as the README writes them

@pytest.mark.parametrize("given, words", [
    ({"dataset": "3dmatch"}, ["'root' must be given for the 3dmatch dataset"]),
    ({"dataset": "tum"}, ["'root' must be given for the tum dataset"]),
    ({"model": "urr-rgb", "n_grid": 4}, ["'n_grid' (4) is not used by the model 'urr-rgb'"]),
    ({"model": "urr-rgbd", "fusion": "affine"}, ["'fusion'", "not used by the model 'urr-rgbd'"]),
    ({"intrinsics": "500,500,40,30"}, ["'intrinsics'", "not used by the dataset 'synthetic'"]),
    ({"dataset": "3dmatch", "root": "x", "scenes": 3}, ["'scenes' (3) is not used by the dataset '3dmatch'"]),
    ({"root": "x"}, ["'root'", "not used by the dataset 'synthetic'"]),
])
def test_options_a_run_would_not_use_or_needs_are_refused_where_parsed(given, words):
    from gave.config import ConfigError, config_from

    with pytest.raises(ConfigError) as info:
        config_from({"file": {}, "source": None, "flags": given})
    for w in words:
        assert w in str(info.value)
    # at their defaults they change nothing and pass
    config_from({"file": {}, "source": None, "flags": {"model": "urr-rgb", "n_grid": 3, "fusion": "llt"}})


@pytest.mark.parametrize("module, args, words", [
    ("gave.train", ["--dataset", "3dmatch"], ["--root"]),
    ("gave.evaluate", ["--dataset", "tum", "--baselines", "identity"], ["--root"]),
    ("gave.evaluate", ["--dataset", "3dmatch", "--root", "x", "--scenes", "2"], ["'scenes'", "not used"]),
])
def test_missing_roots_and_unused_options_are_usage_errors(module, args, words):
    _one_line_error(_cli(module, *args), *words, status=2)


@pytest.mark.parametrize("value, words", [("xyz", "expected one of auto, native, warp, reference"), ("", None),
                                          ("reference", None)])
def test_the_backend_variable_is_checked_before_any_work(monkeypatch, value, words):
    from gave.errors import environment_problem

    monkeypatch.setenv("BILATERAL_SLICE_BACKEND", value)
    problem = environment_problem()
    if words is None:
        assert problem is None
        return
    assert f"BILATERAL_SLICE_BACKEND='{value}'" in problem and words in problem
    done = _cli("gave.train", "--steps", "1", "--size", "16", "--device", "cpu", env={"BILATERAL_SLICE_BACKEND": value})
    _one_line_error(done, "BILATERAL_SLICE_BACKEND='xyz'", status=2)


def test_yaml_numbers_as_the_readme_writes_them(tmp_path):
    from gave.config import ConfigError, TrainConfig, merge, read_file

    path = tmp_path / "run.yaml"
    path.write_text("lr: 1e-4\neps: 1.0e-4\nweight_decay: 1E-6\nsteps: 010\nseed: +3\n"
                    "data:\n  dataset: 3dmatch\n  root: frames\n  frames: 0:0.7\n")
    config = merge(TrainConfig(), read_file(str(path)), str(path))
    assert (config.lr, config.eps, config.weight_decay, config.steps, config.seed) == (1e-4, 1e-4, 1e-6, 10, 3)
    assert config.data.frames == "0:0.7"  # text, not the base-60 number 0.7
    path.write_text("out: 1.5\n")
    with pytest.raises(ConfigError, match=r"'out' must be text, got the number 1.5 \(quote it"):
        merge(TrainConfig(), read_file(str(path)), str(path))


# --- 11. an --out that cannot be written: named before the work, in every command line

def _unwritable(tmp_path, kind):
    (tmp_path / "file").write_text("x")
    return {"a file": str(tmp_path / "file"), "below a file": str(tmp_path / "file" / "out"),
            "too long": str(tmp_path / ("n" * 300)),
            "read-only": "/proc/no-such-folder/out" if os.geteuid() == 0 else str(tmp_path / "ro" / "out")}[kind]


@pytest.mark.parametrize("kind, words", [("a file", "is a file, not a folder"),
                                         ("below a file", "which is a file, not a folder"),
                                         ("too long", "cannot write there (File name too long)"),
                                         ("read-only", "cannot write there")])
def test_an_unwritable_out_is_named(tmp_path, kind, words):
    from gave.run_folder import NotWritable, owned, require_writable

    if kind == "read-only" and os.geteuid() != 0:
        (tmp_path / "ro").mkdir()
        (tmp_path / "ro").chmod(0o500)
    out = _unwritable(tmp_path, kind)
    with pytest.raises(NotWritable, match=rf"--out .*{words}".replace("(", r"\(").replace(")", r"\)")):
        require_writable(out)
    with pytest.raises(NotWritable, match="--out"):
        with owned(out):  # as training takes its run folder
            pass


@pytest.mark.parametrize("module, args", [
    ("gave.train", ["--steps", "1", "--size", "16", "--device", "cpu"]),
    ("gave.demo", ["--steps", "1", "--size", "16", "--pretrained", "", "--device", "cpu"]),
    ("gave.compare", ["--datasets", "synthetic", "--steps", "1", "--size", "16", "--device", "cpu"]),
])
def test_train_demo_and_compare_check_out_before_the_work(tmp_path, module, args):
    out = _unwritable(tmp_path, "below a file")
    done = _cli(module, *args, "--out", out)
    _one_line_error(done, f"--out {out}: is below", status=1)
    assert "[demo] 1/2" not in done.stderr and "[compare] 1/" not in done.stderr


# --- 12-13. checkpoints: a malformed released .pkl and non-finite weights are named; a
# diverging run says so

def _bad_pkls(tmp_path):
    import torch

    from .test_gave import _released_state

    wrong_shape = _released_state()
    wrong_shape["module.encode.dconv.6.weight"] = torch.randn(10, 256, 3, 3)
    nan = _released_state()
    nan["module.encode.dconv.6.weight"][0] = float("nan")
    cases = {"list.pkl": ({"model": [1, 2]}, "its 'model' entry is a list, not a state dict"),
             "int_keys.pkl": ({"model": {1: torch.zeros(2)}}, "holds 1: Tensor; a state dict maps names"),
             "shape.pkl": ({"model": wrong_shape}, "does not fit the GAVE encoder: size mismatch for dconv.6.weight"),
             "nan.pkl": ({"model": nan}, "non-finite weights in")}
    for name, (obj, _) in cases.items():
        torch.save(obj, tmp_path / name)
    return {str(tmp_path / name): words for name, (_, words) in cases.items()}


def test_malformed_released_checkpoints_are_named_errors(tmp_path):
    from gave.checkpoint import CheckpointError, load_model

    for path, words in _bad_pkls(tmp_path).items():
        with pytest.raises(CheckpointError) as info:
            load_model(path)
        assert path in str(info.value) and words in str(info.value), str(info.value)


def test_non_finite_weights_of_a_training_checkpoint_are_named(tmp_path):
    import torch

    from gave.checkpoint import CheckpointError, LAST, load_model, save_atomic
    from gave.train import train

    path = _trained(tmp_path, "run")
    ckpt = torch.load(path, weights_only=True)
    key = next(k for k, v in ckpt["model"].items() if v.is_floating_point())
    ckpt["model"][key].view(-1)[0] = float("nan")
    save_atomic(ckpt, path)
    with pytest.raises(CheckpointError, match=rf"non-finite weights in {path}: 1 tensors hold NaN or inf \({key}\)"):
        load_model(path)
    with pytest.raises(CheckpointError, match=rf"non-finite weights in .*{LAST}"):  # nor resumed
        train(_tiny(os.path.dirname(path), steps=2, resume=True), progress=False)


def test_a_diverging_run_says_the_loss_is_nan_at_its_step(tmp_path):
    from gave.train import Diverged, train

    with pytest.raises(Diverged, match=r"the loss is nan at step 2 .*lower --lr \(1e\+30\)"):
        train(_tiny(tmp_path / "run", steps=3, lr=1e30), progress=False)


def test_bad_checkpoints_are_one_line_in_evaluate_and_before_the_demo_trains(tmp_path):
    bad = _bad_pkls(tmp_path)
    paths = list(bad)
    good = _trained(tmp_path, "good")
    done = _cli("gave.evaluate", "--checkpoint", f"good={good}", "--checkpoint", f"bad={paths[0]}", "--baselines", "",
                "--size", "16", "--device", "cpu", "--out", str(tmp_path / "eval"))
    _one_line_error(done, paths[0], bad[paths[0]])
    done = _cli("gave.demo", "--pretrained", paths[2], "--steps", "1", "--size", "16", "--device", "cpu",
                "--out", str(tmp_path / "demo"))
    _one_line_error(done, paths[2], "does not fit", status=1)
    assert "[demo] 1/2" not in done.stderr and not (tmp_path / "demo" / "train").exists()


# --- 14. a data error in a DataLoader worker: the same one line as without workers

def test_a_data_error_in_a_loader_worker_is_the_same_one_line(tmp_path):
    from .test_data import _write_threedmatch

    seq = _write_threedmatch(tmp_path / "data", n=3)
    for depth in seq.glob("*.depth.png"):
        Image.fromarray(np.zeros(np.asarray(Image.open(depth)).shape, np.uint16)).save(depth)
    args = ["--dataset", "3dmatch", "--root", str(tmp_path / "data"), "--spacing", "1", "--size", "16",
            "--batch-size", "1", "--steps", "1", "--device", "cpu", "--out", str(tmp_path / "run")]
    lines = []
    for workers in ("0", "1"):
        done = _cli("gave.train", *args, "--workers", workers)
        _one_line_error(done, "depth at 0.0% of the pixels", status=1)
        assert "DataLoader worker" not in done.stderr
        lines.append([line for line in done.stderr.splitlines() if "error" in line][0])
    assert lines[0] == lines[1]


# --- 15. --device cuda without CUDA is a usage error; sizes beyond memory are bounded or named

@pytest.mark.parametrize("module, args, words", [
    ("gave.train", ["--device", "cuda"], ["--device cuda", "no CUDA device is visible"]),
    ("gave.evaluate", ["--device", "cuda:0"], ["--device", "no CUDA device is visible"]),
    ("gave.train", ["--n-grid", "1000000"], ["--n-grid", "must be <= 64"]),
    ("gave.train", ["--size", "100000"], ["--size", "must be <= 4096"]),
    ("gave.demo", ["--size", "100000"], ["--size", "from 16 to 4096"]),
])
def test_devices_and_sizes_beyond_the_machine_are_usage_errors(module, args, words):
    import torch

    if "cuda" in " ".join(args) and torch.cuda.is_available():
        pytest.skip("CUDA is visible here")
    _one_line_error(_cli(module, *args), *words, status=2)


@pytest.mark.parametrize("error", ["cuda", "cpu"])
def test_running_out_of_memory_says_what_to_lower(tmp_path, monkeypatch, error):
    import torch

    import gave.train as gave_train

    def no_memory(*args, **kwargs):
        if error == "cuda":
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 40.00 GiB")
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:117] data. DefaultCPUAllocator: can't allocate memory: "
                           "you tried to allocate 42949672960 bytes")

    monkeypatch.setattr(gave_train, "training_step", no_memory)
    with pytest.raises(gave_train.OutOfMemory, match=r"out of memory \(.*allocate.*\): lower --batch-size \(2\), "
                                                     r"--size \(16\) or --n-grid \(3\)"):
        gave_train.train(_tiny(tmp_path / "run"), progress=False)
    monkeypatch.setattr(gave_train, "training_step", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("other")))
    with pytest.raises(RuntimeError, match="^other$"):  # other errors are not called memory
        gave_train.train(_tiny(tmp_path / "run2"), progress=False)


def test_a_cuda_index_beyond_the_visible_devices_is_named():
    import torch

    from gave.checkpoint import pick_device
    from gave.config import ConfigError

    if not torch.cuda.is_available():
        pytest.skip("no CUDA device visible (the CPU-only case is covered by the usage-error test)")
    with pytest.raises(ConfigError, match=rf"--device cuda:{torch.cuda.device_count()}: torch sees"):
        pick_device(f"cuda:{torch.cuda.device_count()}")


# --- 16. bench's baselines and comparisons: named errors

def test_bench_baselines_that_are_missing_or_lack_rows_are_named(tmp_path):
    import json

    from bench.__main__ import _read_baseline

    no_rows = tmp_path / "no_rows.json"
    no_rows.write_text(json.dumps({"system": {}}))
    not_json = tmp_path / "not.json"
    not_json.write_text("{")
    for command, path, words in (("bench op", tmp_path / "none.json", "bench op: --baseline: no file"),
                                 ("bench op", no_rows, "has no 'rows': not a results JSON of bench op"),
                                 ("bench train", no_rows, "has no 'rows', 'stages'"),
                                 ("bench evaluate", no_rows, "has no 'stages', 'wall_s', 'metrics'"),
                                 ("bench op", not_json, "is not a results JSON")):
        with pytest.raises(SystemExit) as info:
            _read_baseline(command, str(path))
        assert words in str(info.value) and str(path) in str(info.value)
    done = _cli("bench", "op", "--configs", "llt", "--baseline", str(no_rows), "--out", str(tmp_path / "out"))
    assert done.returncode == 1 and "Traceback" not in done.stderr and "has no 'rows'" in done.stderr
    done = _cli("bench", "identity", "--compare", str(tmp_path / "old.json"), str(tmp_path / "new.json"))
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert f"bench identity: --compare: no file {tmp_path / 'old.json'}" in done.stderr
    assert not (tmp_path / "out").exists()


# --- every option's range where it is parsed: nothing accepted fails after the work starts

@pytest.mark.parametrize("argv, words", [
    (["--datasets", "synthetic,synthetic"], "argument --datasets: expected distinct names"),
    (["--datasets", "synthetic", "--methods", "gave,gave"], "argument --methods: expected distinct names"),
    (["--datasets", "synthetic", "--seeds", "0,-1"], "argument --seeds: expected distinct whole numbers >= 0"),
    (["--datasets", "synthetic", "--seeds", "1,1"], "argument --seeds"),
    (["--datasets", "synthetic", "--baselines", "sift,sift"], "argument --baselines: each once"),
    (["--datasets", "synthetic", "--amp", "--device", "cpu"], "argument --amp: needs a CUDA device"),
])
def test_compare_options_are_checked_before_any_training(capsys, argv, words):
    from gave import compare

    with pytest.raises(SystemExit) as info:
        compare.run(argv + ["--runs", "/proc/never-made", "--out", "/proc/never-made"])
    assert info.value.code == 2 and words in capsys.readouterr().err


@pytest.mark.parametrize("argv, words", [
    (["--baselines", "identity", "--open3d-resolution", "full"], "--open3d-resolution full: no Open3D baseline"),
    (["--baselines", "identity", "--backend", "reference"], "--alignment and --backend choose how checkpoints run"),
    (["--baselines", "identity", "--alignment", "train"], "--alignment and --backend choose how checkpoints run"),
])
def test_evaluate_options_nothing_would_use_are_refused(capsys, argv, words):
    from gave import evaluate

    with pytest.raises(SystemExit) as info:
        evaluate.run(argv + ["--size", "16", "--device", "cpu", "--out", "/proc/never-made"])
    assert info.value.code == 2 and words in capsys.readouterr().err


def test_train_amp_without_cuda_and_bench_encoder_sizes_are_usage_errors():
    import torch

    if not torch.cuda.is_available():
        _one_line_error(_cli("gave.train", "--amp", "--device", "cpu"), "--amp needs a CUDA device", status=2)
    _one_line_error(_cli("bench", "encoder", "--batch", "-1"), "--batch", status=2)
