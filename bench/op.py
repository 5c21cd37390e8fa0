"""Op-level benchmark: forward, backward and forward+backward times (medians after
warm-up, inputs rotated) and the extra peak memory of every backend, side by side."""

import functools

import torch

from bilateral_slice import available_backends, bilateral_slice_apply
from bilateral_slice.reference import bilateral_slice_apply_reference

from .measure import cpu_peaks_in_subprocess, median_ms, peak_memory

POOL = 3  # input sets rotated through, so that caches do not flatter


def make_inputs(cfg, device, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    grid = torch.randn(cfg.B, cfg.Cg, cfg.GD, cfg.GH, cfg.GW, generator=g, dtype=dtype)
    guide = torch.rand(cfg.B, cfg.H, cfg.W, generator=g, dtype=dtype)
    inp = torch.randn(cfg.B, cfg.Cin, cfg.H, cfg.W, generator=g, dtype=dtype)
    gout = torch.randn(cfg.B, cfg.Cout, cfg.H, cfg.W, generator=g, dtype=dtype)
    leaves = [t.to(device).requires_grad_() for t in (grid, guide, inp)]
    return leaves, gout.to(device)


def peers(device, compile_reference):
    """(label, fn(grid, guide, input, cfg)) of everything to compare."""
    out = []
    for backend in available_backends(device):
        out.append((backend, functools.partial(_call, backend=backend)))
        if backend == "reference" and compile_reference:
            out.append(("reference+compile", _compiled_reference()))
    return out


def _call(grid, guide, inp, cfg, backend):
    return bilateral_slice_apply(grid, guide, inp, cfg.groups, cfg.has_offset, cfg.mode, backend)


def peer(label, device):
    return dict(peers(device, compile_reference=label == "reference+compile"))[label]


def fwd_bwd_peak(cfg, label, device, dtype=torch.float32):
    """Peak memory of one forward+backward (after one warm-up call), and the part of it
    beyond the output and the three gradients."""
    fn = peer(label, device)
    leaves, gout = make_inputs(cfg, device, dtype, seed=0)
    fn(*leaves, cfg).backward(gout)
    for t in leaves:
        t.grad = None
    peak, _ = peak_memory(lambda: fn(*leaves, cfg).backward(gout), device)
    return peak


def _compiled_reference():
    # A fresh compile per config: a sweep's many shapes would otherwise pass dynamo's
    # recompile limit, after which it silently runs the reference eagerly.
    torch._dynamo.reset()
    compiled = torch.compile(bilateral_slice_apply_reference, dynamic=False)

    def run(grid, guide, inp, cfg):
        return compiled(grid, guide, inp, cfg.groups, cfg.has_offset, cfg.mode)

    return run


def bytes_moved(cfg, elem):
    """Fewest bytes each pass must move: every input read once, every output written once."""
    grid = cfg.B * cfg.Cg * cfg.GD * cfg.GH * cfg.GW
    pix = cfg.B * cfg.H * cfg.W
    fwd = grid + pix + pix * cfg.Cin + pix * cfg.Cout
    bwd = 2 * grid + 2 * pix + 2 * pix * cfg.Cin + pix * cfg.Cout
    return fwd * elem, bwd * elem


def flops(cfg):
    """Arithmetic of the fused formulation: 8-tap blends and the per-pixel products."""
    pix = cfg.B * cfg.H * cfg.W
    blend = 16 * cfg.Cg  # 8 taps, multiply and add
    apply = 2 * cfg.Cout * (cfg.Cin // cfg.groups)
    fwd = pix * (blend + apply)
    bwd = pix * (2 * blend + 4 * apply + 9 * cfg.Cg)  # coef and its derivative; grid gather
    return fwd, bwd


def run_config(cfg, device, dtype=torch.float32, compile_reference=False, warmup=3, repeat=10,
               progress=None, memory=True):
    pool = [make_inputs(cfg, device, dtype, seed) for seed in range(POOL)]
    elem = torch.empty((), dtype=dtype).element_size()
    out_bytes = cfg.B * cfg.Cout * cfg.H * cfg.W * elem
    grad_bytes = sum(t.numel() * elem for t in pool[0][0])
    rows, failed = [], []
    for label, fn in peers(device, compile_reference):
        if progress:
            progress(f"{cfg.name} / {label}")
        state = {"i": 0}

        def next_inputs():
            state["i"] = (state["i"] + 1) % POOL
            leaves, gout = pool[state["i"]]
            for t in leaves:
                t.grad = None
            return leaves, gout

        def forward(arg):
            leaves, _ = arg
            return fn(*leaves, cfg)

        def forward_for_backward():
            leaves, gout = next_inputs()
            return fn(*leaves, cfg), gout

        def backward(arg):
            out, gout = arg
            out.backward(gout)

        def fwd_bwd(arg):
            leaves, gout = arg
            fn(*leaves, cfg).backward(gout)

        try:
            first = median_ms(lambda a: fwd_bwd(a), device, warmup=0, repeat=1, setup=next_inputs)
            t_fwd = median_ms(forward, device, warmup, repeat, setup=next_inputs)
            t_bwd = median_ms(backward, device, warmup, repeat, setup=forward_for_backward)
            t_all = median_ms(fwd_bwd, device, warmup, repeat, setup=next_inputs)
            if device.type == "cuda" and memory:
                arg = next_inputs()
                peak, _ = peak_memory(lambda: fwd_bwd(arg), device)
            else:
                peak = None  # measured below, all CPU peers in one child process
        except (RuntimeError, MemoryError) as e:  # a peer that cannot run this size is a result too
            failed.append({"config": cfg.name, "backend": label, "error": str(e).splitlines()[0][:200]})
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            continue
        rows.append({
            "config": cfg.name, "backend": label, "first_call_ms": first,
            "forward_ms": t_fwd, "backward_ms": t_bwd, "fwd_bwd_ms": t_all, "peak_bytes": peak,
        })
    if device.type == "cpu" and memory:
        jobs = [{"kind": "op", "config": vars(cfg), "peer": r["backend"]} for r in rows]
        for r, peak in zip(rows, cpu_peaks_in_subprocess(jobs)):
            r["peak_bytes"] = peak
    for r in rows:
        r["extra_bytes"] = (max(r["peak_bytes"] - out_bytes - grad_bytes, 0)
                            if r["peak_bytes"] is not None else None)
    ref = next((r for r in rows if r["backend"] == "reference"), None)
    for r in rows:
        r["speedup_vs_reference"] = ref["fwd_bwd_ms"] / r["fwd_bwd_ms"] if ref else None
        r["extra_vs_reference"] = (r["extra_bytes"] / ref["extra_bytes"]
                                   if ref and ref["extra_bytes"] and r["extra_bytes"] is not None
                                   else None)
    fwd_b, bwd_b = bytes_moved(cfg, elem)
    for r in rows:
        r["forward_gbps"] = fwd_b / r["forward_ms"] / 1e6
        r["backward_gbps"] = bwd_b / r["backward_ms"] / 1e6
    return rows + failed


def measure_ceilings(device):
    """Measured device-to-device copy bandwidth (GB/s, read+write) and fp32 matmul rate."""
    if device.type != "cuda":
        return {}
    n = 1 << 28  # 1 GiB of float32
    src = torch.randn(n, device=device)
    dst = torch.empty_like(src)
    copy_ms = median_ms(lambda: dst.copy_(src), device, warmup=3, repeat=20)
    del src, dst
    a = torch.randn(8192, 8192, device=device)
    b = torch.randn(8192, 8192, device=device)
    tf32 = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    mm_ms = median_ms(lambda: a @ b, device, warmup=3, repeat=10)
    torch.backends.cuda.matmul.allow_tf32 = tf32
    return {"copy_gbps": 2 * n * 4 / copy_ms / 1e6, "fp32_tflops": 2 * 8192**3 / mm_ms / 1e9}


def floors(cfg, ceilings, dtype=torch.float32):
    elem = torch.empty((), dtype=dtype).element_size()
    (fb, bb), (ff, bf) = bytes_moved(cfg, elem), flops(cfg)
    return {
        "forward_bytes": fb, "backward_bytes": bb, "forward_flops": ff, "backward_flops": bf,
        "forward_floor_ms": max(fb / ceilings["copy_gbps"] / 1e6, ff / ceilings["fp32_tflops"] / 1e9),
        "backward_floor_ms": max(bb / ceilings["copy_gbps"] / 1e6, bf / ceilings["fp32_tflops"] / 1e9),
        "forward_memory_floor_ms": fb / ceilings["copy_gbps"] / 1e6,
        "forward_compute_floor_ms": ff / ceilings["fp32_tflops"] / 1e9,
        "backward_memory_floor_ms": bb / ceilings["copy_gbps"] / 1e6,
        "backward_compute_floor_ms": bf / ceilings["fp32_tflops"] / 1e9,
    }


def markdown(rows, gpu=False):
    head = ("| config | backend | fwd ms | bwd ms | fwd+bwd ms | vs reference | "
            "extra peak MiB | extra vs reference | first call ms |")
    sep = "|" + "---|" * 9
    if gpu:
        head += " fwd GB/s | bwd GB/s |"
        sep += "---|---|"
    lines = [head, sep]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['config']} | {r['backend']} | failed: {r['error']} |")
            continue
        line = (f"| {r['config']} | {r['backend']} | {r['forward_ms']:.2f} | {r['backward_ms']:.2f} | "
                f"{r['fwd_bwd_ms']:.2f} | {_x(r['speedup_vs_reference'])} | "
                f"{_mib(r['extra_bytes'])} | {_pct(r['extra_vs_reference'])} | "
                f"{r['first_call_ms']:.0f} |")
        if gpu:
            line += f" {r['forward_gbps']:.0f} | {r['backward_gbps']:.0f} |"
        lines.append(line)
    return "\n".join(lines)


def _mib(v):
    return "-" if v is None else f"{v / 2**20:.1f}"


def _x(v):
    return "-" if v is None else f"{v:.1f}x"


def _pct(v):
    return "-" if v is None else f"{100 * v:.1f}%"
