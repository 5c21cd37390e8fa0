"""Op-level benchmark: forward, backward and forward+backward times (medians after
warm-up, inputs rotated) and the extra peak memory of every backend, side by side."""

import functools
from dataclasses import dataclass
from typing import Callable, Optional

import torch

from bilateral_slice import available_backends, bilateral_slice_apply
from bilateral_slice.reference import bilateral_slice_apply_reference

from . import configs, counts, floors
from .measure import cpu_peaks_in_subprocess, median_ms, peak_memory

POOL = 3  # input sets rotated through, so that caches do not flatter


def make_inputs(cfg, device, dtype, seed):
    """(grid, guide, input) leaves and an output gradient, drawn on the device itself by its
    own generator (a card's camera-sized inputs took seconds each from the CPU's): the same
    seed gives the same bits under one torch build, which is what bench identity compares."""
    g = torch.Generator(device=device).manual_seed(seed)
    draw = dict(generator=g, dtype=dtype, device=device)
    grid = torch.randn(cfg.B, cfg.Cg, cfg.GD, cfg.GH, cfg.GW, **draw)
    guide = torch.rand(cfg.B, cfg.H, cfg.W, **draw)
    inp = torch.randn(cfg.B, cfg.Cin, cfg.H, cfg.W, **draw)
    gout = torch.randn(cfg.B, cfg.Cout, cfg.H, cfg.W, **draw)
    return [t.requires_grad_() for t in (grid, guide, inp)], gout


@dataclass
class Peer:
    """One thing timed: call(leaves, cfg) runs a forward whose output .backward() takes the
    peer's gout. prepare(leaves, gout), where set, gives the peer its inputs in its own layout,
    once per input set and outside the timing."""

    label: str
    call: Callable
    prepare: Optional[Callable] = None

    def inputs(self, leaves, gout):
        return self.prepare(leaves, gout) if self.prepare else (leaves, gout)


def peers(device, compile_reference, cfg=None):
    """Everything to compare on this device (and, for cfg, this configuration)."""
    out = []
    for backend in available_backends(device):
        out.append(Peer(backend, functools.partial(_call, backend=backend)))
        if backend == "reference" and compile_reference:
            out.append(Peer("reference+compile", _compiled_reference()))
    if cfg is not None and torch.device(device).type == "cuda" and configs.is_rgb_affine(cfg):
        fused = _fused_bilagrid_peer()
        if fused:
            out.append(fused)
    return out


def _call(leaves, cfg, backend):
    grid, guide, inp = leaves
    return bilateral_slice_apply(grid, guide, inp, cfg.groups, cfg.has_offset, cfg.mode, backend)


def peer(label, device, cfg=None):
    found = {p.label: p for p in peers(device, compile_reference=label == "reference+compile", cfg=cfg)}
    if label not in found:
        raise SystemExit(f"no peer {label!r} on {device}; choose from {sorted(found)}")
    return found[label]


def _fused_bilagrid_peer():
    """fused-bilagrid (github.com/harry7557558/fused-bilagrid), the fused CUDA slice of
    bilateral grids in 3D Gaussian splatting, where it is installed: its uniform slice of one
    (1, 12, GD, GH, GW) grid applied to a channel-last (1, 1, H, W, 3) image, whose grey value
    is the guide (computed in its kernel; its backward reaches the image through it)."""
    try:
        import fused_bilagrid
    except ImportError:
        return None

    def prepare(leaves, gout):
        grid, _, inp = leaves
        rgb = inp.detach().permute(0, 2, 3, 1).unsqueeze(1).contiguous().requires_grad_()
        return [grid.detach().clone().requires_grad_(), rgb], gout.permute(0, 2, 3, 1).unsqueeze(1).contiguous()

    def call(leaves, cfg):
        return fused_bilagrid.fused_bilagrid_sample(leaves[0], None, leaves[1])

    return Peer("fused-bilagrid", call, prepare)


def fwd_bwd_peak(cfg, label, device, dtype=torch.float32):
    """Peak memory of one forward+backward (after one warm-up call), and the part of it
    beyond the output and the three gradients."""
    p = peer(label, device, cfg)
    leaves, gout = p.inputs(*make_inputs(cfg, device, dtype, seed=0))
    p.call(leaves, cfg).backward(gout)
    for t in leaves:
        t.grad = None
    peak, _ = peak_memory(lambda: p.call(leaves, cfg).backward(gout), device)
    return peak


def _compiled_reference():
    # A fresh compile per config: a sweep's many shapes would otherwise pass dynamo's
    # recompile limit, after which it silently runs the reference eagerly.
    torch._dynamo.reset()
    compiled = torch.compile(bilateral_slice_apply_reference, dynamic=False)

    def run(leaves, cfg):
        return compiled(*leaves, cfg.groups, cfg.has_offset, cfg.mode)

    return run


def run_config(cfg, device, dtype=torch.float32, compile_reference=False, warmup=3, repeat=10,
               progress=None, memory=True, backends=None):
    inputs = [make_inputs(cfg, device, dtype, seed) for seed in range(POOL)]
    elem = torch.empty((), dtype=dtype).element_size()
    out_bytes = cfg.B * cfg.Cout * cfg.H * cfg.W * elem
    rows, failed = [], []
    for p in peers(device, compile_reference, cfg):
        if backends is not None and p.label not in backends:
            continue
        if progress:
            progress(f"{cfg.name} / {p.label}")
        pool = [p.inputs(leaves, gout) for leaves, gout in inputs]
        grad_bytes = sum(t.numel() * elem for t in pool[0][0])
        state = {"i": 0}

        def next_inputs():
            state["i"] = (state["i"] + 1) % POOL
            leaves, gout = pool[state["i"]]
            for t in leaves:
                t.grad = None
            return leaves, gout

        def forward(arg):
            leaves, _ = arg
            return p.call(leaves, cfg)

        def forward_for_backward():
            leaves, gout = next_inputs()
            return p.call(leaves, cfg), gout

        def backward(arg):
            out, gout = arg
            out.backward(gout)

        def fwd_bwd(arg):
            leaves, gout = arg
            p.call(leaves, cfg).backward(gout)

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
            failed.append({"config": cfg.name, "backend": p.label, "error": str(e).splitlines()[0][:200]})
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            continue
        rows.append({
            "config": cfg.name, "backend": p.label, "first_call_ms": first,
            "forward_ms": t_fwd, "backward_ms": t_bwd, "fwd_bwd_ms": t_all, "peak_bytes": peak,
            "output_and_grad_bytes": out_bytes + grad_bytes,
        })
        del pool
    if device.type == "cpu" and memory:
        jobs = [{"kind": "op", "config": vars(cfg), "peer": r["backend"]} for r in rows]
        for r, peak in zip(rows, cpu_peaks_in_subprocess(jobs)):
            r["peak_bytes"] = peak
    for r in rows:
        r["extra_bytes"] = (max(r["peak_bytes"] - r["output_and_grad_bytes"], 0)
                            if r["peak_bytes"] is not None else None)
    ref = next((r for r in rows if r["backend"] == "reference"), None)
    for r in rows:
        r["speedup_vs_reference"] = ref["fwd_bwd_ms"] / r["fwd_bwd_ms"] if ref else None
        r["extra_vs_reference"] = (r["extra_bytes"] / ref["extra_bytes"]
                                   if ref and ref["extra_bytes"] and r["extra_bytes"] is not None
                                   else None)
    count = counts.op(cfg, elem)
    for r in rows:
        r["forward_gbps"] = count["forward_bytes"] / r["forward_ms"] / 1e6
        r["backward_gbps"] = count["backward_bytes"] / r["backward_ms"] / 1e6
    return rows + failed


def with_baseline(rows, baseline_rows, label):
    """This run's rows with another build's (same machine) after each config's own rows."""
    out = []
    for name in dict.fromkeys(r["config"] for r in rows):
        out += [r for r in rows if r["config"] == name]
        out += [dict(r, backend=f"{r['backend']} ({label})") for r in baseline_rows if r["config"] == name]
    return out


def baseline_note(baseline, label):
    system = baseline.get("system") or {}
    return (f"Rows marked ({label}) are another build measured in the same session on "
            f"{system.get('gpu') or system.get('cpu')}; the other rows are this build.")


def baseline_markdown(rows, baseline_rows, label):
    """Per config and backend: this build's times over the baseline's (below 1: faster)."""
    lines = [f"| config | backend | fwd vs {label} | bwd vs {label} | fwd+bwd vs {label} |", "|---|---|---|---|---|"]
    for r in rows:
        b = next((b for b in baseline_rows if b["config"] == r["config"] and b["backend"] == r["backend"]
                  and "error" not in b), None)
        if b is None or "error" in r:
            continue
        lines.append(f"| {r['config']} | {r['backend']} | {r['forward_ms'] / b['forward_ms']:.3f} | "
                     f"{r['backward_ms'] / b['backward_ms']:.3f} | {r['fwd_bwd_ms'] / b['fwd_bwd_ms']:.3f} |")
    return "\n".join(lines)


def markdown(rows, gpu=False):
    head = (f"| config | backend | fwd ms | bwd ms | fwd+bwd ms | vs reference | {floors.HEADER} | "
            "extra peak MiB | extra vs reference | first call ms |")
    sep = "|" + "---|" * 10
    if gpu:
        head += " fwd GB/s | bwd GB/s |"
        sep += "---|---|"
    lines = [head, sep]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['config']} | {r['backend']} | failed: {r['error']} |")
            continue
        line = (f"| {r['config']} | {r['backend']} | {r['forward_ms']:.2f} | {r['backward_ms']:.2f} | "
                f"{r['fwd_bwd_ms']:.2f} | {_x(r['speedup_vs_reference'])} | {floors.cell(r)} | "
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
