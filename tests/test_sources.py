"""gave.sources: a training run on several data sets from one config file ([[sources]],
[[heldout]]): how the tables read (the file's options under them, the flags over them),
their one-line errors, the training set as all the sources' pairs, a checkpoint that
records them and a resume that refuses others; and the shipped configs/gave_real.toml on
the shared real scenes (skipped without them)."""

import argparse
import dataclasses
import os
import re

import pytest
import torch

from gave.checkpoint import LAST, load_checkpoint
from gave.clone import ROOT, SHARED_DATA
from gave.config import ConfigError, DataConfig, TrainConfig, add_arguments, from_args
from gave.data import build_dataset
from gave.train import train, training_set
from tests.test_data import _write_threedmatch
from tests.test_user_inputs import _in_process, _one_line_error

REAL = os.path.join(ROOT, "configs", "gave_real.toml")


def _config(path, *flags):
    return from_args(add_arguments(argparse.ArgumentParser()).parse_args(["--config", str(path), *flags]))


def _file(tmp_path, text, name="run.toml"):
    (tmp_path / name).write_text(text)
    return tmp_path / name


def test_tables_take_the_files_options_under_them_and_the_flags_over_them(tmp_path):
    path = _file(tmp_path, """
size = 32
frames = "0:0.7"
skip_invalid = true
[[sources]]
dataset = "3dmatch"
root = "scenes/a"
spacings = [1, 2]
[[sources]]
dataset = "tum"
root = "b"
intrinsics = "500,500,16,16"
frames = "0:0.5"
skip_invalid = true
[[heldout]]
dataset = "3dmatch"
root = "scenes/a/"
frames = "0.7:1"
spacings = [1, 4]
[[heldout]]
name = "wide"
dataset = "3dmatch"
root = "scenes/a"
frames = "0.7:1"
spacing = 8
""")
    config = _config(path, "--size", "48", "--no-skip-invalid")
    assert [(d.dataset, d.root, d.spacing, d.frames) for d in config.sources] == [
        ("3dmatch", "scenes/a", 1, "0:0.7"), ("3dmatch", "scenes/a", 2, "0:0.7"), ("tum", "b", 20, "0:0.5")]
    assert config.sources[2].intrinsics == "500,500,16,16" and config.sources[0].intrinsics is None
    assert list(config.heldout) == ["a@1", "a@4", "wide@8"]
    assert {d.frames for d in config.heldout.values()} == {"0.7:1"}
    every = config.sources + list(config.heldout.values())
    assert all(d.size == 48 and d.skip_invalid is False for d in every)  # the flags, over every table
    single = _config(_file(tmp_path, 'dataset = "3dmatch"\nroot = "a"\nspacing = 3\n', "one.toml"))
    assert single.sources == [] and single.heldout == {} and single.data.spacing == 3  # as before


@pytest.mark.parametrize("text, words", [
    ('[[sources]]\ndataset = "3dmatch"\nroot = "a"\n[[sources]]\ndataset = "3dmatch"\nroot = "b"\nspacng = 2\n',
     ["sources[1]", "unknown option 'spacng'"]),
    ('[[sources]]\ndataset = "3dmatch"\nroot = "a"\nspacing = 0\n', ["sources[0]", "'spacing' must be >= 1"]),
    ('[[sources]]\ndataset = "3dmatch"\nroot = "a"\nframes = "0.5"\n', ["sources[0]", "'frames'", "START:STOP"]),
    ('[[sources]]\ndataset = "3dmatch"\n', ["sources[0]", "'root' must be given"]),
    ('[[sources]]\ndataset = "kitti"\nroot = "a"\n', ["sources[0]", "'dataset' must be one of"]),
    ('[[sources]]\ndataset = "3dmatch"\nroot = "a"\nintrinsics = "5,5,1,1"\n', ["sources[0]", "'intrinsics'",
                                                                                "not used by the dataset '3dmatch'"]),
    ('[[sources]]\ndataset = "3dmatch"\nroot = "a"\nsize = 64\n', ["sources[0]", "'size' is the run's"]),
    ('[[sources]]\ndataset = "3dmatch"\nroot = "a"\nspacing = 2\nspacings = [1]\n', ["'spacing' or 'spacings'"]),
    ('[[sources]]\ndataset = "3dmatch"\nroot = "a"\nspacings = [2, -1]\n', ["sources[0]", "'spacings'", ">= 1"]),
    ('[[sources]]\ndataset = "3dmatch"\nroot = "a"\nspacings = 4\n', ["sources[0]", "'spacings' must be a list"]),
    ("sources = 3\n", ["'sources' must be a list of tables"]),
    ('[[heldout]]\ndataset = "3dmatch"\nroot = "x/a"\n[[heldout]]\ndataset = "3dmatch"\nroot = "y/a"\n',
     ["heldout[1]", "a second held-out set named 'a@20'"]),
    ('[[heldout]]\nname = 7\ndataset = "3dmatch"\nroot = "a"\n', ["heldout[0]", "'name' must be text"]),
    ('[[sources]]\nname = "a"\ndataset = "3dmatch"\nroot = "a"\n', ["sources[0]", "unknown option 'name'"]),
    ('curve_every = 5\n[[sources]]\ndataset = "3dmatch"\nroot = "a"\n', ["'curve_every' (5) needs held-out sets"]),
], ids=["unknown", "spacing", "frames", "root", "dataset", "unused", "size", "both-spacings", "spacings-value",
        "spacings-type", "not-tables", "same-name", "name-type", "name-in-sources", "curve-without-sets"])
def test_a_bad_table_is_one_line_naming_the_file_the_table_and_the_option(tmp_path, capsys, text, words):
    path = _file(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        _config(path)
    assert str(path) in str(info.value) and all(w in str(info.value) for w in words), str(info.value)
    done = _in_process(capsys, "gave.train", "--config", str(path), "--out", str(tmp_path / "run"))
    _one_line_error(done, str(path), *words, status=2)
    assert not (tmp_path / "run").exists()


def _two_scenes(tmp_path):
    """Two 3DMatch scenes of 6 and 8 frames, and a file that trains on both at spacings 1 and 2
    (5 + 4 + 7 + 6 pairs) at 32x32."""
    for scene, n in (("a", 6), ("b", 8)):
        _write_threedmatch(tmp_path, n=n, scene=scene)
    return _file(tmp_path, f"""
size = 32
batch_size = 2
device = "cpu"
log_every = 1
checkpoint_every = 1
[[sources]]
dataset = "3dmatch"
root = "{tmp_path / 'a'}"
spacings = [1, 2]
[[sources]]
dataset = "3dmatch"
root = "{tmp_path / 'b'}"
spacings = [1, 2]
""")


def test_the_training_set_is_every_sources_pairs(tmp_path):
    config = _config(_two_scenes(tmp_path))
    dataset = training_set(config, progress=False)
    parts = [build_dataset(d) for d in config.sources]
    assert isinstance(dataset, torch.utils.data.ConcatDataset) and [len(p) for p in parts] == [5, 4, 7, 6]
    assert len(dataset) == 22
    assert [dataset[i]["name"] for i in (0, 5, 9, 16)] == [p[0]["name"] for p in parts]  # in the sources' order
    assert dataset[9]["name"].endswith("seq-01:0->1") and "/b/" in dataset[9]["name"]


def test_a_checkpoint_records_its_sources_and_a_resume_refuses_others(tmp_path, capsys):
    path, out = _two_scenes(tmp_path), str(tmp_path / "run")
    train(dataclasses.replace(_config(path), steps=2, out=out), progress=False)
    saved = load_checkpoint(os.path.join(out, LAST))["config"]["sources"]
    assert [(os.path.basename(s["root"]), s["spacing"], s["size"]) for s in saved] == [
        ("a", 1, 32), ("a", 2, 32), ("b", 1, 32), ("b", 2, 32)]
    changed = _file(tmp_path, path.read_text().replace("spacings = [1, 2]\n", "spacings = [1, 3]\n", 1), "changed.toml")
    done = _in_process(capsys, "gave.train", "--config", str(changed), "--out", out, "--resume", "--steps", "3")
    _one_line_error(done, "sources differ from the checkpoint's", "sources[1]: spacing 3 (the checkpoint's 2)",
                    status=2)
    fewer = _file(tmp_path, path.read_text().rsplit("[[sources]]", 1)[0], "fewer.toml")
    done = _in_process(capsys, "gave.train", "--config", str(fewer), "--out", out, "--resume", "--steps", "3")
    _one_line_error(done, "2 sources, the checkpoint's 4", status=2)
    assert load_checkpoint(os.path.join(out, LAST))["step"] == 2  # nothing ran
    for argv in (["--config", str(path)], []):  # the same file, or none: the checkpoint's sources
        steps = 3 if argv else 4
        done = _in_process(capsys, "gave.train", *argv, "--out", out, "--resume", "--steps", str(steps))
        assert done.returncode == 0, done.stderr
        ckpt = load_checkpoint(os.path.join(out, LAST))
        assert ckpt["step"] == steps and ckpt["config"]["sources"] == saved


def test_a_source_of_another_size_or_a_curve_without_held_out_sets_is_refused(tmp_path):
    data = DataConfig(size=32, scenes=1, pairs_per_scene=2)
    with pytest.raises(ConfigError, match=r"sources\[1\] has size 16, the run 32"):
        train(TrainConfig(data=data, sources=[data, DataConfig(size=16)], out=str(tmp_path / "r")), progress=False)
    with pytest.raises(ConfigError, match="'curve_every' \\(2\\) needs held-out sets"):
        train(TrainConfig(data=data, curve_every=2, out=str(tmp_path / "r")), progress=False)
    assert not (tmp_path / "r").exists()


# --- the shipped configs/gave_real.toml on the shared real scenes

@pytest.fixture
def real_data():
    if not os.path.isdir(SHARED_DATA):
        pytest.skip(f"the shared real RGB-D data is not at {SHARED_DATA}")
    return SHARED_DATA


def _documented_motion():
    """{(scene, part, spacing): (rot mean, rot max, trans mean, trans max, pairs)} of the
    config's comment table."""
    rows, scene, part = {}, None, None
    for line in open(REAL, encoding="utf-8"):
        if "training (frames" in line or "held out (frames" in line:
            part = "training" if "training" in line else "held out"
        m = re.match(r"#\s+([a-z0-9]+-[a-z0-9-]+)?\s+(\d+)\s+([\d.]+) / +([\d.]+)\s+([\d.]+) / +([\d.]+)\s+(\d+)\s*$", line)
        if m:
            scene = m.group(1) or scene
            rows[(scene, part, int(m.group(2)))] = tuple(float(x) for x in m.groups()[2:])
    return rows


def test_the_real_config_measures_as_its_comment_says(real_data, monkeypatch):
    from gave.motion import motion

    monkeypatch.chdir(ROOT)  # its roots are relative to the repository, as every config's
    config = _config(REAL)
    assert config.data.size == 64 and config.curve_every > 0 and config.curve_pairs == 16
    documented = _documented_motion()
    sets = [("training", d) for d in config.sources] + [("held out", d) for d in config.heldout.values()]
    assert len(documented) == len(sets) == 21
    widest = {}
    for part, data in sets:
        scene = os.path.basename(data.root)
        pairs = build_dataset(data)
        rot, trans = motion(pairs)
        measured = (rot.mean().item(), rot.max().item(), trans.mean().item(), trans.max().item(), len(pairs))
        assert documented[(scene, part, data.spacing)] == pytest.approx(measured, abs=0.051), (scene, data.spacing)
        assert data.frames == ("0:0.7" if part == "training" else "0.7:1") and len(pairs) >= 3
        if part == "training":
            widest[scene] = max(widest.get(scene, 0), rot.max().item())
    assert len(widest) == 3 and all(35 < w < 45 for w in widest.values()), widest  # up to about 40 degrees
    spacings = {}
    for data in config.heldout.values():  # each scene's held-out sets at 1, 2 and 4 times a training spacing
        spacings.setdefault(data.root, []).append(data.spacing)
    trained = {d.root: d.spacing for d in reversed(config.sources)}  # each scene's first
    assert all(s == [trained[root], 2 * trained[root], 4 * trained[root]] for root, s in spacings.items())
