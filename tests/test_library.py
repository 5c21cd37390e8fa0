"""torch.library integration: opcheck, torch.compile without graph breaks, autocast."""

import pytest
import torch

from bilateral_slice import BilateralSliceApply, ops

from .conftest import NATIVE, WARP


def _samples(device, dtype=torch.float32):
    g = torch.Generator().manual_seed(0)
    out = []
    for groups, kin, kout, off, mode in [(1, 3, 3, True, "hdrnet"), (4, 2, 2, False, "llt")]:
        K = kin + int(off)
        grid = torch.randn(2, groups * kout * K, 3, 4, 5, generator=g, dtype=dtype)
        guide = torch.rand(2, 9, 11, generator=g, dtype=dtype)
        inp = torch.randn(2, groups * kin, 9, 11, generator=g, dtype=dtype)
        for requires_grad in (False, True):
            args = [t.to(device).requires_grad_(requires_grad) for t in (grid, guide, inp)]
            out.append((*args, groups, off, mode))
    return out


def _forward_op(backend):
    return ops.native_forward if backend == "native" else ops.warp_forward


@pytest.mark.parametrize("backend, device", NATIVE + WARP)
def test_opcheck(backend, device):
    for args in _samples(device):
        torch.library.opcheck(_forward_op(backend), args)


@pytest.mark.parametrize("backend, device", NATIVE + WARP)
def test_opcheck_backward_op(backend, device):
    op = ops.native_backward if backend == "native" else ops.warp_backward
    for grid, guide, inp, groups, off, mode in _samples(device)[:2]:
        gout = torch.randn(2, grid.shape[1] // (inp.shape[1] // groups + int(off)), 9, 11,
                           device=device)
        for mask in ([True, True, True], [False, True, False]):
            torch.library.opcheck(op, (gout, grid, guide, inp, groups, off, mode, mask),
                                  test_utils=("test_schema", "test_faketensor"))


class _Net(torch.nn.Module):
    def __init__(self, backend):
        super().__init__()
        self.conv = torch.nn.Conv2d(4, 4, 3, padding=1)
        self.slice = BilateralSliceApply(groups=2, mode="llt", backend=backend)

    def forward(self, grid, guide, x):
        return self.slice(grid, torch.sigmoid(guide), self.conv(x)).relu()


@pytest.mark.parametrize("backend, device", NATIVE + WARP)
def test_compile_fullgraph(backend, device):
    torch._dynamo.reset()
    net = _Net(backend).to(device)
    grid = torch.randn(2, 8, 3, 4, 4, device=device, requires_grad=True)
    guide = torch.randn(2, 12, 10, device=device)
    x = torch.randn(2, 4, 12, 10, device=device)
    eager = net(grid, guide, x)
    compiled = torch.compile(net, fullgraph=True)(grid, guide, x)
    torch.testing.assert_close(compiled, eager)
    (g_eager,) = torch.autograd.grad(eager.sum(), grid)
    (g_compiled,) = torch.autograd.grad(compiled.sum(), grid)
    torch.testing.assert_close(g_compiled, g_eager)


@pytest.mark.parametrize("backend, device", NATIVE + WARP)
def test_autocast_mixed_dtypes(backend, device):
    # As a model under autocast hands them over: the grid from a conv, in low precision.
    low = torch.float16 if device == "cuda" else torch.bfloat16
    grid = torch.randn(1, 12, 4, 4, 4, device=device, dtype=low)
    guide = torch.rand(1, 16, 16, device=device)
    inp = torch.randn(1, 3, 16, 16, device=device)
    with torch.autocast(device, dtype=low):
        out = BilateralSliceApply(has_offset=True, backend=backend)(grid, guide, inp)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
