"""The n_grid x n_group sweep: what these hyper-parameters cost in memory and time, at
op level (every backend) and at model level (the GAVE encoder, fused vs reference
slicing), with tables, JSON and PNG plots. The paper's supplementary reports, for its
materialising implementation, +12.8% GPU memory for n_grid 4 over 3 and +42.5% peak
memory for n_group 8 over 16."""

import torch

from . import encoder, op
from .configs import OpConfig

N_GRIDS = (2, 3, 4)
N_GROUPS = (8, 16, 32)
SIZES = ((128, 128), (240, 320), (480, 640))
BASE = (3, 16)  # the released defaults, against which the others are relative
PAPER = {"n_grid 4 vs 3": 12.8, "n_group 8 vs 16": 42.5}


def op_config(n_grid, n_group, H, W, B):
    """The LLT op of GAVE: 64 visual channels, grid at 1/8 resolution."""
    return OpConfig(f"grid{n_grid}-group{n_group}-{H}x{W}", B, 64, 64, n_group, False, "llt",
                    n_grid, max(1, H // 8), max(1, W // 8), H, W)


def plan(device, quick):
    if quick:
        return {"B": 1, "sizes": ((64, 64),), "encoder_size": 64, "warmup": 1, "repeat": 2}
    # 27 op configs, each compiling the reference afresh: few repeats (still medians after warm-up)
    if device.type == "cuda":
        return {"B": 8, "sizes": SIZES, "encoder_size": 128, "warmup": 2, "repeat": 5}
    return {"B": 2, "sizes": SIZES, "encoder_size": 128, "warmup": 1, "repeat": 5}


def run(device, quick=False, compile_reference=False, progress=None, partial=None, sizes=None, encoder_part=True,
        grids=None):
    """The sweep, the encoder (the headline) first; `partial(result_so_far)` after each
    config, so that a run cut short still leaves its measurements. `sizes`, `grids` (the
    op part's n_grid values) and `encoder_part` select a part of the plan (long CPU runs
    are split; see merge)."""
    p = plan(device, quick)
    if sizes:
        p["sizes"] = tuple(tuple(hw) for hw in sizes)
    if not encoder_part:
        p["encoder_size"] = None
    p["grids"] = list(grids) if grids else None  # None: every n_grid
    op_rows, enc_rows = [], []

    def so_far():
        return {"plan": {**p, "sizes": [list(hw) for hw in p["sizes"]]}, "op": op_rows, "encoder": enc_rows}

    for n_grid in N_GRIDS if encoder_part else ():
        for n_group in N_GROUPS:
            if progress:
                progress(f"encoder grid{n_grid}-group{n_group}")
            enc_rows += encoder.run(device, p["B"], p["encoder_size"], n_grid, n_group,
                                    warmup=p["warmup"], repeat=p["repeat"])
            if partial:
                partial(so_far())
    for H, W in p["sizes"]:
        for n_grid in grids or N_GRIDS:
            for n_group in N_GROUPS:
                cfg = op_config(n_grid, n_group, H, W, p["B"])
                if progress:
                    progress(f"op {cfg.name}")
                for r in op.run_config(cfg, device, compile_reference=compile_reference,
                                       warmup=p["warmup"], repeat=p["repeat"]):
                    op_rows.append(dict(r, n_grid=n_grid, n_group=n_group, H=H, W=W))
                if partial:
                    partial(so_far())
    return dict(so_far(), headline=headline(enc_rows))


def merge(results):
    """One result from runs of parts of one plan (the same device and batch): the rows of
    each later run are added where the earlier ones have none for that configuration."""
    out = {k: v for k, v in results[0].items()}
    out["plan"] = dict(out["plan"], sizes=[list(hw) for hw in out["plan"]["sizes"]])
    out["op"], out["encoder"] = list(out["op"]), list(out["encoder"])
    for other in results[1:]:
        if other["plan"]["B"] != out["plan"]["B"] or other["system"].get("gpu") != out["system"].get("gpu"):
            raise ValueError("merge: the runs differ in batch size or device")
        for part, key in (("op", lambda r: (r["n_grid"], r["n_group"], r["H"], r["W"], r["backend"])),
                          ("encoder", lambda r: (r["n_grid"], r["n_group"], r["backend"]))):
            have = {key(r) for r in out[part]}
            out[part] += [r for r in other[part] if key(r) not in have]
        out["plan"]["sizes"] += [list(hw) for hw in other["plan"]["sizes"] if list(hw) not in out["plan"]["sizes"]]
        grids = (out["plan"].get("grids"), other["plan"].get("grids"))
        out["plan"]["grids"] = None if None in grids else sorted(set(grids[0]) | set(grids[1]))
        out["plan"]["encoder_size"] = out["plan"].get("encoder_size") or other["plan"].get("encoder_size")
    return out


def completeness(result):
    """How much of the plan a result holds (a partial one, cut short, holds less)."""
    plan = result["plan"]
    sizes = {tuple(hw) for hw in plan["sizes"]}
    grids = plan.get("grids") or N_GRIDS
    op_done = {(r["n_grid"], r["n_group"], r["H"], r["W"]) for r in result["op"]}
    enc_done = {(r["n_grid"], r["n_group"]) for r in result["encoder"]}
    enc_planned = len(N_GRIDS) * len(N_GROUPS) if plan.get("encoder_size", 1) else 0
    return {"op": len(op_done), "op_planned": len(grids) * len(N_GROUPS) * len(sizes),
            "encoder": len(enc_done), "encoder_planned": enc_planned}


# (name, (n_grid, n_group)) of the settings compared with BASE
CHANGES = (("n_grid 2 vs 3", (2, 16)), ("n_grid 4 vs 3", (4, 16)),
           ("n_group 8 vs 16", (3, 8)), ("n_group 32 vs 16", (3, 32)))


def headline(enc_rows):
    """Encoder level, per backend and change against BASE: relative peak memory and time
    (percent) and the extra peak memory in MiB. Changes whose rows are missing (a run cut
    short) are left out."""
    out = {}
    for backend in encoder.BACKENDS:
        at = {(r["n_grid"], r["n_group"]): r for r in enc_rows if r["backend"] == backend}
        out[backend] = {}
        for change, setting in CHANGES:
            if setting not in at or BASE not in at:
                continue
            new, base = at[setting], at[BASE]
            out[backend][change] = {
                "memory_pct": 100.0 * (new["peak_bytes"] / base["peak_bytes"] - 1),
                "extra_mib": (new["peak_bytes"] - base["peak_bytes"]) / 2**20,
                "time_pct": 100.0 * (new["step_ms"] / base["step_ms"] - 1)}
    return out


def headline_markdown(h):
    """The README's table: the cost of each change for the reference and the fused op."""
    lines = ["| change | paper (materialising) | reference memory | fused memory | fused extra / reference extra "
             "| reference time | fused time |", "|---|---|---|---|---|---|---|"]
    for change, _ in CHANGES:
        if change not in h.get("reference", {}) or change not in h.get("native", {}):
            continue
        ref, fused = h["reference"][change], h["native"][change]
        paper = f"+{PAPER[change]}%" if change in PAPER else "-"
        ratio = (f"{fused['extra_mib'] / ref['extra_mib']:.2f}" if ref["extra_mib"] > 0 else "-")
        lines.append(f"| {change} | {paper} | {ref['memory_pct']:+.1f}% ({ref['extra_mib']:+.0f} MiB) | "
                     f"{fused['memory_pct']:+.1f}% ({fused['extra_mib']:+.0f} MiB) | {ratio} | "
                     f"{ref['time_pct']:+.1f}% | {fused['time_pct']:+.1f}% |")
    return "\n".join(lines)


def markdown(result):
    h = result["headline"]
    c = completeness(result)
    lines = []
    if c["op"] < c["op_planned"] or c["encoder"] < c["encoder_planned"]:
        lines += [f"Cut short: {c['encoder']} of {c['encoder_planned']} encoder and {c['op']} of "
                  f"{c['op_planned']} op configurations measured.", ""]
    lines += ["## Encoder: relative cost against n_grid=3, n_group=16 (same run)", "",
              "Peak memory and forward+backward time of the GAVE encoder on both views; the extra "
              "peak memory of a change in MiB, and the fused op's extra as a share of the reference's.",
              "", headline_markdown(h)]
    lines += ["", "## Encoder: forward+backward of both views", "", encoder.markdown(result["encoder"]), "",
              "## Op", "", "| n_grid | n_group | size | backend | fwd ms | bwd ms | fwd+bwd ms | peak MiB |",
              "|---|---|---|---|---|---|---|---|"]
    for r in result["op"]:
        if "error" in r:
            lines.append(f"| {r['n_grid']} | {r['n_group']} | {r['H']}x{r['W']} | {r['backend']} | "
                         f"failed: {r['error']} | | | |")
            continue
        peak = "-" if r["peak_bytes"] is None else f"{r['peak_bytes'] / 2**20:.1f}"
        lines.append(f"| {r['n_grid']} | {r['n_group']} | {r['H']}x{r['W']} | {r['backend']} | "
                     f"{r['forward_ms']:.2f} | {r['backward_ms']:.2f} | {r['fwd_bwd_ms']:.2f} | {peak} |")
    return "\n".join(lines)


def plot(result, path):
    """Peak memory and time of the encoder against n_group (n_grid = 3) and n_grid
    (n_group = 16), one line per slicing backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["encoder"]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for col, (axis_name, values, fixed) in enumerate((("n_group", N_GROUPS, ("n_grid", 3)),
                                                      ("n_grid", N_GRIDS, ("n_group", 16)))):
        for row, (key, label, scale) in enumerate((("peak_bytes", "peak memory (MiB)", 2**20),
                                                   ("step_ms", "forward+backward (ms)", 1))):
            ax = axes[row][col]
            for backend in encoder.BACKENDS:
                pts = sorted((r[axis_name], r[key] / scale) for r in rows
                             if r["backend"] == backend and r[fixed[0]] == fixed[1])
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o",
                        label="fused op" if backend == "native" else "reference (materialised)")
            ax.set_xlabel(f"{axis_name} ({fixed[0]} = {fixed[1]})")
            ax.set_xticks(values)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            ax.legend()
    p = result["plan"]
    fig.suptitle(f"GAVE encoder, both views, B={p['B']}, {p['encoder_size']}x{p['encoder_size']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_op(result, path):
    """Op level, one row of panels per image size: peak memory and forward+backward time
    against n_group (n_grid = 3) and n_grid (n_group = 16), one line per backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in result["op"] if "error" not in r]
    sizes = sorted({(r["H"], r["W"]) for r in rows})
    backends = list(dict.fromkeys(r["backend"] for r in rows))
    fig, axes = plt.subplots(len(sizes), 4, figsize=(16, 3.6 * len(sizes)), squeeze=False)
    for i, (H, W) in enumerate(sizes):
        panels = (("n_group", N_GROUPS, ("n_grid", 3)), ("n_grid", N_GRIDS, ("n_group", 16)))
        for j, ((axis_name, values, fixed), (key, label, scale)) in enumerate(
                (a, m) for m in (("peak_bytes", "peak MiB", 2**20), ("fwd_bwd_ms", "fwd+bwd ms", 1))
                for a in panels):
            ax = axes[i][j]
            for backend in backends:
                pts = sorted((r[axis_name], r[key] / scale) for r in rows
                             if r["backend"] == backend and r[fixed[0]] == fixed[1] and (r["H"], r["W"]) == (H, W)
                             and r[key] is not None)
                if pts:
                    ax.plot([q[0] for q in pts], [q[1] for q in pts], marker="o", label=backend)
            ax.set_xticks(values)
            ax.set_xlabel(f"{axis_name} ({fixed[0]} = {fixed[1]})")
            ax.set_ylabel(label)
            ax.set_yscale("log")
            ax.set_title(f"{H}x{W}")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.suptitle(f"bilateral_slice op, B={result['plan']['B']}, 64 channels")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
