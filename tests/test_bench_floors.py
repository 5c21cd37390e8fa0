"""bench/counts.py's FLOP and byte counts against loops that compute the ops (checked against the
reference's outputs and gradients) and count their own arithmetic; `python -m bench floors` on
tiny sizes; bench op's and bench bilagrid's "x floor" column with a floors table and without."""

import functools
import json
import math
import operator
import subprocess
import sys

import pytest
import torch

from bench import bilagrid as bench_bilagrid
from bench import configs, counts, floors
from bilateral_slice import bilagrid as bg
from bilateral_slice import bilateral_slice_apply


class Num:
    """A value that counts every add, subtract and multiply it takes part in (Num.ops)."""

    ops = 0

    def __init__(self, v):
        self.v = v

    def _op(self, other, f):
        Num.ops += 1
        return Num(f(self.v, other.v if isinstance(other, Num) else other))

    def __add__(self, o):
        return self._op(o, operator.add)

    def __sub__(self, o):
        return self._op(o, operator.sub)

    def __rsub__(self, o):
        return self._op(o, lambda a, b: b - a)

    def __mul__(self, o):
        return self._op(o, operator.mul)

    __radd__, __rmul__ = __add__, __mul__


def total(terms):
    return functools.reduce(operator.add, terms)  # no 0 + first: that add is not the formula's


def axis(t, lo, hi):
    """The two taps of one axis from its position's fraction t (counted from here on)."""
    t = Num(t)
    return [(lo, 1 - t), (hi, t)]


def weights(zs, ys, xs):
    """The eight taps (z, y, x, w) and the four spatial ones (y, x, w_yx): 4 + 8 products."""
    spatial = [(y, x, wy * wx) for y, wy in ys for x, wx in xs]
    return [(z, y, x, wz * wyx) for z, wz in zs for y, x, wyx in spatial], spatial


def taps(u, cells):
    """A position's fraction and its lower and upper cells, clamped (docs/semantics.md); the
    position's own arithmetic is not counted."""
    k = math.floor(u)
    return u - k, min(max(k, 0), cells - 1), min(max(k + 1, 0), cells - 1)


def op_counted(grid, guide, inp, gout, cfg):
    """bilateral_slice_apply (hdrnet mode, guide inside the bins) and its three gradients, pixel by
    pixel: (out, grad_grid, grad_guide, grad_input, forward ops, backward ops)."""
    B, Cg, GD, GH, GW = grid.shape
    kin, kout, K = cfg.Cin // cfg.groups, cfg.Cout // cfg.groups, cfg.Cin // cfg.groups + cfg.has_offset
    val = lambda t, *i: Num(float(t[i]))  # noqa: E731 (a value read: its arithmetic is counted)
    out = torch.zeros(B, cfg.Cout, cfg.H, cfg.W, dtype=torch.float64)
    g_grid, g_guide, g_inp = {}, torch.zeros_like(guide), torch.zeros_like(inp)
    pixels = [(b, y, x) for b in range(B) for y in range(cfg.H) for x in range(cfg.W)]

    def pixel_taps(b, y, x):
        tz, z0, z1 = taps(float(guide[b, y, x]) * GD - 0.5, GD)
        ty, y0, y1 = taps((y + 0.5) * GH / cfg.H - 0.5, GH)
        tx, x0, x1 = taps((x + 0.5) * GW / cfg.W - 0.5, GW)
        return weights(axis(tz, z0, z1), axis(ty, y0, y1), axis(tx, x0, x1)), (z0, z1)

    Num.ops = 0
    for b, y, x in pixels:
        (w, _), _ = pixel_taps(b, y, x)
        A = [total(wk * val(grid, b, c, zk, yk, xk) for zk, yk, xk, wk in w) for c in range(Cg)]
        for co in range(cfg.Cout):
            g = co // kout
            acc = total(A[co * K + i] * val(inp, b, g * kin + i, y, x) for i in range(kin))
            out[b, co, y, x] = (acc + A[co * K + kin] if cfg.has_offset else acc).v
    forward = Num.ops
    Num.ops = 0
    for b, y, x in pixels:
        (w, spatial), (z0, z1) = pixel_taps(b, y, x)
        ins = [c for c in range(Cg) if c % K < kin]  # the coefficients that multiply an input
        A = {c: total(wk * val(grid, b, c, zk, yk, xk) for zk, yk, xk, wk in w) for c in ins}
        gA = [val(gout, b, c // K, y, x) * val(inp, b, (c // K) // kout * kin + c % K, y, x) if c % K < kin
              else val(gout, b, c // K, y, x) for c in range(Cg)]
        for ci in range(cfg.Cin):
            g, i = divmod(ci, kin)
            outputs = range(g * kout, (g + 1) * kout)
            g_inp[b, ci, y, x] = total(A[co * K + i] * val(gout, b, co, y, x) for co in outputs).v
        for c in range(Cg):
            for zk, yk, xk, wk in w:
                g_grid[b, c, zk, yk, xk] = g_grid.get((b, c, zk, yk, xk), 0.0) + wk * gA[c]
        slopes = [total(wyx * (val(grid, b, c, z1, yk, xk) - val(grid, b, c, z0, yk, xk))
                        for yk, xk, wyx in spatial) for c in range(Cg)]
        g_guide[b, y, x] = (total(s * g for s, g in zip(slopes, gA)) * GD).v
    return out, dense(g_grid, grid), g_guide, g_inp, forward, Num.ops


def dense(sums, like):
    """A gradient summed cell by cell into a dict, as a tensor of `like`'s shape."""
    out = torch.zeros_like(like)
    for index, v in sums.items():
        out[index] = v.v
    return out


@pytest.mark.parametrize("cfg", [configs.OpConfig("tiny", 1, 4, 6, 2, True, "hdrnet", 3, 2, 3, 3, 4),
                                 configs.OpConfig("tiny", 2, 4, 4, 2, False, "hdrnet", 2, 3, 2, 2, 3)])
def test_op_counts_are_those_of_a_loop_that_computes_the_op(cfg):
    g = torch.Generator().manual_seed(0)
    grid = torch.randn(cfg.B, cfg.Cg, cfg.GD, cfg.GH, cfg.GW, generator=g, dtype=torch.float64)
    guide = 0.1 + 0.8 * torch.rand(cfg.B, cfg.H, cfg.W, generator=g, dtype=torch.float64)  # inside the bins
    inp = torch.randn(cfg.B, cfg.Cin, cfg.H, cfg.W, generator=g, dtype=torch.float64)
    gout = torch.randn(cfg.B, cfg.Cout, cfg.H, cfg.W, generator=g, dtype=torch.float64)
    out, g_grid, g_guide, g_inp, forward, backward = op_counted(grid, guide, inp, gout, cfg)
    leaves = [t.clone().requires_grad_() for t in (grid, guide, inp)]
    ref = bilateral_slice_apply(*leaves, cfg.groups, cfg.has_offset, cfg.mode, backend="reference")
    ref.backward(gout)
    for mine, theirs in zip((out, g_grid, g_guide, g_inp), (ref,) + tuple(t.grad for t in leaves)):
        torch.testing.assert_close(mine, theirs.detach(), rtol=1e-10, atol=1e-10)
    c = counts.op(cfg, elem=8)
    assert (c["forward_flops"], c["backward_flops"]) == (forward, backward)
    reads = grid.numel() + guide.numel() + inp.numel()
    assert c["forward_bytes"] == 8 * (reads + out.numel())
    assert c["backward_bytes"] == 8 * (reads + gout.numel() + grid.numel() + guide.numel() + inp.numel())


def bilagrid_counted(grids, rgb, gout):
    """bilagrid's slice of one grid with xy=None and the grids' and rgb's gradients, pixel by
    pixel: (out, grad_grids, grad_rgb, forward ops, backward ops)."""
    _, _, L, GH, GW = grids.shape
    _, H, W, _ = rgb.shape
    val = lambda t, *i: Num(float(t[i]))  # noqa: E731
    luma = (0.299, 0.587, 0.114)
    out, g_rgb = torch.zeros_like(rgb), torch.zeros_like(rgb)
    g_grid = {}

    def pixel(y, x):
        c = [val(rgb, 0, y, x, j) for j in range(3)]
        gray = (luma[0] * c[0] + luma[1] * c[1]) + luma[2] * c[2]
        tz, z0, z1 = taps(min(max(gray.v * (L - 1), 0.0), L - 1), L)  # the position: uncounted
        ty, y0, y1 = taps((y + 0.5) / H * (GH - 1), GH)
        tx, x0, x1 = taps((x + 0.5) / W * (GW - 1), GW)
        return c, weights(axis(tz, z0, z1), axis(ty, y0, y1), axis(tx, x0, x1)), (z0, z1)

    Num.ops = 0
    for y in range(H):
        for x in range(W):
            c, (w, _), _ = pixel(y, x)
            A = [total(wk * val(grids, 0, j, zk, yk, xk) for zk, yk, xk, wk in w) for j in range(12)]
            for k in range(3):
                out[0, y, x, k] = (((A[4 * k] * c[0] + A[4 * k + 1] * c[1]) + A[4 * k + 2] * c[2]) + A[4 * k + 3]).v
    forward = Num.ops
    Num.ops = 0
    for y in range(H):
        for x in range(W):
            c, (w, spatial), (z0, z1) = pixel(y, x)
            A = {j: total(wk * val(grids, 0, j, zk, yk, xk) for zk, yk, xk, wk in w) for j in range(12) if j % 4 < 3}
            go = [val(gout, 0, y, x, k) for k in range(3)]
            gA = [go[j // 4] * c[j % 4] if j % 4 < 3 else go[j // 4] for j in range(12)]
            grad = [total(go[k] * A[4 * k + i] for k in range(3)) for i in range(3)]
            for j in range(12):
                for zk, yk, xk, wk in w:
                    g_grid[0, j, zk, yk, xk] = g_grid.get((0, j, zk, yk, xk), 0.0) + wk * gA[j]
            slopes = [total(wyx * (val(grids, 0, j, z1, yk, xk) - val(grids, 0, j, z0, yk, xk))
                            for yk, xk, wyx in spatial) for j in range(12)]
            g_gray = total(s * g for s, g in zip(slopes, gA)) * (L - 1)
            for i in range(3):
                g_rgb[0, y, x, i] = (grad[i] + g_gray * luma[i]).v
    return out, dense(g_grid, grids), g_rgb, forward, Num.ops


def test_bilagrid_counts_are_those_of_a_loop_that_computes_the_slice():
    g = torch.Generator().manual_seed(0)
    grids = bg.BilateralGrid(1, 3, 2, 3).grids.detach().double()
    grids = grids + 0.3 * torch.randn(grids.shape, generator=g, dtype=torch.float64)
    rgb = 0.05 + 0.9 * torch.rand(1, 3, 4, 3, generator=g, dtype=torch.float64)  # gray inside the bins
    gout = torch.randn(1, 3, 4, 3, generator=g, dtype=torch.float64)
    out, g_grids, g_rgb, forward, backward = bilagrid_counted(grids, rgb, gout)
    leaves = [grids.clone().requires_grad_(), rgb.clone().requires_grad_()]
    ref = bg.slice(leaves[0], None, leaves[1], torch.zeros(1, 1, dtype=torch.long), backend="reference")["rgb"]
    ref.backward(gout)
    for mine, theirs in zip((out, g_grids, g_rgb), (ref, leaves[0].grad, leaves[1].grad)):
        torch.testing.assert_close(mine, theirs.detach(), rtol=1e-10, atol=1e-10)
    for explicit, xy in ((False, 0), (True, 2)):
        c = counts.bilagrid(3, 4, 3, 2, 3, explicit, elem=8)
        assert (c["forward_flops"], c["backward_flops"]) == (forward, backward)
        assert c["forward_bytes"] == 8 * (grids.numel() + rgb.numel() + xy * 12 + out.numel())
        assert c["backward_bytes"] == 8 * (2 * grids.numel() + rgb.numel() + xy * 12 + gout.numel() + rgb.numel())


TINY_FLOORS = ["--gemm-n", "64", "--copy-mib", "1", "--fma-iters", "1000", "--warmup", "0", "--repeat", "1"]


def test_floors_command_writes_its_table(tmp_path):
    subprocess.run([sys.executable, "-m", "bench", "floors", *TINY_FLOORS, "--out", str(tmp_path)], check=True,
                   capture_output=True, text=True, timeout=300)
    result = json.loads((tmp_path / "floors_cpu.json").read_text())
    assert result["plan"] == {"gemm_n": 64, "copy_mib": 1, "fma_iters": 1000}
    assert result["gemm"]["gflops"] > 0 and result["copy"]["gbps"] > 0
    assert result["system"]["cpu_threads"] == torch.get_num_threads()
    text = (tmp_path / "floors_cpu.md").read_text()
    assert "| fp32 GEMM | torch.mm of 64 x 64 float32" in text and "| copy | dst.copy_(src) of 1 MiB" in text
    assert "| fma |" in text and "floors_cpu" in (tmp_path / "system.txt").read_text()
    found, source = floors.load(str(tmp_path), "cpu", result["system"])
    assert found == result and source.endswith("floors_cpu.json")
    other = dict(result["system"], cpu_threads=result["system"]["cpu_threads"] + 1)
    found, why = floors.load(str(tmp_path), "cpu", other)
    assert found is None and "another machine" in why and "cpu_threads" in why


def _bench(argv):
    from bench.__main__ import _parser, run_bilagrid, run_floors, run_op

    args = _parser().parse_args(argv)
    {"floors": run_floors, "op": run_op, "bilagrid": run_bilagrid}[args.command](args)


def _floor_ms(count, table, p):
    """max(FLOPs / GEMM rate, bytes / copy bandwidth) in ms, from the floors table's rates."""
    return max(count[f"{p}_flops"] / (table["gemm"]["gflops"] * 1e6),
               count[f"{p}_bytes"] / (table["copy"]["gbps"] * 1e6))


def test_op_benchmark_times_each_row_against_the_floors_of_its_folder(tmp_path, monkeypatch):
    tiny = configs.OpConfig("tiny", 1, 4, 4, 2, False, "llt", 2, 2, 2, 16, 16)
    monkeypatch.setattr(configs, "configs_for", lambda device_type: {"tiny": tiny})
    argv = ["op", "--warmup", "0", "--repeat", "1", "--backends", "reference"]
    _bench(argv + ["--out", str(tmp_path / "none")])
    text = (tmp_path / "none" / "op_cpu.md").read_text()
    assert f"| {floors.HEADER} |" in text and "| 1.0x | - |" in text and "'-', no floors of this machine" in text
    assert json.loads((tmp_path / "none" / "op_cpu.json").read_text())["rows"][0]["fwd_bwd_x_floor"] is None
    _bench(["floors", *TINY_FLOORS, "--out", str(tmp_path / "with")])
    _bench(argv + ["--out", str(tmp_path / "with")])
    result = json.loads((tmp_path / "with" / "op_cpu.json").read_text())
    row, table = result["rows"][0], result["floors"]["table"]
    count = counts.op(tiny)
    for p in ("forward", "backward"):
        assert row[f"{p}_x_floor"] == pytest.approx(row[f"{p}_ms"] / _floor_ms(count, table, p))
    both = _floor_ms(count, table, "forward") + _floor_ms(count, table, "backward")
    assert row["fwd_bwd_x_floor"] == pytest.approx(row["fwd_bwd_ms"] / both)
    text = (tmp_path / "with" / "op_cpu.md").read_text()
    assert f"| 1.0x | {floors.cell(row)} |" in text and "Floors from " in text
    # --measure-floors: measured in the run (here at tiny sizes), whatever the folder holds
    monkeypatch.setitem(floors.PLAN, "cpu", {"gemm_n": 64, "copy_mib": 1, "fma_iters": 1000})
    _bench(argv + ["--measure-floors", "--out", str(tmp_path / "none")])
    result = json.loads((tmp_path / "none" / "op_cpu.json").read_text())
    assert result["floors"]["source"] == "this run (--measure-floors)"
    assert result["floors"]["table"]["plan"]["gemm_n"] == 64 and result["rows"][0]["fwd_bwd_x_floor"] > 0


def test_bilagrid_benchmark_times_each_row_against_the_floors_of_its_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_bilagrid, "IMAGES", {"12x8": (8, 12)})
    monkeypatch.setattr(bench_bilagrid, "GRIDS", {"16x16x8": (16, 16, 8)})  # the TV loss's grid too
    monkeypatch.setattr(bench_bilagrid, "TV_GRIDS", (2,))
    # the peaks' child process would not see the tiny image; memory is not what is tested here
    monkeypatch.setattr(bench_bilagrid, "cpu_peaks_in_subprocess", lambda jobs: [1] * len(jobs))
    argv = ["bilagrid", "--warmup", "0", "--repeat", "1"]
    _bench(argv + ["--out", str(tmp_path / "none")])
    text = (tmp_path / "none" / "bilagrid_cpu.md").read_text()
    assert f"| {floors.HEADER} |" in text and "x | - |" in text and "'-', no floors of this machine" in text
    _bench(["floors", *TINY_FLOORS, "--out", str(tmp_path / "with")])
    _bench(argv + ["--out", str(tmp_path / "with")])
    result = json.loads((tmp_path / "with" / "bilagrid_cpu.json").read_text())
    table = result["floors"]["table"]
    for row in result["rows"]:
        count = counts.bilagrid(8, 12, 16, 16, 8, row["xy"] == "explicit")
        assert row["forward_x_floor"] == pytest.approx(row["forward_ms"] / _floor_ms(count, table, "forward"))
        assert f"x | {floors.cell(row)} |" in (tmp_path / "with" / "bilagrid_cpu.md").read_text()
