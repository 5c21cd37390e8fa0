"""gradcheck in float64 for all three inputs, both modes, every fused backend; and
only the asked-for gradients are computed."""

import pytest
import torch

from bilateral_slice import available_backends, bilateral_slice_apply

from .conftest import FUSED


def _away_from_kinks(shape, GD, mode, generator):
    """Guide values whose depth positions sit at least 0.1 from an integer (the tent's
    kinks, where the derivative jumps and finite differences straddle two slopes)."""
    z = torch.randint(-1, GD + 1, shape, generator=generator).double()
    z = z + 0.1 + 0.8 * torch.rand(shape, generator=generator, dtype=torch.float64)
    return (z + 0.5) / GD if mode == "hdrnet" else z / GD


@pytest.mark.parametrize("backend, device", FUSED)
@pytest.mark.parametrize("mode", ["hdrnet", "llt"])
@pytest.mark.parametrize("groups, kin, kout, has_offset", [(1, 3, 3, True), (2, 2, 3, False)])
def test_gradcheck(backend, device, mode, groups, kin, kout, has_offset):
    g = torch.Generator().manual_seed(0)
    B, GD, GH, GW, H, W = 2, 3, 3, 4, 7, 9
    K = kin + int(has_offset)
    grid = torch.randn(B, groups * kout * K, GD, GH, GW, generator=g, dtype=torch.float64)
    guide = _away_from_kinks((B, H, W), GD, mode, g)
    inp = torch.randn(B, groups * kin, H, W, generator=g, dtype=torch.float64)
    args = [t.to(device).requires_grad_() for t in (grid, guide, inp)]

    def fn(grid, guide, inp):
        return bilateral_slice_apply(grid, guide, inp, groups, has_offset, mode, backend)

    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("backend, device", FUSED)
def test_only_requested_gradients(backend, device):
    grid = torch.randn(1, 4, 2, 2, 2, dtype=torch.float64, device=device)
    guide = torch.rand(1, 5, 5, dtype=torch.float64, device=device)
    inp = torch.randn(1, 2, 5, 5, dtype=torch.float64, device=device, requires_grad=True)
    out = bilateral_slice_apply(grid, guide, inp, backend=backend)
    (gin,) = torch.autograd.grad(out.sum(), [inp])
    assert gin.shape == inp.shape and grid.grad is None and guide.grad is None


@pytest.mark.parametrize("backend, device", FUSED)
def test_guide_with_channel_axis_gets_gradient_of_its_shape(backend, device):
    guide = torch.rand(2, 1, 6, 7, dtype=torch.float64, device=device, requires_grad=True)
    grid = torch.randn(2, 8, 3, 2, 2, dtype=torch.float64, device=device)
    inp = torch.randn(2, 2, 6, 7, dtype=torch.float64, device=device)
    out = bilateral_slice_apply(grid, guide, inp, groups=1, mode="llt", backend=backend)
    out.sum().backward()
    assert guide.grad.shape == guide.shape


def test_function_transforms_run_on_the_reference_and_are_refused_by_the_fused_backends():
    # docs/semantics.md: torch.func's transforms need the reference backend.
    g = torch.Generator().manual_seed(5)
    grid = torch.randn(1, 12, 2, 3, 3, generator=g, dtype=torch.float64)
    guide = torch.rand(1, 5, 4, generator=g, dtype=torch.float64)
    inp = torch.randn(1, 3, 5, 4, generator=g, dtype=torch.float64)
    for mode in ("hdrnet", "llt"):
        via_func = torch.func.grad(lambda u: bilateral_slice_apply(grid, u, inp, 1, True, mode, "reference").sum())(guide)
        leaf = guide.clone().requires_grad_()
        bilateral_slice_apply(grid, leaf, inp, 1, True, mode, "reference").sum().backward()
        assert torch.equal(via_func, leaf.grad)
    for backend in available_backends("cpu"):
        if backend != "reference":
            with pytest.raises(RuntimeError, match="functorch|torch.func|transforms"):
                torch.func.grad(lambda x: bilateral_slice_apply(grid, guide, x, 1, True, "llt", backend).sum())(inp)
