"""bilagrid_slice's native CUDA kernels (csrc/bilagrid/cuda) on a card: the float64
reference on the pixel centres and explicit xy, one and several grids, grid gradients of
one and of several runs (lib_bilagrid's 16x16x8 grids in shared memory); the native CPU
kernels' bits for the output and the rgb and xy gradients (the same per-pixel arithmetic,
csrc/bilagrid/geometry.h); the same bits run after run; float64 gradcheck; non-finite
values as on the reference; grid_index out of range a device-side assert (no host sync).
Skipped where no GPU is visible (CI); the host simulation of the same kernels is
tests/test_bilagrid_cuda_on_host.py."""

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bilateral_slice import bilagrid as bg
from bilateral_slice._backends import bilagrid_unavailable_reason, resolve_backend

from .bilagrid_helpers import inputs as make_inputs, run
from .conftest import NO_CUDA, REQUIRED


def _skip_reason():
    if not torch.cuda.is_available():
        return NO_CUDA
    reason = bilagrid_unavailable_reason("native", "cuda")
    if reason and "native" in REQUIRED:
        raise RuntimeError(f"backend 'native' is required here but unavailable on CUDA: {reason}")
    return reason


SKIP = _skip_reason()
pytestmark = pytest.mark.skipif(SKIP is not None, reason=str(SKIP))

CASES = {
    "centres-one-grid": dict(N=1, L=4, GH=5, GW=6, B=1, H=7, W=9, xy="none", index=[0]),
    "explicit-several-grids": dict(N=3, L=3, GH=4, GW=5, B=3, H=6, W=7, xy="outside", index=[2, 0, 2]),
    "centres-several-runs": dict(N=2, L=4, GH=6, GW=7, B=2, H=64, W=80, xy="none", index=[1, 1]),
    "explicit-several-runs": dict(N=3, L=5, GH=3, GW=4, B=3, H=50, W=90, xy="inside", index=[0, 2, 0]),
    "lib-bilagrid-16x16x8": dict(N=4, L=8, GH=16, GW=16, B=2, H=300, W=200, xy="none", index=[3, 3]),
}


def _inputs(case, dtype, seed=0, device="cuda"):
    return make_inputs(case, dtype, seed, device)


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-9), (torch.float32, 1e-4)])
@pytest.mark.parametrize("name", list(CASES))
def test_cuda_native_bilagrid_matches_reference(name, dtype, tol):
    case = CASES[name]
    inputs = _inputs(case, dtype)
    got = run("native", case, inputs)
    want = run("reference", case, tuple(None if t is None else t.double() if t.is_floating_point() else t
                                         for t in inputs))
    for label, a, b in zip(("out", "grad_grids", "grad_rgb", "grad_xy"), got, want):
        if b is None:
            continue
        assert a.dtype == dtype and a.device.type == "cuda", label
        scale = max(1.0, b.abs().max().item())
        torch.testing.assert_close(a.double(), b, rtol=tol, atol=tol * scale, msg=label)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["centres-one-grid", "explicit-several-grids", "centres-several-runs",
                                  "lib-bilagrid-16x16x8"])
def test_cuda_native_bilagrid_pixels_have_the_cpu_kernels_bits(name, dtype):
    # One header computes a pixel on both backends, with the device's correctly rounded
    # intrinsics (no fused multiply-adds): the output and the rgb and xy gradients are the
    # native CPU kernels' bits; so is the grid gradient where each grid has one image of one
    # run (at most 4096 pixels) on both, else it adds its runs in another split.
    case = CASES[name]
    got = run("native", case, _inputs(case, dtype))
    cpu = run("native", case, _inputs(case, dtype, device="cpu"))
    same_runs = name == "centres-one-grid"
    for label, a, b in zip(("out", "grad_grids", "grad_rgb", "grad_xy"), got, cpu):
        if b is None:
            continue
        if label == "grad_grids" and not same_runs:
            torch.testing.assert_close(a.cpu(), b, rtol=1e-4 if dtype == torch.float32 else 1e-12,
                                       atol=1e-4 if dtype == torch.float32 else 1e-12, msg=label)
        else:
            assert torch.equal(a.cpu(), b), label


@pytest.mark.parametrize("name", ["explicit-several-runs", "lib-bilagrid-16x16x8"])
def test_cuda_native_bilagrid_same_bits_run_afterrun(name):
    case = CASES[name]
    inputs = _inputs(case, torch.float32)
    first = run("native", case, inputs)
    for _ in range(3):
        again = run("native", case, inputs)
        for a, b in zip(first, again):
            assert (a is None and b is None) or torch.equal(a, b)


@pytest.mark.parametrize("explicit", [False, True])
def test_cuda_native_bilagrid_gradcheck_float64(explicit):
    case = dict(N=2, L=3, GH=3, GW=4, B=2, H=3, W=4, xy="inside" if explicit else "none", index=[1, 0])
    grids, rgb, xy, index, _ = _inputs(case, torch.float64, seed=5)
    leaves = [grids.requires_grad_(), rgb.requires_grad_()] + ([xy.requires_grad_()] if explicit else [])

    def f(g, r, *x):
        return bg.bilagrid_slice(g, r, index, x[0] if x else None, *((0, 0) if explicit else (3, 4)),
                                 backend="native")

    assert torch.autograd.gradcheck(f, leaves, eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("where", ["grids", "rgb", "xy", "gout"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_cuda_native_bilagrid_nonfinite_values_as_the_reference(where, value):
    case = CASES["explicit-several-grids"]
    grids, rgb, xy, index, gout = _inputs(case, torch.float64, seed=9, device="cpu")
    g = torch.Generator().manual_seed(10)
    target = {"grids": grids, "rgb": rgb, "xy": xy, "gout": gout}[where].view(-1)
    target[torch.randint(0, target.numel(), (5,), generator=g)] = value
    got = run("native", case, tuple(t.cuda() for t in (grids, rgb, xy, index, gout)))
    want = run("reference", case, (grids, rgb, xy, index, gout))
    for label, a, b in zip(("out", "grad_grids", "grad_rgb", "grad_xy"), got, want):
        a = a.cpu()
        assert torch.equal(torch.isnan(a), torch.isnan(b)), label
        assert torch.equal(torch.isinf(a), torch.isinf(b)), label
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, equal_nan=True, msg=label)


def test_cuda_native_bilagrid_errors_and_empty_batch():
    grids, rgb, _, index, _ = _inputs(CASES["centres-one-grid"], torch.float32)
    with pytest.raises(TypeError, match="native CUDA kernel supports float32 and float64"):
        torch.ops.bilateral_slice.bilagrid_forward(grids.half(), rgb.half(), rgb.new_empty(0).half(), index, 7, 9)
    with pytest.raises(ValueError, match="all on one device"):
        torch.ops.bilateral_slice.bilagrid_forward(grids, rgb, rgb.new_empty(0), index.cpu(), 7, 9)
    out = bg.bilagrid_slice(grids, rgb[:0], index[:0], None, 7, 9, backend="native")
    assert out.shape == (0, 63, 3) and out.is_cuda


@pytest.mark.parametrize("bad", [2, -1])
def test_cuda_native_bilagrid_grid_index_out_of_range_is_a_device_side_assert(bad):
    # Checked on the device, without a host sync: the error comes at the next synchronising
    # call and leaves the CUDA context unusable, so it runs in a child process.
    code = ("import torch\nfrom bilateral_slice import bilagrid as bg\n"
            "g = torch.zeros(2, 12, 2, 2, 2, device='cuda'); rgb = torch.rand(1, 6, 3, device='cuda')\n"
            f"bg.bilagrid_slice(g, rgb, torch.tensor([{bad}], device='cuda'), None, 2, 3, backend='native')\n"
            "torch.cuda.synchronize()\n")
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, env=env,
                          timeout=300)
    assert done.returncode != 0
    assert "device-side assert" in done.stderr, done.stderr[-2000:]


@pytest.mark.parametrize("explicit", [False, True])
def test_cuda_native_bilagrid_opcheck(explicit):
    from bilateral_slice import _bilagrid_ops as ops

    case = dict(N=2, L=3, GH=3, GW=4, B=2, H=3, W=4, xy="inside", index=[1, 0])
    grids, rgb, xy, index, gout = _inputs(case, torch.float64, seed=11)
    xy_c = xy if explicit else rgb.new_empty(0)
    args = (grids.requires_grad_(), rgb.requires_grad_(), xy_c.requires_grad_(explicit), index,
            0 if explicit else 3, 0 if explicit else 4)
    torch.library.opcheck(ops.native_forward, args)
    plain = [a.detach() for a in args[:3]]
    torch.library.opcheck(ops.native_backward, (gout, *plain, *args[3:], [True, True, explicit]),
                          test_utils=("test_schema", "test_faketensor"))


def test_cuda_auto_takes_the_native_kernels_a_card_has_measured():
    # bilateral_slice/_measured.py lists bilagrid's native CUDA kernels as measured (fb006e6,
    # H200): "auto" takes them on CUDA tensors, with the reference's results.
    assert resolve_backend("auto", "cuda", torch.float32, unavailable=bilagrid_unavailable_reason,
                           op="bilagrid_slice") == "native"
    grids, rgb, _, index, _ = _inputs(CASES["centres-one-grid"], torch.float32)
    got = bg.bilagrid_slice(grids, rgb, index, None, 7, 9, backend="auto")
    torch.testing.assert_close(got, bg.bilagrid_slice(grids, rgb, index, None, 7, 9, backend="reference"))
