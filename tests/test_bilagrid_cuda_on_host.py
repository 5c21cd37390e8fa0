"""bilagrid_slice's CUDA kernels (csrc/bilagrid/cuda/bilagrid_kernels.cu) on machines
without a GPU: the kernel file compiled with g++ against the host simulation of the CUDA
subset it uses (host_sim/cuda_host_sim.h: a std::thread per CUDA thread, barriers,
garbage-filled shared memory), run as the launcher runs it (host_sim/bilagrid_harness.cpp),
and compared with the float64 reference (bilateral_slice/_bilagrid_reference.py) and with
the native CPU kernels: the pixel centres and explicit xy, one and several grids, grid
gradients of one and of several runs, partials in shared and in global memory, non-finite
inputs, the same bits twice, grid_index out of range failing the device-side assert.

What the simulation cannot see: races between threads of a warp or block that the
barriers would not order on a card (each partial element has one owning thread, which is
what makes the grid gradient race-free; the simulation runs that code but cannot prove the
ownership), a card's shared-memory limits (the test passes the opt-in limit the launcher
would read), memory coherence, lockstep execution and timing; the device intrinsics of
../geometry.h (the host runs the plain operators). The CUDA tests (tests/test_bilagrid_cuda.py)
cover those on a card."""

import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from bilateral_slice._backends import bilagrid_unavailable_reason

from .bilagrid_helpers import inputs as make_inputs, run

ROOT = Path(__file__).resolve().parents[1]
KERNELS = ROOT / "csrc" / "bilagrid" / "cuda" / "bilagrid_kernels.cu"
SIM = Path(__file__).parent / "host_sim"
CXX = shutil.which("g++")
H100_OPTIN = 232448  # bytes of dynamic shared memory a block may opt in to (sm_90)
SM86_OPTIN = 101376  # sm_86 and sm_89


def _host_source(text):
    """The kernel file as host C++: the simulation's header in place of CUDA's, shared
    memory from the simulation, launches as sim_launch calls."""
    text = text.replace('#include "bilagrid_kernels.cuh"', '#include "cuda/bilagrid_kernels.cuh"')
    shared = "extern __shared__ __align__(16) unsigned char smem_raw[];"
    assert shared in text, "the dynamic shared memory declaration was not found: update _host_source"
    text = text.replace(shared, "unsigned char* smem_raw = sim_shared_memory;")
    text, launches = re.subn(r"(\w+(?:<[^<>;]*>)?)<<<(.*?)>>>\(", r"sim_launch(\1, \2, ", text, flags=re.S)
    assert launches == 5, "the kernel launches were not found: update _host_source"
    return '#include "cuda_host_sim.h"\n#define __CUDACC__\n' + text


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    if CXX is None:
        pytest.skip("no g++ on this machine: the host simulation of the CUDA kernels needs one")
    build = tmp_path_factory.mktemp("bilagrid_cuda_host_sim")
    shim = build / "include"
    shim.mkdir()
    (shim / "cuda_runtime.h").write_text('#include "cuda_host_sim.h"\n')
    (build / "kernels_host.cpp").write_text(_host_source(KERNELS.read_text()))
    exe = build / "harness"
    cmd = [CXX, "-std=c++20", "-O1", "-pthread", "-w", f"-I{shim}", f"-I{SIM}", f"-I{build}",
           f"-I{ROOT / 'csrc' / 'bilagrid'}", str(SIM / "bilagrid_harness.cpp"), "-o", str(exe)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode and "-std=c++20" in done.stderr:
        pytest.skip(f"{CXX} does not support C++20 (std::barrier): {done.stderr[:200]}")
    assert done.returncode == 0, f"the host simulation did not compile:\n{done.stderr[-3000:]}"
    return exe


def _inputs(case, dtype):
    return make_inputs(case, dtype, case["seed"])


def _harness(harness, workdir, case, inputs, shared_limit):
    """The harness on `inputs` in workdir: its completed process."""
    grids, rgb, xy, index, gout = inputs
    workdir.mkdir()
    files = {"grids": grids, "index": index, "rgb": rgb, "grad_out": gout}
    if xy is not None:
        files["xy"] = xy
    for name, t in files.items():
        t.contiguous().numpy().tofile(workdir / name)
    B, P, _ = rgb.shape
    args = ["f32" if rgb.dtype == torch.float32 else "f64", grids.shape[0], case["L"], case["GH"], case["GW"], B, P,
            case["H"], case["W"], int(xy is None), shared_limit]
    return subprocess.run([str(harness), *map(str, args)], cwd=workdir, capture_output=True, text=True)


def _run(harness, workdir, case, inputs, shared_limit):
    """The kernels as the launcher runs them (the grids as the op takes them, grid_index on
    the device): (out, grad_grids, grad_rgb, grad_xy or None), and the grid gradient's plan."""
    grids, rgb, xy, _, _ = inputs
    done = _harness(harness, workdir, case, inputs, shared_limit)
    assert done.returncode == 0, done.stderr
    plan = dict(zip(*[iter(done.stdout.split())] * 2))
    np_dtype = np.float32 if rgb.dtype == torch.float32 else np.float64
    B, P, _ = rgb.shape

    def read(name, shape):
        return torch.from_numpy(np.fromfile(workdir / name, dtype=np_dtype).reshape(shape))

    grad_xy = None if xy is None else read("grad_xy", (B, P, 2))
    return (read("out", (B, P, 3)), read("grad_grids", grids.shape), read("grad_rgb", (B, P, 3)), grad_xy), \
        {k: int(v) for k, v in plan.items()}


# index: each image's grid (grids no image uses get a zero gradient); the grid gradient's
# runs: one an image, or several where an image has more than 4096 pixels; 16x16x8 float64
# partials (196 KB) fit an H100's opt-in limit but not an sm_86's.
CASES = {
    "centres-one-grid": dict(N=1, L=4, GH=5, GW=6, B=1, H=7, W=9, xy="none", index=[0], seed=1),
    "explicit-several-grids": dict(N=3, L=3, GH=4, GW=5, B=3, H=6, W=7, xy="outside", index=[2, 0, 2], seed=2),
    "centres-several-runs": dict(N=2, L=4, GH=6, GW=7, B=2, H=64, W=80, xy="none", index=[1, 1], seed=3),
    "explicit-several-runs-several-grids": dict(N=3, L=5, GH=3, GW=4, B=3, H=50, W=90, xy="inside",
                                                index=[0, 2, 0], seed=4),
    "lib-bilagrid-16x16x8": dict(N=2, L=8, GH=16, GW=16, B=1, H=70, W=75, xy="none", index=[1], seed=5),
    "tiny-grid": dict(N=1, L=1, GH=1, GW=2, B=2, H=3, W=1, xy="outside", index=[0, 0], seed=6),
    "explicit-one-image-a-grid": dict(N=4, L=3, GH=4, GW=5, B=3, H=20, W=30, xy="outside", index=[3, 0, 1],
                                      seed=7),
}
LIMITS = {"shared": H100_OPTIN, "global": 0}


def _check_plan(case, plan, limit):
    # from the shapes only: these cases' runs are 4096 pixels, cut within each image
    runs_per_image = math.ceil(case["H"] * case["W"] / 4096)
    assert plan["runs_per_image"] == runs_per_image and plan["runs"] == case["B"] * runs_per_image, plan
    assert plan["shared"] == int(limit > 0), plan


@pytest.mark.parametrize("where", list(LIMITS))
@pytest.mark.parametrize("name", list(CASES))
def test_bilagrid_cuda_kernels_on_host_match_reference(harness, tmp_path, name, where):
    case = CASES[name]
    inputs = _inputs(case, torch.float64)
    got, plan = _run(harness, tmp_path / "run", case, inputs, LIMITS[where])
    _check_plan(case, plan, LIMITS[where])
    want = run("reference", case, inputs)
    for label, a, b in zip(("out", "grad_grids", "grad_rgb", "grad_xy"), got, want):
        if b is None:
            assert a is None
            continue
        assert not torch.isnan(a).any(), f"{label}: elements left unwritten"
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9, msg=label)


def test_bilagrid_cuda_on_host_partial_in_shared_memory_by_the_cards_limit(harness, tmp_path):
    # 16x16x8 float32 partials (98 KB) and the stage fit sm_86's 99 KB; float64 ones do not.
    case = dict(CASES["lib-bilagrid-16x16x8"], H=4, W=5)  # the choice depends on the grid only
    _, f32 = _run(harness, tmp_path / "f32", case, _inputs(case, torch.float32), SM86_OPTIN)
    _, f64 = _run(harness, tmp_path / "f64", case, _inputs(case, torch.float64), SM86_OPTIN)
    assert f32["shared"] == 1 and f64["shared"] == 0


NATIVE_CPU = pytest.mark.skipif(bilagrid_unavailable_reason("native", "cpu") is not None,
                                reason=f"{bilagrid_unavailable_reason('native', 'cpu')}")


@NATIVE_CPU
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["explicit-several-grids", "centres-several-runs", "centres-one-grid",
                                  "explicit-one-image-a-grid"])
def test_bilagrid_cuda_on_host_pixels_have_the_cpu_kernels_bits(harness, tmp_path, name, dtype):
    # The per-pixel arithmetic is one header (csrc/bilagrid/geometry.h): the output and the
    # rgb and xy gradients equal the native CPU kernels' bit for bit. The grid gradient adds
    # each pixel's terms in the CPU's order within a run; where every grid has at most one
    # image of one run on both (at most 4096 pixels), its sums are the CPU's, bit for bit;
    # elsewhere the runs are cut otherwise (close, not equal, in float32).
    case = CASES[name]
    inputs = _inputs(case, dtype)
    got, plan = _run(harness, tmp_path / "run", case, inputs, H100_OPTIN)
    cpu = run("native", case, inputs)
    same_runs = plan["runs_per_image"] == 1 and len(set(case["index"])) == len(case["index"])
    assert same_runs == (name in ("centres-one-grid", "explicit-one-image-a-grid"))
    for label, a, b in zip(("out", "grad_grids", "grad_rgb", "grad_xy"), got, cpu):
        if b is None:
            continue
        if label == "grad_grids" and not same_runs:
            tol = 1e-12 if dtype == torch.float64 else 1e-4
            torch.testing.assert_close(a, b, rtol=tol, atol=tol, msg=label)
        else:
            assert torch.equal(a, b), label


@pytest.mark.parametrize("where", ["grids", "rgb", "xy", "gout"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("limit", list(LIMITS))
def test_bilagrid_cuda_on_host_non_finite_values_as_the_reference(harness, tmp_path, where, value, limit):
    # As tests/test_bilagrid.py's non-finite test asks of every backend: NaN and +-Inf in
    # each input reach the same elements as on the reference, the rest agree.
    case = dict(CASES["explicit-several-grids"], seed=9)
    grids, rgb, xy, index, gout = _inputs(case, torch.float64)
    g = torch.Generator().manual_seed(10)
    target = {"grids": grids, "rgb": rgb, "xy": xy, "gout": gout}[where].view(-1)
    target[torch.randint(0, target.numel(), (5,), generator=g)] = value
    inputs = (grids, rgb, xy, index, gout)
    got, _ = _run(harness, tmp_path / "run", case, inputs, LIMITS[limit])
    want = run("reference", case, inputs)
    cpu = run("native", case, inputs) if bilagrid_unavailable_reason("native", "cpu") is None else want
    for label, a, b, c in zip(("out", "grad_grids", "grad_rgb", "grad_xy"), got, want, cpu):
        for other in (b, c):
            assert torch.equal(torch.isnan(a), torch.isnan(other)), label
            assert torch.equal(torch.isinf(a), torch.isinf(other)), label
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, equal_nan=True, msg=label)


def test_bilagrid_cuda_on_host_same_bits_twice(harness, tmp_path):
    case = CASES["explicit-several-runs-several-grids"]
    inputs = _inputs(case, torch.float32)
    first, _ = _run(harness, tmp_path / "first", case, inputs, H100_OPTIN)
    again, _ = _run(harness, tmp_path / "again", case, inputs, H100_OPTIN)
    in_global, _ = _run(harness, tmp_path / "global", case, inputs, 0)
    for a, b, c in zip(first, again, in_global):
        if a is not None:
            assert torch.equal(a, b)
            assert torch.equal(a, c)  # the same sums in the same order, wherever the partial lives


@pytest.mark.parametrize("index", [[0, 3], [-1, 0]])
def test_bilagrid_cuda_on_host_grid_index_out_of_range_fails_the_device_assert(harness, tmp_path, index):
    # The launcher reads nothing back from the device: grid_index's range is a device-side
    # assert in the kernels (on a card: "device-side assert triggered" at the next sync).
    case = dict(CASES["explicit-several-grids"], B=2, index=index)
    done = _harness(harness, tmp_path / "run", case, _inputs(case, torch.float64), H100_OPTIN)
    assert done.returncode != 0
    assert "grid_index must lie in [0, N)" in done.stderr, done.stderr[-2000:]
