"""Run from outside the source tree with an installed wheel: the package is the installed
one, nothing is compiled, every backend runs and agrees with the reference, the wheel
brought no top-level package but its own, and gave.register_pair registers a synthetic
pair with the checkpoint shipped inside the wheel."""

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

# gave.register from the wheel: its own checkpoint (package data), a synthetic room seen from
# two poses 6 degrees and 10 cm apart, GAVE's pose within 1 degree and 2 cm.
import math  # noqa: E402

import numpy as np  # noqa: E402

from gave import register, register_pair  # noqa: E402
from gave.data import synthetic  # noqa: E402

assert "site-packages" in register.default_checkpoint() and os.path.isfile(register.default_checkpoint())
scene = synthetic.Scene(np.random.default_rng(3))
W, D, _ = scene.room
K = synthetic.intrinsics(128)
p0 = synthetic.look_at(np.array([W * 0.25, D * 0.25, 1.5]), np.array([W * 0.75, D * 0.7, 0.8]))
p1 = p0.copy()
p1[:3, :3] = p0[:3, :3] @ synthetic.axis_angle(np.array([0.3, 1.0, 0.2]), math.radians(6))
p1[:3, 3] += [0.08, -0.03, 0.05]
views = []
for p in (p0, p1):
    colour, depth, _ = synthetic.ray_cast(scene, p, K, 128)
    views += [(colour.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8),
              np.where(np.isfinite(depth.numpy()), depth.numpy(), 0).astype(np.float32)]
pose, result = register_pair(*views, K, method="gave")
E = np.linalg.inv(np.linalg.inv(p1) @ p0) @ pose
angle = math.degrees(math.acos(min(1.0, (np.trace(E[:3, :3]) - 1) / 2)))
assert angle < 1 and np.linalg.norm(E[:3, 3]) < 0.02, (angle, E[:3, 3])
print(f"wheel_smoke: gave.register_pair with the shipped checkpoint: {angle:.2f} degrees, "
      f"{np.linalg.norm(E[:3, 3]) * 100:.2f} cm off a known motion")
