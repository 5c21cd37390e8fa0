"""The CUDA kernels' logic on machines without a GPU (CI): the kernel file is compiled
with g++ against a host simulation of the CUDA subset it uses (host_sim/cuda_host_sim.h:
a std::thread per CUDA thread, barriers, garbage-filled shared memory) and its forward,
per-pixel backward and grid gradient are compared with the float64 reference, and on
tests/test_nonfinite.py's cases (NaN and Inf in each input and the output gradient,
hdrnet's clamp, grid values near the float32 limit; float64 and float32) with the
reference and the CPU backend. This catches indexing, barrier, workspace and arithmetic
mistakes that the nvcc compile check cannot. What it cannot see: races between threads
(its threads run in no warp lockstep and its memory is coherent, so a missing fence or
__syncwarp can pass here), the shared-memory and register limits of a real card (every
block gets the simulation's 228 KB), the GPU's own contraction of products into fused
multiply-adds (the simulation rounds each operation; the kernels pin the sums that must
cancel with __fmul_rn/__fadd_rn), and timing: those are for the GPU suite on the device."""

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from bilateral_slice._backends import unavailable_reason
from bilateral_slice.reference import bilateral_slice_apply_reference

from . import test_nonfinite as nonfinite
from .strategies import make_tensors

ROOT = Path(__file__).resolve().parents[1]
KERNELS = ROOT / "csrc" / "bilateral_slice" / "cuda" / "bilateral_slice_kernels.cu"
SIM = Path(__file__).parent / "host_sim"
CXX = shutil.which("g++")


def _host_source(text):
    """The kernel file as host C++: the simulation's header in place of CUDA's, shared
    memory from the simulation, launches as sim_launch calls."""
    text = re.sub(r"#include <cuda_(bf16|fp16|pipeline)\.h>\n", "", text)
    text = text.replace('#include "bilateral_slice_kernels.cuh"', '#include "cuda/bilateral_slice_kernels.cuh"')
    text = text.replace("extern __shared__ __align__(16) unsigned char smem_raw[];",
                        "unsigned char* smem_raw = sim_shared_memory;")
    text = text.replace("__shared__ ", "static ")
    text, launches = re.subn(r"(\w+(?:<[^<>;]*>)?)<<<(.*?)>>>\(", r"sim_launch(\1, \2, ", text, flags=re.S)
    assert launches >= 4, "the kernel launches were not found: update _host_source"
    return '#include "cuda_host_sim.h"\n#define __CUDACC__\n' + text


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    if CXX is None:
        pytest.skip("no g++ on this machine: the host simulation of the CUDA kernels needs one")
    build = tmp_path_factory.mktemp("cuda_host_sim")
    shim = build / "include"
    shim.mkdir()
    (shim / "cuda_runtime.h").write_text('#include "cuda_host_sim.h"\n')
    (build / "kernels_host.cpp").write_text(_host_source(KERNELS.read_text()))
    exe = build / "harness"
    cmd = [CXX, "-std=c++20", "-O1", "-ffp-contract=off", "-pthread", "-w", f"-I{shim}", f"-I{SIM}", f"-I{build}",
           f"-I{ROOT / 'csrc' / 'bilateral_slice'}", str(SIM / "harness.cpp"), "-o", str(exe)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode and "-std=c++20" in done.stderr:
        pytest.skip(f"{CXX} does not support C++20 (std::barrier): {done.stderr[:200]}")
    assert done.returncode == 0, f"the host simulation did not compile:\n{done.stderr[-3000:]}"
    return exe


# Shapes that take each path: one thread group per channel chunk (LLT's 256 channels) and
# several (few channels), segments of several cell rows (B*GW >= 512 columns) and of one,
# a deep grid (two passes over the depth bins), grids finer than the image, cells whose
# pixel rows are aligned runs (the grid gradient's 16-byte gather: 8-pixel cells, rounds of
# whole pixel rows), those with one thread group as well (LLT's shapes at camera size) and
# pixel rows longer than a round (the row sums end mid-row). The group
# shapes with compile-time kernels and wide cells also take the row-blending pixel kernels
# (ROW_BLENDING): with 2, 4 (HDRNet's 3 + offset) and 8 coefficients per output channel, a
# last channel chunk shorter than 16, groups ending inside a chunk and more groups than
# prefetch slots (kPrefetch = 4), several block columns and rows with partial ones (W not a
# multiple of 32, H of 8).
CASES = {
    "llt-256-channels": dict(B=1, groups=16, kin=4, kout=4, has_offset=False, mode="llt", GD=3, GH=4, GW=5, H=16, W=20),
    "hdrnet-few-channels": dict(B=2, groups=1, kin=3, kout=3, has_offset=True, mode="hdrnet", GD=8, GH=3, GW=4, H=13, W=11),
    "segments-of-4-rows": dict(B=2, groups=2, kin=4, kout=2, has_offset=False, mode="llt", GD=3, GH=7, GW=256, H=30, W=512),
    "deep-grid": dict(B=1, groups=2, kin=2, kout=2, has_offset=True, mode="llt", GD=11, GH=4, GW=4, H=30, W=33),
    "grid-finer-than-image": dict(B=2, groups=3, kin=2, kout=1, has_offset=True, mode="hdrnet", GD=2, GH=40, GW=3, H=37, W=1),
    "rows-two-coefficients-short-chunk": dict(B=1, groups=6, kin=2, kout=3, has_offset=False, mode="llt", GD=2, GH=3, GW=9, H=21, W=75),
    "rows-eight-coefficients": dict(B=2, groups=1, kin=8, kout=3, has_offset=False, mode="hdrnet", GD=4, GH=2, GW=6, H=11, W=40),
    "gather-16-byte-runs": dict(B=1, groups=4, kin=4, kout=2, has_offset=False, mode="llt", GD=3, GH=3, GW=5, H=24, W=40),
    "cell-rows-wider-than-a-round": dict(B=1, groups=1, kin=3, kout=3, has_offset=True, mode="hdrnet", GD=4, GH=2, GW=2, H=6, W=300),
    "llt-8-pixel-cells": dict(B=1, groups=16, kin=4, kout=4, has_offset=False, mode="llt", GD=3, GH=3, GW=5, H=24, W=40),
}
ROW_BLENDING = {"llt-256-channels", "hdrnet-few-channels", "rows-two-coefficients-short-chunk",
                "rows-eight-coefficients"}
# The pixel kernels' choices, by LaunchOptions::row_blend (the harness reads it from
# HARNESS_ROW_BLEND): "per-pixel" = without row blending (0), "rows" = rows blended and
# each group's values prefetched with asynchronous copies (1, the default),
# "rows-no-prefetch" = without the copies (2), and there the grid gradient without its
# asynchronous copies too (grid_prefetch false: HARNESS_GRID_PREFETCH=0).
ROW_MODES = {"per-pixel": {"HARNESS_ROW_BLEND": "0"}, "rows": {"HARNESS_ROW_BLEND": "1"},
             "rows-no-prefetch": {"HARNESS_ROW_BLEND": "2", "HARNESS_GRID_PREFETCH": "0"}}


def _simulate(harness, workdir, tensors, groups, has_offset, mode, env_vars):
    """The kernels' four results (out, grad_grid, grad_guide, grad_input) on the host
    simulation for float64 or float32 tensors (grid, guide, input, output gradient), as
    numpy arrays of that dtype."""
    workdir.mkdir()
    grid, guide, inp, gout = tensors
    for label, t in (("grid", grid), ("guide", guide), ("input", inp), ("grad_out", gout)):
        t.contiguous().numpy().tofile(workdir / label)
    B, Cg, GD, GH, GW = grid.shape
    H, W = guide.shape[-2:]
    kin, kout = inp.shape[1] // groups, gout.shape[1] // groups
    assert Cg == groups * kout * (kin + int(has_offset))
    args = [B, Cg, GD, GH, GW, H, W, inp.shape[1], groups, kin, kout, int(has_offset), int(mode == "llt"),
            {torch.float64: "f64", torch.float32: "f32"}[grid.dtype]]
    env = dict(os.environ, **env_vars)
    done = subprocess.run([str(harness), *map(str, args)], cwd=workdir, capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    dtype = grid.numpy().dtype
    return {label: np.fromfile(workdir / label, dtype=dtype) for label in ("out", "grad_grid", "grad_guide", "grad_input")}


def _run(harness, workdir, case, env_vars):
    tensors = make_tensors(case, torch.float64)
    return tensors, _simulate(harness, workdir, tensors, case["groups"], case["has_offset"], case["mode"], env_vars)


@pytest.mark.parametrize("row_mode", list(ROW_MODES))
@pytest.mark.parametrize("name", list(CASES))
def test_cuda_kernels_on_host_match_reference(harness, tmp_path, name, row_mode):
    if row_mode != "per-pixel" and name not in ROW_BLENDING:
        pytest.skip("this shape never takes the row-blending pixel kernels")
    case = dict(CASES[name], guide_range=(-0.2, 1.2), seed=len(name))
    (grid, guide, inp, gout), got = _run(harness, tmp_path / "run", case, ROW_MODES[row_mode])

    leaves = [t.clone().requires_grad_() for t in (grid, guide, inp)]
    ref = bilateral_slice_apply_reference(*leaves, case["groups"], case["has_offset"], case["mode"])
    ref_grads = torch.autograd.grad(ref, leaves, gout)
    want = {"out": ref, "grad_grid": ref_grads[0], "grad_guide": ref_grads[1], "grad_input": ref_grads[2]}
    for label, w in want.items():
        w = w.detach().numpy().ravel()
        assert not np.isnan(got[label]).any(), f"{label}: elements left unwritten"
        np.testing.assert_allclose(got[label], w, rtol=1e-9, atol=1e-9, err_msg=label)


@pytest.mark.parametrize("name", sorted(set(CASES) - ROW_BLENDING))
def test_grid_gradient_without_prefetch_gives_the_same_bits(harness, tmp_path, name):
    # The shapes whose rounds cross cell rows, segments and depth passes (and skip rows
    # without pixels): the grid gradient staging its rounds without asynchronous copies
    # sums in the same order as with them. (The row-blending shapes check this below.)
    case = dict(CASES[name], guide_range=(-0.2, 1.2), seed=len(name))
    _, prefetched = _run(harness, tmp_path / "prefetch", case, {})
    _, loaded = _run(harness, tmp_path / "loads", case, {"HARNESS_GRID_PREFETCH": "0"})
    np.testing.assert_array_equal(prefetched["grad_grid"], loaded["grad_grid"])
    assert not np.isnan(loaded["grad_grid"]).any()


@pytest.mark.parametrize("name", sorted(ROW_BLENDING))
def test_row_blending_is_the_path_taken(harness, tmp_path, name):
    # Blending along y first sums in another order: some output bits differ from the
    # per-pixel kernels' where the row-blending kernels ran (the grid gradient sums in the
    # same order with and without its asynchronous copies: same bits).
    case = dict(CASES[name], guide_range=(-0.2, 1.2), seed=len(name))
    _, plain = _run(harness, tmp_path / "plain", case, ROW_MODES["per-pixel"])
    for mode in ("rows", "rows-no-prefetch"):
        _, rows = _run(harness, tmp_path / mode, case, ROW_MODES[mode])
        for label in ("out", "grad_input", "grad_guide"):
            assert not np.array_equal(plain[label], rows[label]), f"{mode}, {label}: the row-blending kernels did not run"
        np.testing.assert_array_equal(plain["grad_grid"], rows["grad_grid"])


# Non-finite values (docs/semantics.md, "Non-finite values"), the cases of
# tests/test_nonfinite.py on each of the kernels' pixel paths: hdrnet's group (3 inputs and
# the offset) takes the row-blending kernels by default ("rows") and the fixed-shape
# per-pixel kernels without them ("per-pixel"); without the offset (K = 3) the generic
# kernels ("generic"); a deep grid (11 bins) the grid gradient's separate depth weights,
# in two passes ("deep"). (path: has_offset, grid bins, launch options)
NONFINITE_PATHS = {"rows": (True, 3, {}), "per-pixel": (True, 3, ROW_MODES["per-pixel"]),
                   "generic": (False, 3, {}), "deep": (True, 11, {})}


def _nonfinite_case(path, mode, change, dtype):
    has_offset, GD, env_vars = NONFINITE_PATHS[path]
    tensors, _ = nonfinite._case(mode, change, "cpu", dtype, shape=(2, 12, GD, 4, 5, 9, 11), has_offset=has_offset)
    return tensors, has_offset, env_vars


def _as_tensors(results, like):
    return [torch.from_numpy(results[label]).view(t.shape) for label, t in zip(("out", "grad_grid", "grad_guide", "grad_input"), like)]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("mode", ["hdrnet", "llt"])
@pytest.mark.parametrize("change", list(nonfinite.CHANGES))
@pytest.mark.parametrize("path", list(NONFINITE_PATHS))
def test_non_finite_values_on_host_reach_the_elements_they_reach_on_the_cpu(harness, tmp_path, path, change, mode, dtype):
    tensors, has_offset, env_vars = _nonfinite_case(path, mode, nonfinite.CHANGES[change], dtype)
    got = _as_tensors(_simulate(harness, tmp_path / "run", tensors, 1, has_offset, mode, env_vars),
                      nonfinite._run("reference", tensors, mode, has_offset))
    want = nonfinite._run("reference", tensors, mode, has_offset)
    nonfinite._same_non_finite(got, want, 1e-9 if dtype == torch.float64 else 1e-4)
    if unavailable_reason("native", "cpu") is None:  # the same masks as the CPU backend's, directly
        native = nonfinite._run("native", tensors, mode, has_offset)
        for name, a, n in zip(("out", "grad_grid", "grad_guide", "grad_input"), got, native):
            assert torch.equal(torch.isnan(a), torch.isnan(n)), f"{name}: NaN at other elements than on the CPU"
            assert torch.equal(a[torch.isinf(a)], n[torch.isinf(n)]), f"{name}: other infinities than on the CPU"


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("path", list(NONFINITE_PATHS))
def test_the_guide_gradient_on_host_is_exactly_zero_where_hdrnet_clamps_the_depth(harness, tmp_path, path, dtype):
    (grid, guide, inp, gout), has_offset, env_vars = _nonfinite_case(path, "hdrnet", lambda *a: None, dtype)
    guide = torch.where(torch.arange(guide.shape[-1]) < 5, -0.4, 1.3).to(dtype).expand_as(guide).contiguous()
    got = _simulate(harness, tmp_path / "run", (grid, guide, inp, gout), 1, has_offset, "hdrnet", env_vars)
    assert np.array_equal(got["grad_guide"], np.zeros_like(got["grad_guide"]))
    assert np.isfinite(got["grad_grid"]).all() and np.abs(got["grad_grid"]).max() > 0


@pytest.mark.parametrize("change, mode", nonfinite.BIG_CASES)
@pytest.mark.parametrize("path", list(NONFINITE_PATHS))
def test_grid_values_near_the_float32_limit_on_host_give_the_references_finite_result(harness, tmp_path, path, change, mode):
    tensors, has_offset, env_vars = _nonfinite_case(path, mode, nonfinite.BIG_VALUES[change], torch.float32)
    want32 = nonfinite._run("reference", tensors, mode, has_offset)
    want64 = nonfinite._run("reference", [t.double() for t in tensors], mode, has_offset)
    got = _as_tensors(_simulate(harness, tmp_path / "run", tensors, 1, has_offset, mode, env_vars), want32)
    nonfinite.same_finite_results(got, want32, want64)
