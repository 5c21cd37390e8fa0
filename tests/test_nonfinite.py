"""Non-finite values follow one rule on every backend (docs/semantics.md, "Non-finite
values"): NaN or Inf in the guide, the grid or the input reach exactly the same outputs and
gradients on the fused backends as on the reference; and second derivatives raise where a
backend does not provide them, never returning zeros."""

import pytest
import torch

from bilateral_slice import bilateral_slice_apply

from .conftest import FUSED

NAN, INF = float("nan"), float("inf")


def _case(mode, change, device, dtype=torch.float64, shape=(2, 12, 3, 4, 5, 9, 11)):
    """(grid, guide, input, output gradient) with `change` applied, and the mode; one group
    of 3 inputs and 3 outputs with the offset."""
    B, Cg, GD, GH, GW, H, W = shape
    g = torch.Generator().manual_seed(7)
    grid = torch.randn(B, Cg, GD, GH, GW, generator=g, dtype=torch.float64)
    guide = torch.rand(B, H, W, generator=g, dtype=torch.float64) * 1.4 - 0.2
    inp = torch.randn(B, 3, H, W, generator=g, dtype=torch.float64)
    gout = torch.randn(B, Cg // 4, H, W, generator=g, dtype=torch.float64)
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


def _run(backend, tensors, mode):
    grid, guide, inp, gout = tensors
    leaves = [t.clone().requires_grad_() for t in (grid, guide, inp)]
    out = bilateral_slice_apply(*leaves, 1, True, mode, backend)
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
