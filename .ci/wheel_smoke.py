"""Run from outside the source tree with an installed wheel: the package is the installed
one, nothing is compiled, every backend runs and agrees with the reference, and the wheel
brought no top-level package but its own."""

import importlib.util
import os
import sys

import torch

import bilateral_slice
from bilateral_slice import available_backends, bilateral_slice_apply

here = os.path.abspath(os.getcwd())
assert "site-packages" in bilateral_slice.__file__, f"not the installed package: {bilateral_slice.__file__}"
assert importlib.util.find_spec("bench") is None, "the wheel must not install a top-level package named bench"

for device in ["cpu"] + (["cuda"] if torch.cuda.is_available() else []):
    backends = available_backends(device)
    want = {"native", "warp", "reference"}
    assert want <= set(backends), f"{device}: expected {sorted(want)}, got {backends}"
    g = torch.Generator().manual_seed(0)
    grid = torch.randn(2, 12, 4, 5, 6, generator=g, dtype=torch.float64)
    guide = torch.rand(2, 17, 19, generator=g, dtype=torch.float64)
    inp = torch.randn(2, 3, 17, 19, generator=g, dtype=torch.float64)
    results = {}
    for backend in backends:
        leaves = [t.to(device).requires_grad_() for t in (grid, guide, inp)]
        out = bilateral_slice_apply(*leaves, groups=1, has_offset=True, mode="hdrnet", backend=backend)
        out.square().sum().backward()
        results[backend] = [out.detach().cpu()] + [t.grad.cpu() for t in leaves]
    for backend, got in results.items():
        for a, b in zip(got, results["reference"]):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
    print(f"wheel_smoke: {device}: {', '.join(backends)} agree with the reference")
if sys.platform.startswith("linux") and os.uname().machine == "x86_64":
    print("wheel_smoke: CPU kernels for", ", ".join(torch.ops.bilateral_slice._cpu_isas()))
