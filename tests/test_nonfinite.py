"""Non-finite values follow one rule on every backend (docs/semantics.md, "Non-finite
values"): NaN or Inf in the guide, the grid or the input reach exactly the same outputs and
gradients on the fused backends as on the reference; and second derivatives raise where a
backend does not provide them, never returning zeros."""

import pytest
import torch

from bilateral_slice import bilateral_slice_apply

from .conftest import FUSED

NAN, INF = float("nan"), float("inf")


def _case(mode, change, device):
    g = torch.Generator().manual_seed(7)
    grid = torch.randn(2, 12, 3, 4, 5, generator=g, dtype=torch.float64)
    guide = torch.rand(2, 9, 11, generator=g, dtype=torch.float64) * 1.4 - 0.2
    inp = torch.randn(2, 3, 9, 11, generator=g, dtype=torch.float64)
    change(grid, guide, inp)
    return [t.to(device) for t in (grid, guide, inp)], mode


def _nan_guide(grid, guide, inp):
    guide[0, 2, 3] = guide[1, 0, 0] = guide[1, 8, 10] = NAN


def _nan_grid(grid, guide, inp):
    grid[0, 5, 0, 1, 2] = grid[0, 1, 2, 3, 4] = grid[1, 2, 0, 0, 0] = NAN


def _inf_grid(grid, guide, inp):
    grid[0, 3, 1, 0, 0], grid[0, 3, 1, 0, 1] = -INF, INF  # Inf - Inf and Inf * 0 give NaN
    grid[1, 7, 2, 2, 2] = INF


def _nan_input(grid, guide, inp):
    inp[0, 1, 4, 4] = inp[1, 0, 0, 10] = NAN


def _inf_guide(grid, guide, inp):
    guide[0, 1, 1], guide[0, 5, 5] = INF, -INF


CHANGES = {"nan-guide": _nan_guide, "nan-grid": _nan_grid, "inf-grid": _inf_grid, "nan-input": _nan_input,
           "inf-guide": _inf_guide}


def _run(backend, tensors, mode):
    leaves = [t.clone().requires_grad_() for t in tensors]
    out = bilateral_slice_apply(*leaves, 1, True, mode, backend)
    gout = torch.linspace(-1, 1, out.numel(), dtype=out.dtype, device=out.device).view_as(out)
    return [out] + list(torch.autograd.grad(out, leaves, gout))


@pytest.mark.parametrize("backend, device", FUSED)
@pytest.mark.parametrize("mode", ["hdrnet", "llt"])
@pytest.mark.parametrize("change", list(CHANGES))
def test_non_finite_values_reach_the_same_elements_as_on_the_reference(backend, device, mode, change):
    tensors, mode = _case(mode, CHANGES[change], device)
    got = _run(backend, tensors, mode)
    want = _run("reference", [t.cpu() for t in tensors], mode)
    for name, a, w in zip(("out", "grad_grid", "grad_guide", "grad_input"), got, want):
        a = a.cpu()
        assert torch.equal(torch.isnan(a), torch.isnan(w)), f"{name}: NaN at other elements than the reference"
        assert torch.equal(torch.isinf(a), torch.isinf(w)), f"{name}: Inf at other elements than the reference"
        finite = torch.isfinite(w)
        torch.testing.assert_close(a[finite], w[finite], rtol=1e-9, atol=1e-9, msg=name)


def test_the_rule_is_not_vacuous():
    # Each change makes some outputs or gradients non-finite, and leaves most finite.
    for mode in ("hdrnet", "llt"):
        for change in ("nan-guide", "nan-grid", "inf-grid", "nan-input"):
            got = _run("reference", *_case(mode, CHANGES[change], "cpu"))
            bad = sum(int((~torch.isfinite(t)).sum()) for t in got)
            assert 0 < bad < sum(t.numel() for t in got) // 4, (mode, change, bad)


@pytest.mark.parametrize("backend, device", FUSED)
def test_second_derivatives_raise_on_the_fused_backends(backend, device):
    (grid, guide, inp), _ = _case("hdrnet", lambda *a: None, device)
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
