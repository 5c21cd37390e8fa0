"""Smoke tests of the benchmark code paths (tiny sizes, one repeat): they must run and
report every available backend; the numbers themselves come from bench/ runs."""

import os

import pytest
import torch

from bench import configs, measure, op
from bench import evaluate as bench_evaluate
from bilateral_slice import available_backends


def test_op_benchmark_reports_every_backend():
    tiny = configs.OpConfig("tiny", 1, 4, 4, 2, False, "llt", 2, 2, 2, 16, 16)
    rows = op.run_config(tiny, torch.device("cpu"), warmup=0, repeat=1, memory=False)
    assert [r["backend"] for r in rows] == available_backends("cpu")
    assert all(r["fwd_bwd_ms"] > 0 for r in rows)
    assert "| tiny | reference |" in op.markdown(rows)


def test_cpu_memory_probe_measures_every_job_in_one_child():
    tiny = configs.OpConfig("tiny", 1, 4, 4, 2, False, "llt", 2, 2, 2, 16, 16)
    big = configs.OpConfig("big", 1, 4, 4, 2, False, "llt", 2, 4, 4, 512, 512)
    peaks = measure.cpu_peaks_in_subprocess([{"kind": "op", "config": vars(c), "peer": "reference"}
                                             for c in (tiny, big)])
    # The larger image needs more memory: 512x512x4 channels of float32 are 4 MiB a tensor.
    assert len(peaks) == 2 and peaks[1] > peaks[0] + 8 * 2**20


def test_quick_sweep_writes_tables_json_and_plot(tmp_path):
    import json
    import subprocess
    import sys

    subprocess.run([sys.executable, "-m", "bench", "sweep", "--quick", "--out", str(tmp_path)],
                   check=True, capture_output=True, text=True, timeout=600)
    result = json.loads((tmp_path / "sweep_cpu_quick.json").read_text())
    assert len(result["encoder"]) == 18 and len(result["op"]) >= 18
    assert set(result["headline"]) == {"native", "reference"}
    assert (tmp_path / "sweep_cpu_quick.png").stat().st_size > 10_000
    assert "n_group 8 vs 16" in (tmp_path / "sweep_cpu_quick.md").read_text()
    # a saved run renders again, under another name
    subprocess.run([sys.executable, "-m", "bench", "sweep", "--from-json", str(tmp_path / "sweep_cpu_quick.json"),
                    "--stem", "again"], check=True, capture_output=True, text=True, timeout=300)
    assert json.loads((tmp_path / "again.json").read_text())["op"] == result["op"]
    assert (tmp_path / "again_op.png").stat().st_size > 10_000


def test_sweep_parts_merge_into_one_plan():
    from bench import sweep

    def part(sizes, op_sizes, encoder):
        return {"plan": {"B": 2, "sizes": [list(s) for s in sizes]}, "system": {"device": "cpu"},
                "op": [{"n_grid": 3, "n_group": 16, "H": h, "W": w, "backend": "native"} for h, w in op_sizes],
                "encoder": [{"n_grid": 3, "n_group": 16, "backend": "native"}] if encoder else []}

    first = part([(64, 64), (96, 96)], [(64, 64)], True)  # cut short before 96x96
    later = part([(96, 96)], [(96, 96), (64, 64)], False)
    merged = sweep.merge([first, later])
    assert sorted((r["H"], r["W"]) for r in merged["op"]) == [(64, 64), (96, 96)]  # no duplicate
    assert len(merged["encoder"]) == 1 and first["op"] == [merged["op"][0]]
    done = sweep.completeness(merged)
    assert (done["op"], done["op_planned"]) == (2, 2 * len(sweep.N_GRIDS) * len(sweep.N_GROUPS))
    with pytest.raises(ValueError, match="batch"):
        sweep.merge([first, dict(later, plan={"B": 8, "sizes": [[96, 96]]})])
    # a part of some n_grid values only, without the encoder, is complete on its own
    grid4 = dict(later, plan={"B": 2, "sizes": [[96, 96]], "grids": [4], "encoder_size": None},
                 op=[{"n_grid": 4, "n_group": g, "H": 96, "W": 96, "backend": "native"} for g in sweep.N_GROUPS])
    done = sweep.completeness(grid4)
    assert (done["op"], done["op_planned"], done["encoder_planned"]) == (3, 3, 0)
    merged = sweep.merge([dict(first, plan=dict(first["plan"], encoder_size=64)), grid4])
    assert merged["plan"]["grids"] is None and merged["plan"]["encoder_size"] == 64
    assert sweep.merge([grid4, grid4])["plan"]["grids"] == [4]


@pytest.mark.parametrize("flag, value", [("--sizes", "480"), ("--sizes", "0x64"), ("--grids", "5"),
                                         ("--grids", "four")])
def test_sweep_refuses_malformed_parts(flag, value):
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-m", "bench", "sweep", flag, value], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode != 0 and f"{flag}: expected" in run.stderr


def test_evaluate_benchmark_splits_the_wall_time_into_stages(tmp_path, seven_scenes):
    """Two real pairs through gave.evaluate: every stage took time, the stages add up to the
    wall time, and a run beside itself as its baseline reports the same metrics."""
    import json
    import subprocess
    import sys

    argv = [sys.executable, "-m", "bench", "evaluate", "--limit", "2", "--batch-size", "2"]
    subprocess.run(argv + ["--out", str(tmp_path / "a")], check=True, capture_output=True)
    first = json.loads((tmp_path / "a" / "evaluate_cpu.json").read_text())
    assert first["pairs"] == 2 and set(first["stages"]) == set(bench_evaluate.STAGES)
    assert all(first["stages"][k] > 0 for k in bench_evaluate.STAGES if k != "other")
    assert sum(first["stages"].values()) == pytest.approx(first["wall_s"])
    out = subprocess.run(argv + ["--out", str(tmp_path / "b"), "--baseline", str(tmp_path / "a" / "evaluate_cpu.json"),
                                 "--baseline-label", "first"], check=True, capture_output=True, text=True).stdout
    assert "same numbers as first's" in out and "| correspondences (k-NN) |" in out


def test_evaluate_benchmark_names_a_missing_checkpoint(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "bench", "evaluate", "--checkpoint", str(tmp_path / "none.pt")],
                          capture_output=True, text=True)
    assert proc.returncode != 0 and "--checkpoint: no file" in proc.stderr


@pytest.mark.parametrize("flag, value", [("--frames", "0.7"), ("--frames", "0.9:0.2"), ("--limit", "0")])
def test_evaluate_benchmark_options_are_usage_errors(flag, value):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "bench", "evaluate", flag, value], capture_output=True, text=True)
    assert proc.returncode == 2 and f"argument {flag}" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("command", ["op", "bilagrid", "identity", "floors"])
@pytest.mark.parametrize("device", ["bogus", "auto"] + ([] if torch.cuda.is_available() else ["cuda"]))
def test_benchmark_devices_are_usage_errors(command, device):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "bench", command, "--device", device], capture_output=True, text=True)
    assert proc.returncode == 2 and "argument --device" in proc.stderr and "Traceback" not in proc.stderr


def test_train_benchmark_times_steps_stages_and_a_loss_curve(tmp_path, seven_scenes):
    """Real pairs through gave.train's step: both data paths timed, every stage took time and
    the stages add up to the instrumented step; with itself as the baseline, the speed-up
    columns and the loss plot of two equal curves (same seed, same data)."""
    import json
    import subprocess
    import sys

    from bench import train as bench_train

    argv = [sys.executable, "-m", "bench", "train", "--size", "32", "--batch-size", "2", "--warmup", "1",
            "--repeat", "2", "--workers", "0", "--curve-steps", "3"]
    subprocess.run(argv + ["--out", str(tmp_path / "a")], check=True, capture_output=True)
    first = json.loads((tmp_path / "a" / "train_cpu.json").read_text())
    assert [(r["precision"], r["data"]) for r in first["rows"]] == [("float32", "fixed pairs"),
                                                                    ("float32", "real loader")]
    assert all(r["samples_per_s"] > 0 for r in first["rows"])
    stages = first["stages"]["float32"]
    assert all(stages[k] > 0 for k in bench_train.STAGES if k != "other")
    assert sum(stages[k] for k in bench_train.STAGES) == pytest.approx(stages["instrumented step"])
    assert len(first["curve"]) == 3
    out = subprocess.run(argv + ["--out", str(tmp_path / "b"), "--baseline", str(tmp_path / "a" / "train_cpu.json"),
                                 "--baseline-label", "first"], check=True, capture_output=True, text=True).stdout
    second = json.loads((tmp_path / "b" / "train_cpu.json").read_text())
    assert second["curve"] == first["curve"]
    assert "| first samples/s | this samples/s | speed-up |" in out and "| backward: encoder |" in out
    assert (tmp_path / "b" / "train_cpu_loss.png").stat().st_size > 0


@pytest.mark.parametrize("flag, value", [("--precisions", "bfloat16"), ("--precisions", "half"),
                                         ("--baseline", "none.json")])
def test_train_benchmark_options_are_errors_that_name_them(flag, value):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "bench", "train", flag, value], capture_output=True, text=True)
    assert proc.returncode != 0 and flag in proc.stderr and "Traceback" not in proc.stderr


def test_identity_digests_repeat_and_the_comparison_names_what_differs(monkeypatch):
    from bench import identity

    tiny = {"tiny": configs.OpConfig("tiny", 1, 4, 4, 2, False, "llt", 2, 2, 2, 8, 8)}
    monkeypatch.setattr(identity.configs, "configs_for", lambda device_type: tiny)
    monkeypatch.setattr(identity, "GAVE_SHAPES", {})
    names = [name for name, _, _ in identity.cases("cpu")]
    assert names == ["tiny offset=0 float32", "tiny offset=0 float64", "tiny offset=1 float32",
                     "tiny offset=1 float64"]
    if "native" not in available_backends("cpu"):
        pytest.skip("the native backend is not built here")
    first, second = identity.digests("cpu", progress=lambda m: None), identity.digests("cpu", progress=lambda m: None)
    assert first == second
    verdict, _ = identity.compare(first, second)
    assert verdict == "All 4 cases give the same bits."
    changed = {k: dict(v) for k, v in second.items()}
    changed["tiny offset=1 float64"]["guide"] = "0" * 64
    del changed["tiny offset=0 float32"]
    verdict, table = identity.compare(first, changed)
    assert verdict == "2 of 4 cases differ."
    assert "| tiny offset=1 float64 | same | same | DIFFERENT | same |" in table
    assert "| tiny offset=0 float32 | only in old |" in table


def test_junit_summary_counts_each_file_and_names_failures(tmp_path):
    from bench import junit

    xml = tmp_path / "run.xml"
    xml.write_text("""<?xml version="1.0"?><testsuites><testsuite name="pytest">
<testcase classname="tests.test_cuda" name="test_a"/>
<testcase classname="tests.test_cuda" name="test_b"><failure message="assert 1 == 2">trace</failure></testcase>
<testcase classname="tests.test_nonfinite" name="test_c"><skipped message="no CUDA device visible"/></testcase>
<testcase classname="tests.test_nonfinite" name="test_d"><skipped message="no CUDA device visible"/></testcase>
</testsuite></testsuites>""")
    text = junit.markdown(str(xml), commit="abc1234")
    assert text.startswith("# CUDA tests at abc1234")
    assert "| test_cuda.py | 1 | 1 | 0 | 0 |" in text and "| test_nonfinite.py | 0 | 0 | 0 | 2 |" in text
    assert "| all | 1 | 1 | 0 | 2 |" in text
    assert "- `test_cuda.py::test_b`: assert 1 == 2" in text
    assert "| no CUDA device visible | 2 |" in text


def test_gpu_prepare_gathers_the_carry_and_the_dry_run_lists_every_step(tmp_path):
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True).returncode:
        pytest.skip("not a git checkout: bench/gpu_prepare.sh reads the baselines from git")
    frames = tmp_path / "seq"
    frames.mkdir()
    (frames / "camera-intrinsics.txt").write_text("585 0 320\n0 585 240\n0 0 1\n")
    other = tmp_path / "other-scene"
    other.mkdir()
    (other / "camera-intrinsics.txt").write_text("585 0 320\n0 585 240\n0 0 1\n")
    carry, out = tmp_path / "carry", tmp_path / "out"
    prep = subprocess.run(["bash", "bench/gpu_prepare.sh", "--carry", str(carry), "--op-baseline", "HEAD",
                           "--evaluate-baseline", "HEAD", "--train-baseline", "HEAD", "--frames", str(frames),
                           "--scenes", f"{frames},{other}"], cwd=root, capture_output=True, text=True, timeout=300)
    assert prep.returncode == 0, prep.stderr
    manifest = (carry / "manifest.sh").read_text()
    assert "FRAMES=frames/seq" in manifest and "FUSED_BILAGRID=\n" in manifest and "SCENES=frames\n" in manifest
    # the scenes beside the frames, the one that is the frames carried once
    assert sorted(p.name for p in (carry / "frames").iterdir()) == ["other-scene", "seq"]
    assert (carry / "op-baseline" / "csrc" / "bilateral_slice" / "ops.cpp").is_file()
    assert (carry / "op-baseline" / "setup.py").is_file() and not (carry / "op-baseline" / "bench").exists()
    for name in ("evaluate-baseline", "train-baseline"):
        assert "def check_frames" in (carry / name / "gave" / "config.py").read_text()
    assert (carry / "frames" / "seq" / "camera-intrinsics.txt").is_file()
    bad = subprocess.run(["bash", "bench/gpu_prepare.sh", "--carry", "bench/not-ignored", "--frames", str(frames)],
                         cwd=root, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "does not ignore" in bad.stderr
    dry = subprocess.run(["bash", "bench/gpu.sh", "--dry-run", "--carry", str(carry), "--out", str(out),
                          "--archive", str(tmp_path / "all.tar.gz")], cwd=root, capture_output=True, text=True,
                         timeout=120)
    assert dry.returncode == 0, dry.stderr
    run = (out / "gpu_run.md").read_text()
    for step in ("build", "tests", "identity_this", "identity_baseline", "floors", "op_baseline", "op", "bilagrid",
                 "evaluate_baseline", "evaluate", "register", "train_baseline", "train", "real"):
        assert f"| {step} | would run: " in run
    assert f"(in {carry / 'op-baseline'}) python -m bench identity --device cuda" in run
    assert f"(in {carry / 'train-baseline'}) python -m bench train --device cuda --root {carry / 'frames' / 'seq'}" in run
    assert "python -m gave.train --config configs/gave_real.toml --size 128 --device cuda --workers 8" in run
    assert (tmp_path / "all.tar.gz").stat().st_size > 0
    # --resume: the steps an earlier call finished on this tree are skipped, the build never.
    commit = next(line.split("=", 1)[1] for line in manifest.splitlines() if line.startswith("COMMIT="))
    (out / "gpu_run.md").write_text(f"| build | done on {commit} | - |\n| tests | done on {commit} | - |\n"
                                    f"| op | done on other | - |\n")
    resumed = subprocess.run(["bash", "bench/gpu.sh", "--dry-run", "--resume", "--carry", str(carry), "--out", str(out)],
                             cwd=root, capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    run = (out / "gpu_run.md").read_text()
    assert "| resume |" in run and "| build | would run: " in run and "| op | would run: " in run
    assert "| tests | would run: " not in run
    wrong = subprocess.run(["bash", "bench/gpu.sh", "--dry-run", "--carry", str(carry), "--steps", "build,nope"],
                           cwd=root, capture_output=True, text=True, timeout=60)
    assert wrong.returncode == 2 and "unknown step nope" in wrong.stderr


def test_bilagrid_benchmark_rows_with_the_gradient_bits_column(monkeypatch):
    """bench bilagrid's measurement and table on a tiny image, every peer that runs here: times,
    peaks and the same-gradient-bits check come from real calls (the fused kernels' are
    deterministic; on a card the table shows the others')."""
    from dataclasses import asdict

    from bench import bilagrid

    monkeypatch.setitem(bilagrid.IMAGES, "12x8", (8, 12))
    device = torch.device("cpu")
    result = {"rows": [], "tv": []}
    for xy in ("centres", "explicit"):
        row = bilagrid.Row("8x8x4", "12x8", xy)
        for label in bilagrid.peers(device):
            r = dict(asdict(row), peer=label, **bilagrid.measure(row, label, device, 0, 1))
            r["peak_bytes"] = bilagrid.peak_of(row, label, device)
            result["rows"].append(r)
    ours = [r for r in result["rows"] if r["peer"].startswith("bilateral_slice")]
    assert ours and all(r["same_gradient_bits"] is True for r in ours)
    assert all(r["fwd_bwd_ms"] > 0 for r in result["rows"])
    table = bilagrid.markdown(result)
    assert "| same gradient bits (3 passes) |" in table
    assert sum(line.endswith("| yes |") for line in table.splitlines()) >= len(ours)
