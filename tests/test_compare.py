"""gave.compare: the comparison driver end to end at a toy budget (the real runs and
their results are under results/comparison-*/)."""

import json
import os

import pytest

from gave import compare

pytest.importorskip("cv2", reason="the SIFT baseline row needs opencv-python-headless")


def test_toy_comparison_writes_tables_records_and_cdf_plot(tmp_path):
    out = str(tmp_path / "out")
    table, verdict = compare.run(["--datasets", "synthetic", "--methods", "gave,urr-rgb,urr-rgbd", "--seeds", "0,1",
                                   "--steps", "1", "--batch-size", "2", "--size", "32", "--limit", "8", "--device", "cpu",
                                   "--runs", str(tmp_path / "runs"), "--out", out, "--quiet",
                                   "--baselines", "sift,identity"])
    rows = table["synthetic"]
    assert set(rows) == {"GAVE", "UR&R (RGB)", "UR&R (RGB-D)", "SIFT + RANSAC", "identity"}
    assert rows["GAVE"]["seeds"] == 2 and rows["identity"]["seeds"] == 1
    assert isinstance(verdict["synthetic"]["holds"], bool)
    runs = json.load(open(os.path.join(out, "runs.json")))
    trained = [r for r in runs if r["seed"] is not None]
    assert len(trained) == 6 and all(r["steps"] == 1 and r["train_wall_s"] > 0 for r in trained)
    for name in ("comparison.md", "comparison.json", "error_cdfs.png"):
        assert os.path.getsize(os.path.join(out, name)) > 0
    # Every pair's errors are kept, so the CDFs can be drawn again: 2 seeds x 8 pairs pooled.
    pooled = json.load(open(os.path.join(out, "comparison.json")))["per_pair"]["synthetic"]
    assert len(pooled["GAVE"]["rotation"]) == 16 and len(pooled["identity"]["translation"]) == 8


def test_the_paper_baseline_and_the_concat_ablation_are_different_models(tmp_path):
    args = compare._parser().parse_args(["--size", "32", "--runs", str(tmp_path)])
    urr = compare.train_config("synthetic", "urr-rgbd", 0, args, "cpu")
    concat = compare.train_config("synthetic", "gave-concat", 0, args, "cpu")
    assert (urr.model, concat.model, concat.fusion) == ("urr-rgbd", "gave", "concat")
    assert compare.METHODS["urr-rgbd"][0] == "UR&R (RGB-D)" and "urr-rgbd" in compare.DEFAULT_METHODS


def test_a_rerun_does_not_overwrite_the_runs_unasked(tmp_path):
    argv = ["--datasets", "synthetic", "--methods", "gave", "--seeds", "0", "--steps", "1", "--batch-size", "2",
            "--size", "32", "--limit", "2", "--device", "cpu", "--runs", str(tmp_path / "runs"), "--out",
            str(tmp_path / "out"), "--quiet", "--baselines", "identity"]
    compare.run(argv)
    with pytest.raises(FileExistsError, match="holds a checkpoint"):
        compare.run(argv)
    compare.run(argv + ["--overwrite"])


def test_unknown_method_is_refused(capsys):
    with pytest.raises(SystemExit) as e:
        compare.run(["--methods", "gave,resnet", "--datasets", "synthetic"])
    assert e.value.code == 2 and "argument --methods: unknown ['resnet']" in capsys.readouterr().err


def test_unknown_baseline_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        compare.run(["--datasets", "synthetic", "--baselines", "sift,icp"])
    assert e.value.code == 2 and "unknown ['icp']" in capsys.readouterr().err
