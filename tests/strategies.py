"""Hypothesis strategies for op inputs drawn as the contract allows."""

import torch
from hypothesis import strategies as st


@st.composite
def op_cases(draw, max_hw=40, max_cell=8, max_k=8):
    """A dict of sizes and settings; tensors are made by make_tensors from its seed."""
    groups = draw(st.integers(1, max_k))
    kin = draw(st.integers(1, max_k))
    kout = draw(st.integers(1, max_k))
    # Keep the total channel count small: it does not change the arithmetic exercised.
    while groups * kin * kout > 96 and kout > 1:
        kout -= 1
    return dict(
        B=draw(st.integers(1, 3)), groups=groups, kin=kin, kout=kout,
        has_offset=draw(st.booleans()), mode=draw(st.sampled_from(["hdrnet", "llt"])),
        GD=draw(st.integers(1, max_cell)), GH=draw(st.integers(1, max_cell)),
        GW=draw(st.integers(1, max_cell)), H=draw(st.integers(1, max_hw)),
        W=draw(st.integers(1, max_hw)),
        guide_range=draw(st.sampled_from([(0.0, 1.0), (-0.5, 1.5)])),
        seed=draw(st.integers(0, 2**31 - 1)),
    )


@st.composite
def fixed_shape_cases(draw, max_hw=80, max_cell=8):
    """Cases of the group shapes that the CUDA backend has compile-time kernels for (LLT's
    2, 4 or 8 inputs a group without offset, HDRNet's 3 with), which op_cases reaches
    rarely: with cells a few pixels wide they take the row-blending kernels (several
    block rows and columns, partial ones, channel chunks shorter than 16)."""
    kin, has_offset = draw(st.sampled_from([(2, False), (4, False), (8, False), (3, True)]))
    return dict(
        B=draw(st.integers(1, 3)), groups=draw(st.integers(1, 10)), kin=kin,
        kout=draw(st.integers(1, 4)), has_offset=has_offset,
        mode=draw(st.sampled_from(["hdrnet", "llt"])), GD=draw(st.integers(1, 4)),
        GH=draw(st.integers(1, max_cell)), GW=draw(st.integers(1, max_cell)),
        H=draw(st.integers(1, max_hw // 2)), W=draw(st.integers(1, max_hw)),
        guide_range=draw(st.sampled_from([(0.0, 1.0), (-0.5, 1.5)])),
        seed=draw(st.integers(0, 2**31 - 1)),
    )


def make_tensors(case, dtype=torch.float64, device="cpu"):
    g = torch.Generator().manual_seed(case["seed"])
    K = case["kin"] + int(case["has_offset"])
    Cg = case["groups"] * case["kout"] * K
    B, H, W = case["B"], case["H"], case["W"]
    lo, hi = case["guide_range"]
    grid = torch.randn(B, Cg, case["GD"], case["GH"], case["GW"], generator=g, dtype=torch.float64)
    guide = lo + (hi - lo) * torch.rand(B, H, W, generator=g, dtype=torch.float64)
    inp = torch.randn(B, case["groups"] * case["kin"], H, W, generator=g, dtype=torch.float64)
    gout = torch.randn(B, case["groups"] * case["kout"], H, W, generator=g, dtype=torch.float64)
    return [t.to(dtype=dtype, device=device) for t in (grid, guide, inp, gout)]


def depth_position(guide, GD, mode):
    return guide * GD - 0.5 if mode == "hdrnet" else guide * GD


def near_kink(guide, GD, mode, eps):
    """Pixels whose depth position is within eps of an integer, where the tent's
    derivative jumps: rounding may put a float32 kernel on the other side."""
    z = depth_position(guide.double(), GD, mode)
    return (z - z.round()).abs() < eps
