"""python -m bench floors [--device cpu|cuda]: this machine's ceilings, by which bench op and bench
bilagrid turn each configuration's FLOP and byte counts (bench/counts.py) into a floor time. Medians
of --repeat calls after --warmup, with the threads torch uses; CUDA timed with events.

- fp32 GEMM: torch.mm of two n x n float32 matrices (2 n^3 FLOPs, TF32 off; PLAN's n is large
  enough for the BLAS's best kernels): the dense arithmetic torch reaches here, the floors' compute rate.
- copy: dst.copy_(src) of one float32 tensor far larger than the last-level cache, bytes read plus
  bytes written: the floors' memory bandwidth.
- fma: independent chains of fused multiply-adds on values held in registers, no loads or stores.
  CPU: FMA_SOURCE compiled here by the C compiler ($CC, else cc) for this CPU (-march=native:
  its widest vectors; -ffp-contract=fast: a * b + c as one FMA), one call a torch thread
  (ctypes lets go of the GIL). CUDA: a jiterator kernel, a chain of fmaf per element of 2^24,
  its latency hidden by the other resident warps. Context, not a floor: the peak that compiled
  code meets, above any kernel that also loads its operands; it reads low where the compiler
  spills the accumulators or does not contract (FMA_SOURCE is the code measured).

The floors table is floors_<device>.md/.json beside the other tables of the machine; bench op and
bench bilagrid read it from their --out folder, or measure it in their own run (--measure-floors).
"""

import ctypes
import json
import os
import subprocess
import tempfile
import threading

import torch

from .measure import median_ms

# Sizes per device; fma_iters: the CPU loop's rounds (12 vectors a round), on CUDA each element's chain.
PLAN = {"cpu": {"gemm_n": 2048, "copy_mib": 256, "fma_iters": 20_000_000},
        "cuda": {"gemm_n": 8192, "copy_mib": 1024, "fma_iters": 4096}}
PASSES = ("forward", "backward", "fwd_bwd")
CUDA_FMA_ELEMENTS = 1 << 24

FMA_SOURCE = r"""
#if defined(__AVX512F__)
#define VBYTES 64
#elif defined(__AVX__)
#define VBYTES 32
#else
#define VBYTES 16
#endif
#define CHAINS 12 /* >= FMA latency x FMA pipes on x86 cores; 12 + 2 constants fit 16 registers */
typedef float vec __attribute__((vector_size(VBYTES)));
int lanes(void) { return CHAINS * VBYTES / 4; }
float fma_loop(long iters, float a, float b) {
    vec acc[CHAINS];
    for (int j = 0; j < CHAINS; j++) acc[j] = (vec){0} + (float)j;
    for (long i = 0; i < iters; i++) {
#pragma GCC unroll 16
        for (int j = 0; j < CHAINS; j++) acc[j] = acc[j] * a + b;
    }
    float t = 0; /* the result is returned, so no chain can be left out */
    for (int j = 0; j < CHAINS; j++)
        for (int k = 0; k < VBYTES / 4; k++) t += acc[j][k];
    return t;
}
"""

# Not yet run on a card (written on a CPU machine); bench/gpu.sh's floors step runs it first.
FMA_CUDA = """template <typename T> T fma_chain(T x, T a, T b) {
    #pragma unroll 16
    for (int i = 0; i < ITERS; ++i) x = fmaf(x, a, b);
    return x;
}"""

A, B = 0.999999, 1e-7  # x -> a x + b stays near b / (1 - a) = 0.1: no overflow, no subnormals


def gemm(device, n, warmup, repeat):
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    c = torch.empty(n, n, device=device)
    tf32 = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False  # float32's own rate, not TF32's
    try:
        ms = median_ms(lambda: torch.mm(a, b, out=c), device, warmup, repeat)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = tf32
    return {"n": n, "median_ms": ms, "gflops": 2 * n**3 / ms / 1e6}


def copy(device, mib, warmup, repeat):
    src = torch.ones(mib << 18, device=device)  # mib MiB of float32
    dst = torch.empty_like(src)
    ms = median_ms(lambda: dst.copy_(src), device, warmup, repeat)
    return {"mib": mib, "median_ms": ms, "gbps": 2 * src.numel() * 4 / ms / 1e6}


def _fma_library():
    """FMA_SOURCE compiled and loaded, or None and why not."""
    cc = os.environ.get("CC", "cc")
    with tempfile.TemporaryDirectory() as tmp:  # loaded before the folder goes
        src, lib = os.path.join(tmp, "fma.c"), os.path.join(tmp, "fma.so")
        with open(src, "w") as f:
            f.write(FMA_SOURCE)
        try:
            subprocess.run([cc, "-O2", "-march=native", "-ffp-contract=fast", "-shared", "-fPIC", src, "-o", lib],
                           check=True, capture_output=True, text=True)
            library = ctypes.CDLL(lib)
        except (OSError, subprocess.CalledProcessError) as e:
            detail = getattr(e, "stderr", "") or str(e)
            return None, f"the C compiler ({cc}) did not build the loop: {detail.strip().splitlines()[-1][:160]}"
    library.fma_loop.restype, library.fma_loop.argtypes = ctypes.c_float, [ctypes.c_long, ctypes.c_float,
                                                                             ctypes.c_float]
    return library, None


def fma(device, iters, warmup, repeat):
    if device.type == "cuda":
        from torch.cuda import jiterator

        chain = jiterator._create_jit_fn(FMA_CUDA.replace("ITERS", str(iters)), a=A, b=B)
        x = torch.rand(CUDA_FMA_ELEMENTS, device=device)
        ms = median_ms(lambda: chain(x), device, warmup, repeat)
        return {"iters": iters, "median_ms": ms, "gflops": 2 * iters * x.numel() / ms / 1e6}
    library, problem = _fma_library()
    if library is None:
        return {"unavailable": problem}
    threads = torch.get_num_threads()

    def run():
        workers = [threading.Thread(target=library.fma_loop, args=(iters, A, B)) for _ in range(threads)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()

    ms = median_ms(run, device, warmup, repeat)
    lanes = library.lanes()
    return {"iters": iters, "lanes": lanes, "median_ms": ms, "gflops": 2 * lanes * iters * threads / ms / 1e6}


def measure(device, plan=None, warmup=3, repeat=10, progress=None):
    """The floors table's measurements (PLAN's sizes, those of `plan` over them)."""
    device = torch.device(device)
    plan = dict(PLAN[device.type], **(plan or {}))
    load = os.getloadavg()[0]
    result = {"plan": plan, "warmup": warmup, "repeat": repeat}
    for name, fn, size in (("gemm", gemm, "gemm_n"), ("copy", copy, "copy_mib"), ("fma", fma, "fma_iters")):
        if progress:
            progress(f"floors: {name}")
        result[name] = fn(device, plan[size], warmup, repeat)
    result["load_average_1min"] = [load, os.getloadavg()[0]]
    return result


def load(out, device, info):
    """(floors, source): floors_<device>.json of `out` where it is of this machine (the CPU and
    its thread count, or the card), else (None, why not)."""
    path = os.path.join(out, f"floors_{torch.device(device).type}.json")
    if not os.path.isfile(path):
        return None, f"no {path}"
    try:
        with open(path, encoding="utf-8") as f:
            found = json.load(f)
        theirs = found["system"]
        if not (found["gemm"]["gflops"] > 0 and found["copy"]["gbps"] > 0):
            raise ValueError("rates that are not positive")
    except (OSError, ValueError, KeyError, TypeError) as e:
        return None, f"{path} is not a floors table ({e})"
    keys = ("gpu",) if torch.device(device).type == "cuda" else ("cpu", "cpu_threads")
    differ = [f"{k} {theirs.get(k)} there, {info.get(k)} here" for k in keys if theirs.get(k) != info.get(k)]
    if differ:
        return None, f"{path} is of another machine ({'; '.join(differ)})"
    return found, path


def of(count, floors):
    """`count` (bench/counts.py) with each pass's floor: max(FLOPs / GEMM rate, bytes / copy
    bandwidth) in ms, what bounds it, and fwd+bwd's (the two passes run one after the other)."""
    out = dict(count)
    for p in ("forward", "backward"):
        compute = count[f"{p}_flops"] / floors["gemm"]["gflops"] / 1e6
        memory = count[f"{p}_bytes"] / floors["copy"]["gbps"] / 1e6
        out[f"{p}_floor_ms"], out[f"{p}_bound"] = max(compute, memory), "compute" if compute > memory else "memory"
    out["fwd_bwd_floor_ms"] = out["forward_floor_ms"] + out["backward_floor_ms"]
    return out


def annotate(row, floor):
    """Each pass's time over its floor in `row` (None without a floor)."""
    for p in PASSES:
        ok = floor and f"{p}_floor_ms" in floor and row.get(f"{p}_ms")
        row[f"{p}_x_floor"] = row[f"{p}_ms"] / floor[f"{p}_floor_ms"] if ok else None


HEADER = "x floor (fwd / bwd / fwd+bwd)"


def cell(row):
    values = [row.get(f"{p}_x_floor") for p in PASSES]
    return "-" if None in values else " / ".join(f"{v:.1f}" for v in values)


def note(floors, source):
    """What the x floor column holds and where its floors came from."""
    if floors is None:
        return (f"{HEADER}: '-', no floors of this machine ({source}): run `python -m bench floors` with this "
                "--out first, or pass --measure-floors.")
    system = floors["system"]
    threads = "" if system.get("gpu") else f", {system['cpu_threads']} threads"
    return (f"{HEADER}: the row's median time over its floor (1 would be the floor). A pass's floor is "
            "max(FLOPs / fp32 GEMM rate, bytes / copy bandwidth), fwd+bwd's the sum of the two; the counts are "
            "bench/counts.py's (docs/design.md, \"Floors\"). Floors from "
            f"{source} (commit {system.get('commit')}{threads}): GEMM {floors['gemm']['gflops']:.1f} GFLOP/s, copy "
            f"{floors['copy']['gbps']:.1f} GB/s. Data held in the last-level cache can run below 1.")


def counts_markdown(named, label="config"):
    """The counts and floors of each configuration: {name: of(...) or the bare count}."""
    lines = [f"| {label} | fwd GFLOP | bwd GFLOP | fwd MB | bwd MB | fwd floor ms | bwd floor ms |",
             "|---|---|---|---|---|---|---|"]
    for name, c in named.items():
        floor = [f"{c[f'{p}_floor_ms']:.3f} ({c[f'{p}_bound']})" if f"{p}_floor_ms" in c else "-"
                 for p in ("forward", "backward")]
        lines.append(f"| {name} | {c['forward_flops'] / 1e9:.3f} | {c['backward_flops'] / 1e9:.3f} | "
                     f"{c['forward_bytes'] / 1e6:.1f} | {c['backward_bytes'] / 1e6:.1f} | {floor[0]} | {floor[1]} |")
    return "\n".join(lines)


def markdown(result):
    """The floors table."""
    plan, dev = result["plan"], result["system"]["device"]
    threads = "" if dev.startswith("cuda") else f", {result['system']['cpu_threads']} threads"
    fma_what = ("a chain of fmaf per element of 2^24, " if dev.startswith("cuda")
                else "12 register vectors a thread (bench/floors.py's FMA_SOURCE), ") + f"{plan['fma_iters']} rounds"
    rows = [("fp32 GEMM", f"torch.mm of {plan['gemm_n']} x {plan['gemm_n']} float32 (2 n^3 FLOPs){threads}",
             result["gemm"], "gflops", "GFLOP/s"),
            ("copy", f"dst.copy_(src) of {plan['copy_mib']} MiB float32, bytes read + written{threads}",
             result["copy"], "gbps", "GB/s"),
            ("fma", fma_what + threads, result["fma"], "gflops", "GFLOP/s")]
    lines = ["| measure | what | median ms | rate |", "|---|---|---|---|"]
    for name, what, r, key, unit in rows:
        if key in r:
            lines.append(f"| {name} | {what} | {r['median_ms']:.3f} | {r[key]:.1f} {unit} |")
        else:
            lines.append(f"| {name} | {what} | - | - ({r['unavailable']}) |")
    if "gflops" in result["fma"]:
        lines += ["", f"The GEMM runs at {100 * result['gemm']['gflops'] / result['fma']['gflops']:.0f}% of the fma "
                      "rate. bench op and bench bilagrid divide by the GEMM rate and the copy bandwidth."]
    return "\n".join(lines)
