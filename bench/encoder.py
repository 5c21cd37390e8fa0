"""Model-level benchmark: the GAVE encoder's forward+backward on both views of a pair
(the training step's feature extraction), with the fused op and with the reference's
materialised slicing, side by side: median time and peak memory."""

import torch

from gave import GAVEEncoder

from .measure import cpu_peaks_in_subprocess, median_ms, peak_memory

BACKENDS = ("native", "reference")


def make_step(backend, device, B, size, n_grid=3, n_group=16, seed=0):
    torch.manual_seed(seed)
    model = GAVEEncoder(n_grid=n_grid, n_group=n_group, backend=backend).to(device)
    g = torch.Generator().manual_seed(seed)
    views = [(torch.rand(B, 3, size, size, generator=g).to(device) * 2 - 1,
              torch.rand(B, 1, size, size, generator=g).to(device) * 2 - 1) for _ in range(2)]

    def step():
        model.zero_grad(set_to_none=True)
        loss = sum(model(rgb, depth).square().mean() for rgb, depth in views)
        loss.backward()

    return step


def step_peak(backend, device, B, size, n_grid=3, n_group=16):
    step = make_step(backend, device, B, size, n_grid, n_group)
    step()  # warm-up: parameters' gradients exist from here on
    peak, _ = peak_memory(step, device)
    return peak


def run(device, B, size, n_grid=3, n_group=16, warmup=2, repeat=5):
    rows = []
    for backend in BACKENDS:
        step = make_step(backend, device, B, size, n_grid, n_group)
        ms = median_ms(step, device, warmup, repeat)
        peak = step_peak(backend, device, B, size, n_grid, n_group) if device.type == "cuda" else None
        rows.append({"backend": backend, "B": B, "size": size, "n_grid": n_grid,
                     "n_group": n_group, "step_ms": ms, "peak_bytes": peak})
    if device.type == "cpu":
        jobs = [{"kind": "encoder", "backend": r["backend"], "B": B, "size": size,
                 "n_grid": n_grid, "n_group": n_group} for r in rows]
        for r, peak in zip(rows, cpu_peaks_in_subprocess(jobs)):
            r["peak_bytes"] = peak
    ref = rows[-1]
    for r in rows:
        r["memory_vs_reference"] = r["peak_bytes"] / ref["peak_bytes"]
        r["speedup_vs_reference"] = ref["step_ms"] / r["step_ms"]
    return rows


def markdown(rows):
    lines = ["| slicing | B | size | n_grid | n_group | fwd+bwd both views ms | vs reference | "
             "peak MiB | memory vs reference |", "|" + "---|" * 9]
    for r in rows:
        lines.append(f"| {r['backend']} | {r['B']} | {r['size']} | {r['n_grid']} | {r['n_group']} | "
                     f"{r['step_ms']:.1f} | {r['speedup_vs_reference']:.2f}x | "
                     f"{r['peak_bytes'] / 2**20:.0f} | {100 * r['memory_vs_reference']:.0f}% |")
    return "\n".join(lines)
