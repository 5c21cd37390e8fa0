"""Running the op on a drawn case and comparing with the float64 reference."""

import torch

from bilateral_slice import bilateral_slice_apply
from bilateral_slice.reference import bilateral_slice_apply_reference

from .strategies import make_tensors, near_kink


def run(backend, case, dtype, device, need=(True, True, True)):
    grid, guide, inp, gout = make_tensors(case, dtype, device)
    leaves = [t.clone().requires_grad_(n) for t, n in zip((grid, guide, inp), need)]
    out = bilateral_slice_apply(*leaves, case["groups"], case["has_offset"], case["mode"], backend)
    grads = torch.autograd.grad(out, [t for t in leaves if t.requires_grad], gout)
    it = iter(grads)
    return out, [next(it) if n else None for n in need], gout


def reference64(case, device="cpu"):
    """Output and gradients of the reference in float64 (on the CPU)."""
    return run("reference", case, torch.float64, "cpu")


def rel_err(a, b, mask=None):
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    if mask is not None:
        a, b = a[~mask], b[~mask]
    if b.numel() == 0:
        return 0.0
    return ((a - b).abs().max() / (1.0 + b.abs().max())).item()


def assert_matches_reference(backend, device, case, dtype, tol):
    out, grads, _ = run(backend, case, dtype, device)
    ref_out, ref_grads, _ = reference64(case)
    assert torch.isfinite(out).all()
    assert rel_err(out, ref_out) < tol, f"output error {rel_err(out, ref_out)}"
    names = ("grid", "guide", "input")
    _, guide, _, _ = make_tensors(case, torch.float64)
    kinks = near_kink(guide, case["GD"], case["mode"], 1e-4) if dtype != torch.float64 else None
    for name, g, r in zip(names, grads, ref_grads):
        mask = kinks if name == "guide" else None
        err = rel_err(g, r, mask)
        assert err < tol, f"gradient of {name}: error {err}"
