"""The measured-paths rule (bilateral_slice/_measured.py): backend="auto" takes a listed CUDA
path only once a card has measured it, warning once where it passes one over; asking for
it by name takes it; bench/results/README.md shows the same table; `python -m bench system`
prints it."""

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from bilateral_slice import _backends, _measured

ROOT = Path(__file__).resolve().parents[1]


def _everything_runs(backend, device, dtype=None):  # as on a CUDA build with a card
    return None


@pytest.fixture
def fresh_warnings(monkeypatch):
    monkeypatch.setattr(_measured, "_warned", set())
    monkeypatch.delenv(_backends.ENV_BACKEND, raising=False)


@pytest.fixture
def unmeasured_bilagrid(monkeypatch):
    """The table as it stands before a card measures bilagrid's native CUDA kernels (every
    listed path is measured now: the rule is tested on this one)."""
    paths = tuple(p for p in _measured.PATHS if p.op != "bilagrid_slice")
    monkeypatch.setattr(_measured, "PATHS", paths + (
        _measured.MeasuredPath("bilagrid_slice", "native", "cuda", None, None, "not measured (new)"),))


def test_auto_passes_over_an_unmeasured_cuda_path_and_warns_once(fresh_warnings, unmeasured_bilagrid):
    with pytest.warns(UserWarning, match="bilagrid_slice's native CUDA kernels are not measured"):
        got = _backends.resolve_backend("auto", "cuda", torch.float32, unavailable=_everything_runs,
                                        op="bilagrid_slice")
    assert got == "warp"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once: no second warning
        assert _backends.resolve_backend("auto", "cuda", torch.float32, unavailable=_everything_runs,
                                         op="bilagrid_slice") == "warp"


def test_a_path_asked_for_by_name_runs_unmeasured(fresh_warnings, unmeasured_bilagrid, monkeypatch):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _backends.resolve_backend("native", "cuda", torch.float32, unavailable=_everything_runs,
                                         op="bilagrid_slice") == "native"
        monkeypatch.setenv(_backends.ENV_BACKEND, "native")
        assert _backends.resolve_backend("auto", "cuda", torch.float32, unavailable=_everything_runs,
                                         op="bilagrid_slice") == "native"


def test_measured_and_unlisted_paths_are_auto_s_choice(fresh_warnings):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _backends.resolve_backend("auto", "cuda", torch.float32, unavailable=_everything_runs) == "native"
        assert _backends.resolve_backend("auto", "cuda", torch.float32, unavailable=_everything_runs,
                                         op="bilagrid_slice") == "native"
        assert _backends.resolve_backend("auto", "cpu", torch.float32, unavailable=_everything_runs,
                                         op="bilagrid_slice") == "native"


def test_auto_falls_to_the_reference_without_warp(fresh_warnings, unmeasured_bilagrid):
    def no_warp(backend, device, dtype=None):
        return "not installed" if backend == "warp" else None

    with pytest.warns(UserWarning, match="runs 'reference'"):
        assert _backends.resolve_backend("auto", "cuda", torch.float64, unavailable=no_warp,
                                         op="bilagrid_slice") == "reference"


def test_every_listed_path_names_an_op_and_a_backend():
    for path in _measured.PATHS:
        assert path.op in ("bilateral_slice_apply", "bilagrid_slice")
        assert path.backend in _backends.BACKENDS and path.device == "cuda"
        assert (path.commit is None) == (path.card is None)


def test_results_readme_shows_the_code_s_table():
    text = (ROOT / "bench" / "results" / "README.md").read_text()
    lines = text.splitlines()
    start = lines.index(_measured.markdown_table().splitlines()[0])
    shown = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        shown.append(line)
    assert "\n".join(shown) == _measured.markdown_table(), "bench/results/README.md's table differs from the code's"


def test_bench_system_prints_the_table():
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    done = subprocess.run([sys.executable, "-m", "bench", "system"], cwd=ROOT, capture_output=True, text=True,
                          env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    assert _measured.markdown_table() in done.stdout
