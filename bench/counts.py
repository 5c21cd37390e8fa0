"""FLOP and byte counts of one call of the benchmarked ops, from the shapes alone: the one home
of the formulas that bench op's and bench bilagrid's floors divide (docs/design.md, "Floors").

How they are counted (tests/test_bench_floors.py counts the same loops by running them):
- a FLOP is one add, subtract or multiply of values; a fused multiply-add is two;
- per pixel, from each axis's fraction t on (1 - t, the tap weights, ...); the position
  arithmetic before it (scale, offset, floor, clamp) and all index work are not counted: a few
  operations a pixel, and the kernels take the spatial ones from per-row and per-column tables;
- each formula of docs/semantics.md in its cheapest form: where a backend runs a dearer order
  for its bits (the guide's depth slopes as two products, not one difference) the count does
  not follow it, so that the floor stays below every backend;
- the backward gives every gradient the benchmarks ask for (bilateral_slice_apply: grid, guide
  and input; bilagrid: grids and rgb, not xy), re-slicing the coefficients it needs (nothing per
  pixel is stored: the fused formulation); the offsets' coefficients enter no gradient, so it
  re-slices only those that multiply an input;
- bytes: every tensor a pass reads read once and every tensor it writes written once, at the
  dtype's size; no workspace, no re-read.
"""

WEIGHTS = 3 + 4 + 8  # a pixel's 1 - t on three axes, the 4 spatial products w_y w_x, then 8 with w_z
BLEND = 8 + 7  # one coefficient from its eight taps: 8 products, 7 adds
SLOPE = 4 * 2 + 3  # one coefficient's depth slope: w_yx (v_upper - v_lower) per spatial tap, 4 added
GRAY = 3 + 2  # 0.299 r + 0.587 g + 0.114 b


def op(cfg, elem=4):
    """bilateral_slice_apply at an OpConfig (bench/configs.py): forward and backward FLOPs and
    bytes. Per pixel: the tap weights; Cg coefficients blended; Cout outputs of kin products,
    kin - 1 adds and the offset's add. Backward: the weights and the M = Cout kin coefficients
    that multiply inputs again, their gradients grad_out * input, the input gradient (kout products
    a channel), the grid gradient (a product and an add a tap and coefficient), the guide gradient
    (each coefficient's depth slope times its gradient, summed, times GD)."""
    pix = cfg.B * cfg.H * cfg.W
    kin, kout, off = cfg.Cin // cfg.groups, cfg.Cout // cfg.groups, int(cfg.has_offset)
    Cg, M = cfg.Cg, cfg.Cout * kin
    forward = WEIGHTS + BLEND * Cg + cfg.Cout * (2 * kin - 1 + off)
    backward = (WEIGHTS + BLEND * M + M + cfg.Cin * (2 * kout - 1) + 2 * 8 * Cg
                + SLOPE * Cg + (2 * Cg - 1) + 1)
    grid = cfg.B * Cg * cfg.GD * cfg.GH * cfg.GW
    return {"forward_flops": pix * forward, "backward_flops": pix * backward,
            # read grid, guide, input; write the output
            "forward_bytes": elem * (grid + pix * (1 + cfg.Cin + cfg.Cout)),
            # read grid, guide, input, grad_out; write the three gradients
            "backward_bytes": elem * (2 * grid + pix * (2 + 2 * cfg.Cin + cfg.Cout))}


def bilagrid(H, W, grid_X, grid_Y, grid_L, explicit_xy, elem=4):
    """bilateral_slice.bilagrid's slice of one (1, 12, L, Y, X) grid applied to one H x W image
    (bench bilagrid's rows): forward and backward FLOPs and bytes. Per pixel: the gray guide, the
    tap weights, 12 coefficients blended, 3 outputs of 3 products and 3 adds. Backward: the guide
    and weights again and the 9 matrix coefficients, their gradients grad_out[k] * c_j, rgb's
    gradient through the matrix (3 products, 2 adds a channel), the grid gradient, the guide's
    (12 depth slopes times the coefficients' gradients, summed, times L - 1) and its share of rgb's
    gradient (a product and an add a channel). Explicit xy adds its reads, not FLOPs (positions)."""
    pix = H * W
    forward = GRAY + WEIGHTS + BLEND * 12 + 3 * (3 + 3)
    backward = (GRAY + WEIGHTS + BLEND * 9 + 9 + 3 * (3 + 2) + 2 * 8 * 12
                + SLOPE * 12 + (2 * 12 - 1) + 1 + 3 * 2)
    grid = 12 * grid_L * grid_Y * grid_X
    xy = 2 if explicit_xy else 0
    return {"forward_flops": pix * forward, "backward_flops": pix * backward,
            # read the grid, rgb (and xy); write the output
            "forward_bytes": elem * (grid + pix * (3 + xy + 3)),
            # read the grid, rgb (and xy), grad_out; write the grid's and rgb's gradients
            "backward_bytes": elem * (2 * grid + pix * (3 + xy + 3 + 3))}
