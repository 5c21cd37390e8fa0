"""Same inputs, same bits: gradients (the grid's above all) are reproducible run to
run, and on the CPU whatever the thread count."""

import pytest
import torch

from bilateral_slice import bilateral_slice_apply

from .conftest import FUSED, NATIVE


def _grads(backend, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    grid = torch.randn(2, 64, 3, 8, 8, generator=g)
    guide = torch.rand(2, 64, 72, generator=g)
    inp = torch.randn(2, 16, 64, 72, generator=g)
    args = [t.to(device).requires_grad_() for t in (grid, guide, inp)]
    out = bilateral_slice_apply(*args, groups=4, mode="llt", backend=backend)
    out.backward(torch.randn(out.shape, generator=g).to(device))
    return [t.grad.cpu() for t in args]


@pytest.mark.parametrize("backend, device", FUSED)
def test_backward_is_bitwise_reproducible(backend, device):
    first, second = _grads(backend, device), _grads(backend, device)
    for a, b in zip(first, second):
        assert torch.equal(a, b)


@pytest.mark.parametrize("backend, device", [p for p in NATIVE if p.values[1] == "cpu"])
def test_cpu_results_do_not_depend_on_thread_count(backend, device):
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        single = _grads(backend, device)
        torch.set_num_threads(max(2, threads))
        multi = _grads(backend, device)
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(single, multi):
        assert torch.equal(a, b)
