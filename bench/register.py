"""Pairs a second of each gave.register method, as `python -m gave.register sequence` runs
them: frame to frame along a sequence (by default the shared 7-Scenes RedKitchen frames,
every 5th file, 20 frame numbers apart, as gave.evaluate pairs them), the frames read and
resized beforehand (not timed), each pair through Registrar.register_prepared, which the
command line calls. A GAVE pair encodes one new frame (the other was the pair before's).

Per method: the median wall seconds a pair after warm-up pairs, its pairs/s, and the median
CPU seconds of this process a pair (what the pair costs where the cores are shared: wall
time then also holds the waits for other processes)."""

import statistics
import time

import numpy as np
import torch

from gave import register
from gave.data import readers
from gave.data.io import read_color, read_depth


def frames(root, spacing, count):
    """count + 1 frames of the sequence at root, `spacing` files apart, prepared for
    registration (register.prepare_frame)."""
    seq = readers.threedmatch(root)[0][::spacing][:count + 1]
    out = []
    for f in seq:
        raw = read_depth(f.depth, 1.0).astype(np.int64)
        out.append(register.prepare_frame(read_color(f.color), raw, f.K, f.depth_scale, register.DEFAULT_SIZE))
    return out


def run(methods, root, device, spacing=5, warmup=2, repeat=10, progress=print):
    """{method: {median_s, pairs_per_s, median_cpu_s, pairs}}."""
    views = frames(root, spacing, warmup + repeat)
    if len(views) < warmup + repeat + 1:
        raise ValueError(f"{root}: {len(views)} frames at spacing {spacing}, fewer than the "
                         f"{warmup + repeat + 1} that warm-up and repeat need")
    out = {}
    for method in methods:
        registrar = register.Registrar(method, device=device)
        wall, cpu = [], []
        for k in range(1, len(views)):
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            w, c = time.perf_counter(), time.process_time()
            registrar.register_prepared(views[k - 1], views[k], k - 1)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            if k > warmup:
                wall.append(time.perf_counter() - w)
                cpu.append(time.process_time() - c)
        median = statistics.median(wall)
        out[method] = {"median_s": median, "pairs_per_s": 1 / median, "median_cpu_s": statistics.median(cpu),
                       "pairs": len(wall), "warmup": warmup}
        progress(f"[bench] {method}: {median:.3f} s a pair ({1 / median:.2f} pairs/s), CPU "
                 f"{out[method]['median_cpu_s']:.3f} s")
    return out


def markdown(result):
    lines = ["| method | pairs/s | s a pair (median) | CPU s a pair (median) |", "|---|---|---|---|"]
    for method, r in result.items():
        lines.append(f"| {method} | {r['pairs_per_s']:.2f} | {r['median_s']:.3f} | {r['median_cpu_s']:.3f} |")
    return "\n".join(lines)
