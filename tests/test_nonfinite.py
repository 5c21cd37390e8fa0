"""Non-finite values follow one rule on every backend (docs/semantics.md, "Non-finite
values"): NaN or Inf in the guide, the grid or the input reach exactly the same outputs and
gradients on the fused backends as on the reference; and second derivatives raise where a
backend does not provide them, never returning zeros."""

import pytest
import torch

from bilateral_slice import bilateral_slice_apply

from .conftest import FUSED

NAN, INF = float("nan"), float("inf")


def _case(mode, change, device, dtype=torch.float64, shape=(2, 12, 3, 4, 5, 9, 11), has_offset=True):
    """(grid, guide, input, output gradient) with `change` applied, and the mode; one group
    of 3 inputs and 3 outputs with the offset (4 outputs without it)."""
    B, Cg, GD, GH, GW, H, W = shape
    g = torch.Generator().manual_seed(7)
    grid = torch.randn(B, Cg, GD, GH, GW, generator=g, dtype=torch.float64)
    guide = torch.rand(B, H, W, generator=g, dtype=torch.float64) * 1.4 - 0.2
    inp = torch.randn(B, 3, H, W, generator=g, dtype=torch.float64)
    gout = torch.randn(B, Cg // (4 if has_offset else 3), H, W, generator=g, dtype=torch.float64)
    change(grid, guide, inp, gout)
    return [t.to(device, dtype) for t in (grid, guide, inp, gout)], mode


def _nan_guide(grid, guide, inp, gout):
    guide[0, 2, 3] = guide[1, 0, 0] = guide[1, 8, 10] = NAN


def _nan_grid(grid, guide, inp, gout):
    grid[0, 5, 0, 1, 2] = grid[0, 1, 2, 3, 4] = grid[1, 2, 0, 0, 0] = NAN


def _inf_grid(grid, guide, inp, gout):
    grid[0, 3, 1, 0, 0], grid[0, 3, 1, 0, 1] = -INF, INF  # Inf - Inf and Inf * 0 give NaN
    grid[1, 7, 2, 2, 2] = INF


def _nan_input(grid, guide, inp, gout):
    inp[0, 1, 4, 4] = inp[1, 0, 0, 10] = NAN


def _inf_input(grid, guide, inp, gout):
    # Each output channel's terms in the guide gradient meet the infinity with their own
    # sign; zero spatial or depth weights (clamped taps, llt's bins) make 0 * Inf = NaN.
    inp[0, 0, 4, 4], inp[1, 2, 0, 0], inp[1, 1, 8, 3] = INF, -INF, INF


def _inf_gout(grid, guide, inp, gout):
    gout[0, 1, 4, 4], gout[1, 0, 0, 10], gout[1, 2, 7, 0] = INF, -INF, INF


def _inf_guide(grid, guide, inp, gout):
    guide[0, 1, 1], guide[0, 5, 5] = INF, -INF


def _clamped_guide(grid, guide, inp, gout):
    # Depth positions outside the bins: hdrnet clamps both taps onto one bin, llt reads
    # none; and an infinite input and output gradient there.
    guide[0, :, :4] = -0.3
    guide[1, :, 6:] = 1.2
    inp[0, 1, 2, 2] = inp[1, 0, 3, 8] = INF
    gout[1, 2, 5, 9] = -INF


CHANGES = {"nan-guide": _nan_guide, "nan-grid": _nan_grid, "inf-grid": _inf_grid, "nan-input": _nan_input,
           "inf-input": _inf_input, "inf-gout": _inf_gout, "inf-guide": _inf_guide,
           "clamped-guide": _clamped_guide}


def _run(backend, tensors, mode, has_offset=True):
    grid, guide, inp, gout = tensors
    leaves = [t.clone().requires_grad_() for t in (grid, guide, inp)]
    out = bilateral_slice_apply(*leaves, 1, has_offset, mode, backend)
    return [out] + list(torch.autograd.grad(out, leaves, gout))


def _same_non_finite(got, want, rtol):
    for name, a, w in zip(("out", "grad_grid", "grad_guide", "grad_input"), got, want):
        a = a.cpu()
        assert torch.equal(torch.isnan(a), torch.isnan(w)), f"{name}: NaN at other elements than the reference"
        assert torch.equal(torch.isinf(a), torch.isinf(w)), f"{name}: Inf at other elements than the reference"
        assert torch.equal(a[torch.isinf(a)], w[torch.isinf(w)]), f"{name}: infinities of another sign"
        finite = torch.isfinite(w)
        torch.testing.assert_close(a[finite], w[finite], rtol=rtol, atol=rtol, msg=name)


@pytest.mark.parametrize("backend, device", FUSED)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("mode", ["hdrnet", "llt"])
@pytest.mark.parametrize("change", list(CHANGES))
def test_non_finite_values_reach_the_same_elements_as_on_the_reference(backend, device, dtype, mode, change):
    tensors, mode = _case(mode, CHANGES[change], device, dtype)
    got = _run(backend, tensors, mode)
    want = _run("reference", [t.cpu() for t in tensors], mode)
    _same_non_finite(got, want, 1e-9 if dtype == torch.float64 else 1e-4)


@pytest.mark.parametrize("backend, device", FUSED)
@pytest.mark.parametrize("mode", ["hdrnet", "llt"])
def test_a_nan_guide_on_a_cell_boundary_reaches_all_four_spatial_taps(backend, device, mode):
    # 3x3 pixels on a 3x3 grid: the centre pixel sits exactly on cell 1, its upper taps
    # (cell 2) have weight zero and still take its NaN gradient (the case).
    def change(grid, guide, inp, gout):
        guide[0, 1, 1] = NAN

    tensors, mode = _case(mode, change, device, shape=(1, 12, 3, 3, 3, 3, 3))
    got = _run(backend, tensors, mode)
    want = _run("reference", [t.cpu() for t in tensors], mode)
    cells = torch.isnan(want[1][0, :, 0]).any(0).nonzero().tolist()
    assert cells == [[1, 1], [1, 2], [2, 1], [2, 2]]
    _same_non_finite(got, want, 1e-9)


@pytest.mark.parametrize("backend, device", FUSED + [("reference", "cpu")])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_guide_gradient_is_exactly_zero_where_hdrnet_clamps_the_depth(backend, device, dtype):
    # Both taps then read one bin: their slopes cancel exactly, in any precision.
    (grid, guide, inp, gout), _ = _case("hdrnet", lambda *a: None, device, dtype)
    guide = torch.where(torch.arange(guide.shape[-1], device=device) < 5, -0.4, 1.3).to(dtype).expand_as(guide)
    _, _, grad_guide, _ = _run(backend, (grid, guide.contiguous(), inp, gout), "hdrnet")
    assert torch.equal(grad_guide, torch.zeros_like(grad_guide))


# Grid values near the float32 limit (issue 56): the reference's order of operations keeps
# every partial result within the grid's magnitude (weights, all at most 1, multiplied
# before differences; the depth position's slope GD once, at the end), so its float32
# guide gradient is finite; so must every backend's be, and equal to it.
BIG = 3e38


def _big_channel(grid, guide, inp, gout):
    grid[0, 3] = BIG  # constant in depth: its slope is exactly zero


def _big_grid(grid, guide, inp, gout):
    grid[1] = BIG


def _big_cell(grid, guide, inp, gout):
    grid[0, 3, 1, 1, 2] = BIG  # one bin: slopes of the grid's magnitude times GD


def _big_clamped(grid, guide, inp, gout):
    grid[:, :, 0] = -BIG  # the lowest bin, where hdrnet clamps the guide below 0
    guide[:, :, :5] = -0.3


BIG_VALUES = {"big-channel": _big_channel, "big-grid": _big_grid, "big-cell": _big_cell,
              "big-clamped": _big_clamped}
# (change, mode) pairs whose float32 guide gradients keep clear of the limit. In llt mode
# a whole grid of 3e38, or a bin of -3e38, falls to zero at the bins' ends: slopes of
# 3e38 whose terms' sums come within a factor of a few of the limit, where the order of a
# sum (each backend's own, docs/semantics.md) decides whether it overflows.
BIG_CASES = [(change, mode) for change in BIG_VALUES for mode in ("hdrnet", "llt")
             if not (mode == "llt" and change in ("big-grid", "big-clamped"))]


def same_finite_results(got, want32, want64):
    """Wherever the float32 reference (want32) is finite, `got` is finite and equals the float64
    reference (want64) as closely as the float32 reference does: the gradients. (The
    output's few terms are summed in another order by the fused kernels, the offset first:
    at outputs within a factor of about kin of the float32 limit either order may overflow
    where the other does not.)"""
    for name, a, w32, w64 in list(zip(("out", "grad_grid", "grad_guide", "grad_input"), got, want32, want64))[1:]:
        finite = torch.isfinite(w32)
        assert torch.isfinite(a.cpu()[finite]).all(), f"{name}: not finite where the reference is"
        torch.testing.assert_close(w32[finite].double(), w64[finite], rtol=1e-4, atol=1e-4, msg=name)
        torch.testing.assert_close(a.cpu()[finite].double(), w64[finite], rtol=1e-4, atol=1e-4, msg=name)


@pytest.mark.parametrize("backend, device", FUSED)
@pytest.mark.parametrize("change, mode", BIG_CASES)
def test_grid_values_near_the_float32_limit_give_the_references_finite_result(backend, device, change, mode):
    tensors, mode = _case(mode, BIG_VALUES[change], device, torch.float32)
    want32 = _run("reference", [t.cpu() for t in tensors], mode)
    want64 = _run("reference", [t.cpu().double() for t in tensors], mode)
    same_finite_results(_run(backend, tensors, mode), want32, want64)


def test_the_near_limit_cases_are_not_vacuous():
    # The float32 reference's guide gradient is finite at most pixels (everywhere in the
    # issue's case, a grid constant in depth), and there the huge values reach it (slopes of
    # the grid's magnitude) or cancel exactly.
    for mode in ("hdrnet", "llt"):
        for change, fn in BIG_VALUES.items():
            _, _, grad_guide, _ = _run("reference", *_case(mode, fn, "cpu", torch.float32))
            finite = torch.isfinite(grad_guide)
            assert finite.float().mean() > 0.3, (mode, change)
            if mode == "hdrnet" and change in ("big-channel", "big-grid"):
                assert finite.all()
            if change == "big-cell":
                assert grad_guide[finite].abs().max() > 1e37, (mode, change)


def test_the_rule_is_not_vacuous():
    # Each change makes some outputs or gradients non-finite, and leaves most finite.
    for mode in ("hdrnet", "llt"):
        for change in ("nan-guide", "nan-grid", "inf-grid", "nan-input", "inf-input", "inf-gout", "clamped-guide"):
            got = _run("reference", *_case(mode, CHANGES[change], "cpu"))
            bad = sum(int((~torch.isfinite(t)).sum()) for t in got)
            assert 0 < bad < sum(t.numel() for t in got) // 4, (mode, change, bad)


@pytest.mark.parametrize("backend, device", FUSED)
def test_second_derivatives_raise_on_the_fused_backends(backend, device):
    (grid, guide, inp, _), _ = _case("hdrnet", lambda *a: None, device)
    leaves = [t.requires_grad_() for t in (grid, guide, inp)]
    out = bilateral_slice_apply(*leaves, 1, True, "hdrnet", backend)
    first = torch.autograd.grad(out.square().sum(), leaves, create_graph=True)
    # The first derivatives taken that way are the ordinary ones ...
    plain = torch.autograd.grad(bilateral_slice_apply(*leaves, 1, True, "hdrnet", backend).square().sum(), leaves)
    for a, b in zip(first, plain):
        assert torch.equal(a.detach(), b)
    # ... and differentiating them again is an error that names the op, not a zero.
    with pytest.raises(RuntimeError, match="second derivatives .* not implemented by the .* backend"):
        torch.autograd.grad(first[2].sum(), leaves[0])


def test_the_reference_gives_second_derivatives():
    g = torch.Generator().manual_seed(3)
    grid = torch.randn(1, 12, 3, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    guide = torch.rand(1, 4, 5, generator=g, dtype=torch.float64, requires_grad=True)
    inp = torch.randn(1, 3, 4, 5, generator=g, dtype=torch.float64, requires_grad=True)
    for mode in ("hdrnet", "llt"):
        assert torch.autograd.gradgradcheck(
            lambda *x: bilateral_slice_apply(*x, 1, True, mode, "reference"), (grid, guide, inp))
