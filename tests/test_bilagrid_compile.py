"""bilateral_slice.bilagrid under torch.compile(fullgraph=True) (no graph break: grid_idx's
range is checked inside the ops) with eager's bits, per backend; and float16/bfloat16 on the
native CPU kernels: the float32 op on the same values rounded once (bit for bit), within
the half type's rounding of float64."""

import pytest
import torch
import torch.nn.functional as F

from bilateral_slice import bilagrid as bg
from bilateral_slice._backends import bilagrid_unavailable_reason, resolve_backend

from .test_bilagrid import BACKENDS, make, random_grids

NATIVE_SKIP = bilagrid_unavailable_reason("native", "cpu")
needs_native = pytest.mark.skipif(NATIVE_SKIP is not None, reason=NATIVE_SKIP or "")
HALF = [torch.float16, torch.bfloat16]


def _step(backend, explicit):
    """A training step's forward: the slice, an L1 loss and the TV term, as gsplat's."""

    def step(grids, rgb, xy, index, target):
        out = bg.slice(grids, xy if explicit else None, rgb, index, backend=backend)["rgb"]
        return F.l1_loss(out, target) + 10 * bg.total_variation_loss(grids)

    return step


def _inputs(seed=0):
    grids, xy, rgb, index = make(dict(N=3, L=4, GH=5, GW=6, B=2, H=7, W=9, xy="outside", several=True, seed=seed),
                                 torch.float32)
    target = torch.rand(rgb.shape, generator=torch.Generator().manual_seed(seed + 1))
    return grids, rgb, xy, index, target


def _grads(fn, grids, rgb, xy, index, target):
    g, r, x = grids.clone().requires_grad_(), rgb.clone().requires_grad_(), xy.clone().requires_grad_()
    loss = fn(g, r, x, index, target)
    loss.backward()
    return [loss.detach(), g.grad, r.grad, x.grad]


# Every backend with both kinds of xy would double the compile time for little: native
# both, Warp explicit xy, the reference the pixel centres.
STEPS = [pytest.param(p.values[0], e, id=f"{p.values[0]}-{'xy' if e else 'centres'}", marks=p.marks)
         for p in BACKENDS for e in {"native": (False, True), "warp": (True,), "reference": (False,)}[p.values[0]]]


@pytest.mark.parametrize("backend, explicit", STEPS)
def test_compile_fullgraph_step_has_eager_bits(backend, explicit):
    """aot_eager: dynamo's full graph through the fake kernels and the ops' autograd, run by
    the same kernels; the loss and every gradient bit for bit."""
    torch._dynamo.reset()
    step = _step(backend, explicit)
    inputs = _inputs()
    eager = _grads(step, *inputs)
    compiled = _grads(torch.compile(step, fullgraph=True, backend="aot_eager"), *inputs)
    for name, a, b in zip(("loss", "grids", "rgb", "xy"), compiled, eager):
        if b is None:
            assert a is None, name
        else:
            assert torch.equal(a, b), name


@needs_native
def test_compile_inductor_slice_has_eager_bits():
    """inductor on the CPU: the slice (an opaque op there) gives eager's bits, forward and
    backward; the out-of-range index still raises, from the op."""
    torch._dynamo.reset()
    grids, rgb, xy, index, _ = _inputs(3)

    def f(grids, rgb, index):
        return bg.slice(grids, None, rgb, index)["rgb"]

    compiled = torch.compile(f, fullgraph=True)
    g1, g2 = grids.clone().requires_grad_(), grids.clone().requires_grad_()
    eager, out = f(g1, rgb, index), compiled(g2, rgb, index)
    assert torch.equal(out, eager)
    gout = torch.randn(out.shape, generator=torch.Generator().manual_seed(4))
    eager.backward(gout)
    out.backward(gout)
    assert torch.equal(g2.grad, g1.grad)
    with pytest.raises(IndexError, match=r"grid_index must lie in \[0, 3\)"):
        compiled(grids, rgb, torch.tensor([[0], [3]]))


@needs_native
def test_half_types_run_fused():
    for dtype in HALF:
        assert resolve_backend("auto", "cpu", dtype, unavailable=bilagrid_unavailable_reason) == "native"


def _native_grads(dtype, grids, rgb, xy, index, gout):
    g, r = grids.to(dtype, copy=True).requires_grad_(), rgb.to(dtype, copy=True).requires_grad_()
    x = None if xy is None else xy.to(dtype, copy=True).requires_grad_()
    out = bg.slice(g, x, r, index, backend="native")["rgb"]
    out.backward(gout.to(dtype))
    return [out.detach(), g.grad, r.grad, None if x is None else x.grad]


@needs_native
@pytest.mark.parametrize("dtype", HALF, ids=["float16", "bfloat16"])
@pytest.mark.parametrize("explicit", [False, True])
def test_half_is_the_float32_op_rounded_once(dtype, explicit):
    grids, xy, rgb, index = make(dict(N=3, L=5, GH=6, GW=7, B=2, H=40, W=50, xy="outside" if explicit else "none",
                                      several=True, seed=21), torch.float32)
    gout = torch.randn(rgb.shape, generator=torch.Generator().manual_seed(22))
    # the half values, exactly representable in float32 and float64
    grids, rgb, gout = grids.to(dtype).float(), rgb.to(dtype).float(), gout.to(dtype).float()
    xy = None if xy is None else xy.to(dtype).float()
    half = _native_grads(dtype, grids, rgb, xy, index, gout)
    single = _native_grads(torch.float32, grids, rgb, xy, index, gout)
    double = _native_grads(torch.float64, grids, rgb, xy, index, gout)
    eps = torch.finfo(dtype).eps
    for name, h, s, d in zip(("rgb", "grad grids", "grad rgb", "grad xy"), half, single, double):
        if s is None:
            assert h is None
            continue
        assert h.dtype == dtype, name
        assert torch.equal(h, s.to(dtype)), name  # the float32 arithmetic, one rounding
        # within the type's rounding (half an ulp, relative) of float64, plus float32's sums
        torch.testing.assert_close(h.double(), d, rtol=eps / 2 + 1e-5, atol=1e-5 * float(d.abs().max()),
                                   msg=lambda m: f"{name}: {m}")


@needs_native
@pytest.mark.parametrize("dtype", HALF, ids=["float16", "bfloat16"])
def test_half_non_finite_as_float32(dtype):
    grids = random_grids(2, 3, 3, 3, torch.float32).to(dtype)
    rgb = torch.rand(1, 4, 5, 3).to(dtype)
    grids[1, 3, 1, 1, 1] = float("nan")
    rgb[0, 1, 2, 0] = float("inf")
    half = bg.slice(grids, None, rgb, torch.tensor([1]), backend="native")["rgb"]
    single = bg.slice(grids.float(), None, rgb.float(), torch.tensor([1]), backend="native")["rgb"]
    torch.testing.assert_close(half, single.to(dtype), rtol=0, atol=0, equal_nan=True)
    assert torch.isnan(half).any()
