"""Bad input gets a clear error naming the argument; B = 0 gives an empty output."""

import pytest
import torch

from bilateral_slice import BilateralSliceApply, bilateral_slice_apply

from .conftest import FUSED

BACKENDS = ["reference"] + ["native", "warp"]


def _ok(B=2, Cg=12, GD=3, GH=4, GW=4, Cin=3, H=8, W=9, dtype=torch.float32):
    return (torch.randn(B, Cg, GD, GH, GW, dtype=dtype), torch.rand(B, H, W, dtype=dtype),
            torch.randn(B, Cin, H, W, dtype=dtype))


CASES = [
    # (what to change, expected exception, words the message must contain)
    (lambda g, gd, x: (g[0], gd, x), ValueError, ["grid", "5-D"]),
    (lambda g, gd, x: (g, gd[0], x), ValueError, ["guide", "(B, H, W)"]),
    (lambda g, gd, x: (g, gd, x[0]), ValueError, ["input", "4-D"]),
    (lambda g, gd, x: (g, gd, x[:1]), ValueError, ["batch"]),
    (lambda g, gd, x: (g, gd[:, :5], x), ValueError, ["guide", "(2, 8, 9)"]),
    (lambda g, gd, x: (g, gd.double(), x), TypeError, ["dtype", "guide torch.float64"]),
    (lambda g, gd, x: (g, gd, x.to(torch.int32)), TypeError, ["input", "floating"]),
    (lambda g, gd, x: (g.numpy(), gd, x), TypeError, ["grid", "torch.Tensor"]),
    (lambda g, gd, x: (g[:, :11], gd, x), ValueError, ["grid's channel count 11", "multiple"]),
    (lambda g, gd, x: (g, gd, x[:, :, :0]), ValueError, ["guide"]),
    (lambda g, gd, x: (g[:, :, :0], gd, x), ValueError, ["grid", "empty"]),
    (lambda g, gd, x: (g, gd.unsqueeze(1).expand(2, 2, 8, 9), x), ValueError, ["(B, 1, H, W)"]),
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("change, exc, words", CASES)
def test_bad_input_is_named(backend, change, exc, words):
    with pytest.raises(exc) as info:
        bilateral_slice_apply(*change(*_ok()), groups=1, has_offset=True, backend=backend)
    for w in words:
        assert w in str(info.value)


@pytest.mark.parametrize("backend", BACKENDS)
def test_groups_must_divide_input_channels(backend):
    grid, guide, inp = _ok(Cg=12, Cin=4)
    with pytest.raises(ValueError, match="not divisible by groups=3"):
        bilateral_slice_apply(grid, guide, inp, groups=3, backend=backend)
    with pytest.raises(ValueError, match="groups must be a positive int"):
        bilateral_slice_apply(grid, guide, inp, groups=0, backend=backend)


def test_bad_mode_and_offset_type():
    with pytest.raises(ValueError, match="mode must be one of"):
        bilateral_slice_apply(*_ok(), has_offset=True, mode="bilinear")
    with pytest.raises(TypeError, match="has_offset must be a bool"):
        bilateral_slice_apply(*_ok(), has_offset=1)
    with pytest.raises(ValueError, match="mode must be one of"):
        BilateralSliceApply(mode="trilinear")


def test_unknown_backend_says_which_exist():
    with pytest.raises(RuntimeError, match="unknown backend 'fast'.*'native'"):
        bilateral_slice_apply(*_ok(), has_offset=True, backend="fast")


def test_mixed_devices_are_an_error():
    grid, guide, inp = _ok()
    with pytest.raises(ValueError, match="one device"):
        bilateral_slice_apply(grid.to("meta"), guide, inp, has_offset=True)


@pytest.mark.parametrize("backend, device", FUSED)
def test_empty_batch_gives_empty_output(backend, device):
    grid, guide, inp = (t.to(device).requires_grad_() for t in _ok(B=0))
    out = bilateral_slice_apply(grid, guide, inp, has_offset=True, backend=backend)
    assert out.shape == (0, 3, 8, 9)
    out.sum().backward()
    assert grid.grad.shape == grid.shape


def test_native_rejects_half_on_cpu_with_reason():
    pytest.importorskip("bilateral_slice._C")
    with pytest.raises((RuntimeError, TypeError), match="supports .*float32.*not torch.float16"):
        bilateral_slice_apply(*_ok(dtype=torch.float16), has_offset=True, backend="native")


@pytest.mark.parametrize("backend, device", FUSED)
def test_non_contiguous_and_channels_last_inputs(backend, device):
    g = torch.Generator().manual_seed(3)
    grid = torch.randn(2, 3, 4, 4, 12, generator=g, dtype=torch.float64).permute(0, 4, 1, 2, 3)
    guide = torch.rand(2, 9, 8, generator=g, dtype=torch.float64).transpose(1, 2)
    inp = torch.randn(2, 3, 8, 9, generator=g, dtype=torch.float64).contiguous(
        memory_format=torch.channels_last)
    args = [t.to(device) for t in (grid, guide, inp)]
    assert not args[0].is_contiguous() and not args[1].is_contiguous()
    out = bilateral_slice_apply(*args, has_offset=True, backend=backend)
    ref = bilateral_slice_apply(*[t.contiguous() for t in args], has_offset=True, backend="reference")
    torch.testing.assert_close(out, ref)


# The registered ops are public (torch.ops, torch.compile, export): called directly with bad
# input they raise the functional API's errors, and never take the process down. Each call
# runs in a child process, so that a crash fails the test instead of ending the run.
LOW_LEVEL = {
    "input-without-channels": ("torch.randn(1, 12, 3, 4, 4)", "torch.rand(1, 8, 8)", "torch.randn(1, 0, 8, 8)",
                               "input has an empty dimension"),
    "grid-without-depth": ("torch.randn(1, 12, 0, 4, 4)", "torch.rand(1, 8, 8)", "torch.randn(1, 3, 8, 8)",
                           "grid has an empty dimension"),
    "guide-of-another-size": ("torch.randn(1, 12, 3, 4, 4)", "torch.rand(1, 4, 4)", "torch.randn(1, 3, 8, 8)",
                              "guide must be (B, H, W) = (1, 8, 8) to match input"),
    "channels-not-a-multiple": ("torch.randn(1, 11, 3, 4, 4)", "torch.rand(1, 8, 8)", "torch.randn(1, 3, 8, 8)",
                                "grid's channel count 11 must be a multiple"),
}


@pytest.mark.parametrize("op", ["forward", "warp_forward"])
@pytest.mark.parametrize("case", list(LOW_LEVEL))
def test_low_level_ops_raise_the_functional_errors(op, case):
    import subprocess
    import sys

    if op == "forward":
        pytest.importorskip("bilateral_slice._C")
    grid, guide, inp, words = LOW_LEVEL[case]
    code = (f"import torch, bilateral_slice\n"
            f"args = ({grid}, {guide}, {inp}, 1, True, 'hdrnet')\n"
            f"for call in (lambda: torch.ops.bilateral_slice.{op}(*args),\n"
            f"             lambda: bilateral_slice.bilateral_slice_apply(*args, backend='reference')):\n"
            f"    try:\n"
            f"        call()\n"
            f"        print('no error')\n"
            f"    except ValueError as e:\n"
            f"        print('ValueError:', str(e).splitlines()[0])\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, f"the process died (rc {done.returncode}): {done.stderr[-500:]}"
    op_line, api_line = [line for line in done.stdout.splitlines() if line.startswith(("ValueError", "no error"))]
    assert words in op_line and op_line == api_line


@pytest.mark.parametrize("backend", ["native", "warp", "reference", "auto"])
def test_meta_tensors_give_meta_outputs_of_the_right_shape(backend):
    if backend == "native":
        pytest.importorskip("bilateral_slice._C")
    grid, guide, inp = (t.to("meta") for t in _ok())
    out = bilateral_slice_apply(grid, guide, inp, groups=1, has_offset=True, backend=backend)
    assert out.device.type == "meta" and out.shape == (2, 3, 8, 9)


def test_a_bogus_backend_variable_is_named(monkeypatch):
    monkeypatch.setenv("BILATERAL_SLICE_BACKEND", "bogus")
    with pytest.raises(RuntimeError, match=r"\$BILATERAL_SLICE_BACKEND='bogus' is not a backend"):
        bilateral_slice_apply(*_ok(), has_offset=True)
