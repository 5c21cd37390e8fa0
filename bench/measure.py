"""Timing (medians after warm-up) and peak-memory measurement on CPU and CUDA."""

import gc
import os
import re
import statistics
import sys
import time

import torch

# glibc otherwise keeps freed large blocks mapped, which hides a later peak from RSS.
MMAP_ENV = "MALLOC_MMAP_THRESHOLD_"


def cpu_peaks_in_subprocess(jobs):
    """Peak memory (bytes) of each job (see bench/memprobe.py), measured in one child
    process with a fixed mmap threshold, so that every large tensor is mapped and
    unmapped and the peak RSS is exact. Timing stays in this process: there, mapped
    memory would cost page faults that the ordinary allocator does not."""
    import json
    import subprocess

    env = dict(os.environ, **{MMAP_ENV: "65536"})
    out = subprocess.run([sys.executable, "-m", "bench.memprobe", json.dumps(jobs)], env=env,
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _status_kb(key):
    with open("/proc/self/status") as f:
        return int(re.search(key + r":\s+(\d+) kB", f.read()).group(1)) * 1024


def peak_memory(fn, device):
    """Bytes allocated at the peak of fn() above what was allocated before it."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        result = fn()
        torch.cuda.synchronize(device)
        return torch.cuda.max_memory_allocated(device) - base, result
    with open("/proc/self/clear_refs", "w") as f:  # resets VmHWM, the peak RSS
        f.write("5")
    base = _status_kb("VmRSS")
    result = fn()
    return _status_kb("VmHWM") - base, result


def median_ms(fn, device, warmup=3, repeat=10, setup=None):
    """Median wall time of fn() in ms; setup() runs untimed before each call and its
    result is passed to fn. CUDA is timed with events on the current stream."""
    times = []
    for i in range(warmup + repeat):
        arg = setup() if setup else None
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            torch.cuda.synchronize(device)
            start.record()
            fn(arg) if setup else fn()
            end.record()
            torch.cuda.synchronize(device)
            elapsed = start.elapsed_time(end)
        else:
            t0 = time.perf_counter()
            fn(arg) if setup else fn()
            elapsed = (time.perf_counter() - t0) * 1e3
        if i >= warmup:
            times.append(elapsed)
    return statistics.median(times)
