"""bilateral_slice.bilagrid against lib_bilagrid (nerfstudio 1.1.5's file, when installed,
loaded by path) and against a transcription of its formula (F.grid_sample with
align_corners=True, border padding, then the 3x4 affine): outputs and gradients on
hypothesis-drawn shapes, every input rank, one and several grids, xy=None and explicit xy
inside and outside [0, 1], every backend; float64 gradcheck; the same bits run after run
and for any thread count; non-finite values alike on every backend; a small fit."""

import importlib.util
import math
import os
import sys
import types

import pytest
import torch
import torch.nn.functional as F
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bilateral_slice import BackendUnavailableError
from bilateral_slice import bilagrid as bg
from bilateral_slice._backends import bilagrid_unavailable_reason, resolve_backend

from .conftest import REQUIRED

BACKENDS = []
for _b in ("native", "warp", "reference"):
    _reason = bilagrid_unavailable_reason(_b, "cpu")
    if _reason and _b in REQUIRED:
        raise RuntimeError(f"backend {_b!r} is required here but unavailable: {_reason}")
    BACKENDS.append(pytest.param(_b, id=_b, marks=[pytest.mark.skip(reason=_reason)] if _reason else []))
FUSED = [p for p in BACKENDS if p.values[0] != "reference"]


def _lib_bilagrid():
    """nerfstudio's lib_bilagrid.py, loaded from the installed wheel's file (its tensorly
    import serves only the 4-D CP grid: a stub stands in where tensorly is absent)."""
    spec = importlib.util.find_spec("nerfstudio")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = os.path.join(spec.submodule_search_locations[0], "model_components", "lib_bilagrid.py")
    if not os.path.exists(path):
        return None
    if importlib.util.find_spec("tensorly") is None and "tensorly" not in sys.modules:
        sys.modules["tensorly"] = types.SimpleNamespace(set_backend=lambda name: None)
    mod_spec = importlib.util.spec_from_file_location("nerfstudio_lib_bilagrid", path)
    module = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(module)
    return module


LIB = _lib_bilagrid()
needs_lib = pytest.mark.skipif(LIB is None, reason="nerfstudio is not installed (pip install --no-deps "
                               "nerfstudio==1.1.5: the oracle's lib_bilagrid.py)")


def formula(grids, xy, rgb, grid_index):
    """lib_bilagrid's formula on canonical shapes: rgb (B, P, 3), xy (B, P, 2), grid_index (B,)."""
    gray = (rgb @ torch.tensor([[0.299], [0.587], [0.114]], dtype=rgb.dtype)) * 2 - 1
    xyz = torch.cat([(xy - 0.5) * 2, gray], -1)[:, None, None]  # (B, 1, 1, P, 3)
    A = F.grid_sample(grids[grid_index], xyz, mode="bilinear", align_corners=True, padding_mode="border")
    A = A[:, :, 0, 0].transpose(1, 2).reshape(*rgb.shape[:2], 3, 4)
    return (A[..., :3] @ rgb[..., None])[..., 0] + A[..., 3]


def centres(B, H, W, dtype=torch.float64):
    ys, xs = torch.meshgrid((torch.arange(H, dtype=dtype) + 0.5) / H, (torch.arange(W, dtype=dtype) + 0.5) / W,
                            indexing="ij")
    return torch.stack([xs, ys], -1).expand(B, H, W, 2)


def random_grids(N, L, GH, GW, dtype=torch.float64, seed=0, scale=0.3):
    g = torch.Generator().manual_seed(seed)
    identity = bg.BilateralGrid(N, GW, GH, L).grids.detach().to(dtype)
    return identity + scale * torch.randn(identity.shape, generator=g, dtype=dtype)


@st.composite
def cases(draw):
    return dict(N=draw(st.integers(1, 4)), L=draw(st.integers(1, 5)), GH=draw(st.integers(1, 5)),
                GW=draw(st.integers(1, 5)), B=draw(st.integers(1, 3)), H=draw(st.integers(1, 9)),
                W=draw(st.integers(1, 9)), xy=draw(st.sampled_from(["none", "inside", "outside"])),
                several=draw(st.booleans()), seed=draw(st.integers(0, 2**31 - 1)))


def make(case, dtype=torch.float64):
    g = torch.Generator().manual_seed(case["seed"])
    B, H, W = case["B"], case["H"], case["W"]
    grids = random_grids(case["N"], case["L"], case["GH"], case["GW"], dtype, case["seed"])
    rgb = torch.rand(B, H, W, 3, generator=g, dtype=dtype)
    xy = None
    if case["xy"] != "none":
        xy = torch.rand(B, H, W, 2, generator=g, dtype=dtype)
        if case["xy"] == "outside":
            xy = xy * 1.8 - 0.4
    index = (torch.randint(0, case["N"], (B, 1), generator=g) if case["several"]
             else torch.full((B, 1), case["N"] - 1))
    return grids, xy, rgb, index


def run(backend, grids, xy, rgb, index, need_xy=True):
    grids = grids.clone().requires_grad_()
    rgb = rgb.clone().requires_grad_()
    xy = None if xy is None else xy.clone().requires_grad_(need_xy)
    out = bg.slice(grids, xy, rgb, index, backend=backend)["rgb"]
    gout = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).reshape(out.shape)
    out.backward(gout)
    return out.detach(), grids.grad, rgb.grad, None if xy is None or not need_xy else xy.grad


def run_formula(grids, xy, rgb, index):
    B, H, W, _ = rgb.shape
    grids = grids.clone().requires_grad_()
    rgb = rgb.clone().requires_grad_()
    xy_full = (centres(B, H, W, rgb.dtype) if xy is None else xy).clone().requires_grad_(xy is not None)
    out = formula(grids, xy_full.reshape(B, -1, 2), rgb.reshape(B, -1, 3), index.reshape(B, -1)[:, 0])
    out = out.reshape(rgb.shape)
    out.backward(torch.linspace(-1, 1, out.numel(), dtype=out.dtype).reshape(out.shape))
    return out.detach(), grids.grad, rgb.grad, None if xy is None else xy_full.grad


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=cases())
def test_matches_the_formula_on_drawn_shapes(backend, case):
    grids, xy, rgb, index = make(case)
    got, want = run(backend, grids, xy, rgb, index), run_formula(grids, xy, rgb, index)
    for name, a, b in zip(("rgb", "grad grids", "grad rgb", "grad xy"), got, want):
        if b is None:
            assert a is None
            continue
        # grid_sample's gradient in the coordinates is one-sided at the cells' integer
        # positions (as ours); drawn coordinates do not land on them.
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9, msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("rank", [2, 3, 4])
@pytest.mark.parametrize("several", [False, True])
def test_every_input_rank_as_lib_bilagrid_formula(backend, rank, several):
    B, N = 3, 4
    grids = random_grids(N, 4, 5, 6)
    g = torch.Generator().manual_seed(rank)
    inner = {2: (), 3: (7,), 4: (5, 6)}[rank]
    rgb = torch.rand(B, *inner, 3, generator=g, dtype=torch.float64)
    xy = torch.rand(B, *inner, 2, generator=g, dtype=torch.float64)
    index = torch.tensor([3, 0, 3] if several else [2, 2, 2]).reshape(B, *[1] * (rank - 1))
    out = bg.slice(grids, xy, rgb, index, backend=backend)["rgb"]
    want = formula(grids, xy.reshape(B, -1, 2), rgb.reshape(B, -1, 3), index.reshape(B, -1)[:, 0])
    torch.testing.assert_close(out, want.reshape(rgb.shape), rtol=1e-10, atol=1e-10)


@needs_lib
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("rank", [2, 3, 4])
@pytest.mark.parametrize("several", [False, True])
@pytest.mark.parametrize("where", ["inside", "outside"])
def test_matches_nerfstudio_lib_bilagrid(backend, rank, several, where):
    """Their slice and ours on the same grids (float32, as their module holds them)."""
    B, N = 4, 5
    theirs = LIB.BilateralGrid(N, 6, 5, 4)
    with torch.no_grad():
        theirs.grids.add_(0.2 * torch.randn(theirs.grids.shape, generator=torch.Generator().manual_seed(1)))
    ours = bg.BilateralGrid(N, 6, 5, 4)
    ours.load_state_dict(theirs.state_dict())
    g = torch.Generator().manual_seed(rank)
    inner = {2: (), 3: (9,), 4: (6, 7)}[rank]
    rgb = torch.rand(B, *inner, 3, generator=g)
    xy = torch.rand(B, *inner, 2, generator=g)
    if where == "outside":
        xy = xy * 1.6 - 0.3
    index = (torch.tensor([4, 0, 2, 4]) if several else torch.tensor([3] * B)).reshape(B, *[1] * (rank - 1))
    r1, r2 = rgb.clone().requires_grad_(), rgb.clone().requires_grad_()
    x1, x2 = xy.clone().requires_grad_(), xy.clone().requires_grad_()
    want = LIB.slice(theirs, x1, r1, index)
    got = bg.slice(ours, x2, r2, index, return_affine_mats=True, backend=backend)
    torch.testing.assert_close(got["rgb"], want["rgb"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got["rgb_affine_mats"], want["rgb_affine_mats"], rtol=1e-5, atol=1e-5)
    gout = torch.randn(want["rgb"].shape, generator=g)
    (want["rgb"] * gout).sum().backward()
    (got["rgb"] * gout).sum().backward()
    torch.testing.assert_close(ours.grids.grad, theirs.grids.grad, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(r2.grad, r1.grad, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(x2.grad, x1.grad, rtol=1e-4, atol=1e-4)


@needs_lib
def test_module_api_as_nerfstudio():
    theirs, ours = LIB.BilateralGrid(7, 12, 10, 6), bg.BilateralGrid(7, 12, 10, 6)
    assert torch.equal(ours.grids, theirs.grids) and ours.grids.shape == (7, 12, 6, 10, 12)
    assert isinstance(ours.grids, torch.nn.Parameter)
    with torch.no_grad():
        theirs.grids.add_(torch.randn(theirs.grids.shape, generator=torch.Generator().manual_seed(0)))
    ours.load_state_dict(theirs.state_dict())
    torch.testing.assert_close(ours.tv_loss(), theirs.tv_loss())
    x = torch.randn(3, 4, 5, 6, 7, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(bg.total_variation_loss(x), LIB.total_variation_loss(x))
    rgb, xy = torch.rand(2, 5, 6, 3), torch.rand(2, 5, 6, 2)
    idx = torch.tensor([[1], [4]])
    torch.testing.assert_close(ours(xy, rgb, idx[:, 0]), theirs(xy, rgb, idx[:, 0]))
    torch.testing.assert_close(bg.rgb2gray(rgb), theirs.rgb2gray(rgb))
    mats = torch.randn(2, 5, 6, 3, 4)
    torch.testing.assert_close(bg.color_affine_transform(mats, rgb), LIB.color_affine_transform(mats, rgb))


def test_pixel_centres_are_xy_none():
    grids, _, rgb, index = make(dict(N=3, L=4, GH=5, GW=6, B=2, H=7, W=9, xy="none", several=True, seed=3))
    for backend in [p.values[0] for p in BACKENDS if not p.marks]:
        a = bg.slice(grids, None, rgb, index, backend=backend)["rgb"]
        b = bg.slice(grids, centres(2, 7, 9), rgb, index, backend=backend)["rgb"]
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("backend", FUSED)
@pytest.mark.parametrize("explicit", [False, True])
def test_gradcheck_float64(backend, explicit):
    grids, xy, rgb, index = make(dict(N=2, L=3, GH=3, GW=4, B=2, H=3, W=4, xy="inside" if explicit else "none",
                                      several=True, seed=5))
    inputs = [grids.requires_grad_(), rgb.requires_grad_()] + ([xy.requires_grad_()] if explicit else [])

    def f(g, r, *x):
        return bg.slice(g, x[0] if x else None, r, index, backend=backend)["rgb"]

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-7)


def test_reference_has_second_derivatives():
    grids, xy, rgb, index = make(dict(N=1, L=3, GH=3, GW=3, B=1, H=2, W=3, xy="inside", several=False, seed=6))
    inputs = [grids.requires_grad_(), rgb.requires_grad_(), xy.requires_grad_()]
    assert torch.autograd.gradgradcheck(lambda g, r, x: bg.slice(g, x, r, index, backend="reference")["rgb"],
                                        inputs, eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("backend", FUSED)
def test_fused_second_derivatives_raise(backend):
    grids, xy, rgb, index = make(dict(N=1, L=3, GH=3, GW=3, B=1, H=2, W=3, xy="none", several=False, seed=6))
    g = grids.requires_grad_()
    out = bg.slice(g, None, rgb, index, backend=backend)["rgb"]
    (grad,) = torch.autograd.grad(out.square().sum(), g, create_graph=True)
    with pytest.raises(RuntimeError, match="second derivatives"):
        grad.sum().backward()


def _big_case(dtype=torch.float32):
    # 2 x 300 x 200 pixels: several work items per grid in the grid gradient.
    g = torch.Generator().manual_seed(7)
    grids = random_grids(3, 8, 16, 16, dtype, 7)
    return grids, torch.rand(2, 300, 200, 3, generator=g, dtype=dtype), torch.tensor([[2], [2]])


@pytest.mark.parametrize("backend", FUSED)
def test_same_bits_run_after_run(backend):
    grids, rgb, index = _big_case()
    xy = torch.rand(2, 300, 200, 2, generator=torch.Generator().manual_seed(8)) * 1.2 - 0.1
    first = run(backend, grids, xy, rgb, index)
    for _ in range(2):
        again = run(backend, grids, xy, rgb, index)
        assert all(torch.equal(a, b) for a, b in zip(first, again))


def test_native_bits_do_not_depend_on_the_thread_count():
    if bilagrid_unavailable_reason("native", "cpu"):
        pytest.skip(bilagrid_unavailable_reason("native", "cpu"))
    grids, rgb, index = _big_case()
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = run("native", grids, None, rgb, index)
        torch.set_num_threads(max(3, threads))
        many = run("native", grids, None, rgb, index)
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(a, b) for a, b in zip(one, many) if a is not None)


@pytest.mark.parametrize("backend", FUSED)
def test_backends_agree_with_the_reference_on_a_large_image(backend):
    grids, rgb, index = _big_case(torch.float64)
    got, want = run(backend, grids, None, rgb, index), run("reference", grids, None, rgb, index)
    for a, b in zip(got, want):
        if b is not None:
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("backend", FUSED)
@pytest.mark.parametrize("where", ["grids", "rgb", "xy", "gout"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_values_alike_on_every_backend(backend, where, value):
    grids, xy, rgb, index = make(dict(N=2, L=4, GH=4, GW=5, B=2, H=6, W=7, xy="outside", several=True, seed=9))
    g = torch.Generator().manual_seed(10)
    target = {"grids": grids, "rgb": rgb, "xy": xy}.get(where)
    gout = torch.randn(rgb.shape, generator=g, dtype=rgb.dtype)
    for t in [gout if where == "gout" else target]:
        flat = t.view(-1)
        flat[torch.randint(0, flat.numel(), (5,), generator=g)] = value

    def go(b):
        gr, r, x = grids.clone().requires_grad_(), rgb.clone().requires_grad_(), xy.clone().requires_grad_()
        out = bg.slice(gr, x, r, index, backend=b)["rgb"]
        out.backward(gout)
        return out.detach(), gr.grad, r.grad, x.grad

    for a, b in zip(go(backend), go("reference")):
        assert torch.equal(torch.isnan(a), torch.isnan(b))
        assert torch.equal(torch.isinf(a), torch.isinf(b))
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, equal_nan=True)


def test_errors_name_the_argument():
    grids = random_grids(2, 4, 4, 4, torch.float32)
    rgb = torch.rand(1, 5, 6, 3)
    with pytest.raises(ValueError, match="rgb must be"):
        bg.slice(grids, None, torch.rand(5, 4), torch.tensor([0]))
    with pytest.raises(ValueError, match=r"xy=None .* needs rgb of shape \(B, H, W, 3\)"):
        bg.slice(grids, None, torch.rand(2, 5, 3), torch.tensor([0]))
    with pytest.raises(ValueError, match="xy must be"):
        bg.slice(grids, torch.rand(1, 5, 2), rgb, torch.tensor([0]))
    for backend in [p.values[0] for p in BACKENDS if not p.marks]:  # checked inside each op
        with pytest.raises(IndexError, match=r"grid_index must lie in \[0, 2\)"):
            bg.slice(grids, None, rgb, torch.tensor([2]), backend=backend)
        with pytest.raises(IndexError, match=r"grid_index must lie in \[0, 2\)"):
            bg.slice(grids, None, rgb, torch.tensor([-1]), backend=backend)
    with pytest.raises(TypeError, match="grid_idx must hold integers"):
        bg.slice(grids, None, rgb, torch.tensor([0.0]))
    with pytest.raises(TypeError, match="rgb is torch.float64 but the grids are torch.float32"):
        bg.slice(grids, None, rgb.double(), torch.tensor([0]))
    with pytest.raises(ValueError, match="grid_idx must be one index or"):
        bg.slice(grids, None, torch.rand(3, 2, 2, 3), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="BilateralGrid: grid_W must be a positive int"):
        bg.BilateralGrid(2, grid_W=0)
    with pytest.raises(BackendUnavailableError, match="native CUDA kernel supports"):
        resolve_backend("native", "cuda", torch.float16, unavailable=bilagrid_unavailable_reason)


@pytest.mark.skipif(bilagrid_unavailable_reason("native", "cpu") is not None, reason="no native CPU kernels")
def test_native_op_checks_its_arguments():
    op = torch.ops.bilateral_slice.bilagrid_forward
    grids, rgb = random_grids(2, 4, 4, 4, torch.float32), torch.rand(1, 30, 3)
    with pytest.raises(IndexError, match=r"grid_index must lie in \[0, 2\)"):
        op(grids, rgb, rgb.new_empty(0), torch.tensor([5]), 5, 6)
    with pytest.raises(ValueError, match="height \\* width"):
        op(grids, rgb, rgb.new_empty(0), torch.tensor([0]), 4, 6)
    with pytest.raises(TypeError, match="float32, float64, float16 and bfloat16"):
        op(grids.int(), rgb.int(), rgb.new_empty(0), torch.tensor([0]), 5, 6)
    with pytest.raises(ValueError, match="no xy was given"):
        torch.ops.bilateral_slice.bilagrid_backward(rgb, grids, rgb, rgb.new_empty(0), torch.tensor([0]), 5, 6,
                                                    [False, False, True])


def _psnr(a, b):
    return float(-10 * torch.log10(((a - b) ** 2).mean()))


def _fit(slice_fn, images, reference, steps=150):
    grids = bg.BilateralGrid(len(images), 8, 8, 4)
    opt = torch.optim.Adam(grids.parameters(), lr=2e-2)
    index = torch.arange(len(images))[:, None]
    for _ in range(steps):
        out = slice_fn(grids, images, index)
        loss = F.mse_loss(out, reference.expand_as(out)) + 10 * grids.tv_loss()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return _psnr(slice_fn(grids, images, index), reference.expand(len(images), -1, -1, -1))


def test_fit_recovers_the_reference_as_the_grid_sample_version():
    """Images with per-image exposure and tint shifts of a reference: fitting the grids with
    Adam and the TV loss recovers it, as well as the grid_sample formula does."""
    g = torch.Generator().manual_seed(0)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, 48), torch.linspace(0, 1, 64), indexing="ij")
    reference = torch.stack([xx, yy, 0.5 + 0.4 * torch.sin(6 * xx * yy)], -1)[None].clamp(0, 1)
    gains = 0.6 + 0.8 * torch.rand(4, 1, 1, 3, generator=g)
    images = (reference * gains + 0.1 * torch.rand(4, 1, 1, 3, generator=g) - 0.05).clamp(0, 1)
    before = _psnr(images, reference.expand_as(images))
    ours = _fit(lambda m, x, i: bg.slice(m, None, x, i)["rgb"], images, reference)
    xy = centres(4, 48, 64, torch.float32)
    theirs = _fit(lambda m, x, i: formula(m.grids, xy.reshape(4, -1, 2), x.reshape(4, -1, 3),
                                          i[:, 0]).reshape(x.shape), images, reference)
    assert ours > before + 10, (before, ours)
    assert abs(ours - theirs) < 0.1, (ours, theirs)


@pytest.mark.parametrize("backend", FUSED)
@pytest.mark.parametrize("explicit", [False, True])
def test_opcheck(backend, explicit):
    ops = bg.ops
    fwd, bwd = ((ops.native_forward, ops.native_backward) if backend == "native"
                else (ops.warp_forward, ops.warp_backward))
    grids, xy, rgb, index = make(dict(N=2, L=3, GH=3, GW=4, B=2, H=3, W=4, xy="inside", several=True, seed=11))
    xy_c = xy.reshape(2, -1, 2) if explicit else rgb.new_empty(0)
    args = (grids.requires_grad_(), rgb.reshape(2, -1, 3).requires_grad_(), xy_c.requires_grad_(explicit),
            index[:, 0].contiguous(), 0 if explicit else 3, 0 if explicit else 4)
    torch.library.opcheck(fwd, args)
    gout = torch.randn(2, 12, 3, dtype=torch.float64)
    plain = [a.detach() for a in args[:3]]
    torch.library.opcheck(bwd, (gout, *plain, *args[3:], [True, True, explicit]),
                          test_utils=("test_schema", "test_faketensor"))


@pytest.mark.parametrize("backend", [p for p in FUSED if p.values[0] == "warp"])
def test_warp_kernels_of_both_ops_in_one_process(backend):
    # Both ops' Warp kernels are resolved per dtype once and cached: a kernel of one op must
    # never be taken for the other's of the same name, whichever runs first.
    from bilateral_slice import bilateral_slice_apply

    grids, xy, rgb, index = make(dict(N=1, L=3, GH=3, GW=4, B=1, H=5, W=6, xy="none", several=False, seed=12))
    for _ in range(2):
        g = torch.rand(1, 12, 3, 4, 4, dtype=torch.float64)
        bilateral_slice_apply(g, torch.rand(1, 5, 6, dtype=torch.float64), torch.rand(1, 3, 5, 6, dtype=torch.float64),
                              1, True, "hdrnet", "warp")
        got = bg.slice(grids, None, rgb, index, backend=backend)["rgb"]
        torch.testing.assert_close(got, bg.slice(grids, None, rgb, index, backend="reference")["rgb"])


def test_empty_batch_and_their_module():
    grids = random_grids(2, 3, 3, 3)
    out = bg.slice(grids, None, torch.rand(0, 4, 5, 3, dtype=torch.float64), torch.zeros(0, 1, dtype=torch.long))
    assert out["rgb"].shape == (0, 4, 5, 3)
    if LIB is not None:  # lib_bilagrid's own BilateralGrid module slices too (its .grids)
        theirs = LIB.BilateralGrid(2, 3, 3, 3).double()
        rgb = torch.rand(1, 4, 5, 3, dtype=torch.float64)
        torch.testing.assert_close(bg.slice(theirs, None, rgb, torch.tensor(1))["rgb"],
                                   bg.slice(theirs.grids, None, rgb, torch.tensor(1))["rgb"])
