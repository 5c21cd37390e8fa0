"""A literal, loop-by-loop transcription of docs/semantics.md: the oracle that checks
the reference itself on tiny inputs (float64, pure Python arithmetic)."""

import math


def _axis(x, size, cells):
    u = (x + 0.5) * cells / size - 0.5
    k = math.floor(u)
    t = u - k
    clamp = lambda i: min(max(i, 0), cells - 1)  # noqa: E731
    return [(clamp(k), 1 - t), (clamp(k + 1), t)]


def _depth(g, GD, mode):
    if mode == "hdrnet":
        z = g * GD - 0.5
        k = math.floor(z)
        t = z - k
        clamp = lambda i: min(max(i, 0), GD - 1)  # noqa: E731
        return [(clamp(k), 1 - t), (clamp(k + 1), t)]
    z = g * GD
    return [(j, max(0.0, 1 - abs(j - z))) for j in range(GD)]


def bilateral_slice_apply_naive(grid, guide, inp, groups, has_offset, mode):
    """grid, guide, inp: nested lists or tensors (indexed [b][c][z][y][x], [b][y][x],
    [b][c][y][x]); returns out as a nested list [b][co][y][x]."""
    B, Cg, GD, GH, GW = len(grid), len(grid[0]), len(grid[0][0]), len(grid[0][0][0]), len(grid[0][0][0][0])
    Cin, H, W = len(inp[0]), len(inp[0][0]), len(inp[0][0][0])
    kin = Cin // groups
    K = kin + int(has_offset)
    kout = Cg // (groups * K)
    out = [[[[0.0] * W for _ in range(H)] for _ in range(groups * kout)] for _ in range(B)]
    for b in range(B):
        for y in range(H):
            for x in range(W):
                taps = [(zi, yi, xi, wz * wy * wx)
                        for zi, wz in _depth(float(guide[b][y][x]), GD, mode)
                        for yi, wy in _axis(y, H, GH) for xi, wx in _axis(x, W, GW)]
                coef = [sum(w * float(grid[b][c][zi][yi][xi]) for zi, yi, xi, w in taps)
                        for c in range(Cg)]
                for g in range(groups):
                    for o in range(kout):
                        co = g * kout + o
                        acc = sum(coef[co * K + i] * float(inp[b][g * kin + i][y][x])
                                  for i in range(kin))
                        if has_offset:
                            acc += coef[co * K + kin]
                        out[b][co][y][x] = acc
    return out


def slice_apply_at_pixels(grid, guide, inp, groups, has_offset, mode, b, y, x):
    """The contract evaluated at a few pixels only (index tensors b, y, x), in float64
    with torch ops: an oracle for inputs too large for the reference to materialise.
    Returns (out, coef) of shapes (n, Cout) and (n, Cg)."""
    import torch

    grid, guide, inp = grid.double(), guide.double(), inp.double()
    B, Cg, GD, GH, GW = grid.shape
    H, W = guide.shape[-2:]
    kin = inp.shape[1] // groups
    K = kin + int(has_offset)
    kout = Cg // (groups * K)

    def axis(p, size, cells):
        u = (p.double() + 0.5) * cells / size - 0.5
        k = torch.floor(u)
        t = u - k
        k = k.long()
        return [(k.clamp(0, cells - 1), 1 - t), ((k + 1).clamp(0, cells - 1), t)]

    g = guide[b, y, x]
    if mode == "hdrnet":
        z = g * GD - 0.5
        k = torch.floor(z)
        t = z - k
        k = k.long()
        depth = [(k.clamp(0, GD - 1), 1 - t), ((k + 1).clamp(0, GD - 1), t)]
    else:
        z = g * GD
        depth = [(torch.full_like(b, j), torch.relu(1 - (j - z).abs())) for j in range(GD)]
    coef = 0
    for zi, wz in depth:
        for yi, wy in axis(y, H, GH):
            for xi, wx in axis(x, W, GW):
                coef = coef + (wz * wy * wx)[:, None] * grid[b, :, zi, yi, xi]
    coef = coef.view(-1, groups, kout, K)
    v = inp[b, :, y, x].view(-1, groups, 1, kin)
    out = (coef[..., :kin] * v).sum(-1)
    if has_offset:
        out = out + coef[..., kin]
    return out.reshape(-1, groups * kout), coef.reshape(-1, Cg)
