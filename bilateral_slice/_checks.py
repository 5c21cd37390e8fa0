"""Argument checks shared by every backend: clear errors that name the argument."""

from dataclasses import dataclass

import torch

MODES = ("hdrnet", "llt")


@dataclass(frozen=True)
class SliceShape:
    B: int
    Cg: int
    GD: int
    GH: int
    GW: int
    H: int
    W: int
    Cin: int
    groups: int
    kin: int
    K: int
    kout: int

    @property
    def Cout(self) -> int:
        return self.groups * self.kout


def _check_tensor(name, t, ndim, layout):
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"bilateral_slice: {name} must be a torch.Tensor {layout}, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"bilateral_slice: {name} must be a floating-point tensor, got {t.dtype}")
    if t.dim() != ndim:
        raise ValueError(f"bilateral_slice: {name} must be {ndim}-D {layout}, got shape {tuple(t.shape)}")


def normalize_guide(guide):
    """A (B, 1, H, W) guide means the same as (B, H, W)."""
    if isinstance(guide, torch.Tensor) and guide.dim() == 4:
        if guide.shape[1] != 1:
            raise ValueError(
                f"bilateral_slice: a 4-D guide must be (B, 1, H, W), got shape {tuple(guide.shape)}"
            )
        return guide[:, 0]
    return guide


def check_args(grid, guide, input, groups, has_offset, mode) -> SliceShape:
    """Validates the contract of docs/semantics.md; guide must already be (B, H, W)."""
    _check_tensor("grid", grid, 5, "(B, Cg, GD, GH, GW)")
    _check_tensor("guide", guide, 3, "(B, H, W) or (B, 1, H, W)")
    _check_tensor("input", input, 4, "(B, Cin, H, W)")
    if not (grid.dtype == guide.dtype == input.dtype):
        raise TypeError(
            "bilateral_slice: grid, guide and input must share one dtype, got "
            f"grid {grid.dtype}, guide {guide.dtype}, input {input.dtype}"
        )
    if not (grid.device == guide.device == input.device):
        raise ValueError(
            "bilateral_slice: grid, guide and input must be on one device, got "
            f"grid {grid.device}, guide {guide.device}, input {input.device}"
        )
    if mode not in MODES:
        raise ValueError(f"bilateral_slice: mode must be one of {MODES}, got {mode!r}")
    if not isinstance(has_offset, bool):
        raise TypeError(f"bilateral_slice: has_offset must be a bool, got {type(has_offset).__name__}")
    if isinstance(groups, bool) or not isinstance(groups, int) or groups < 1:
        raise ValueError(f"bilateral_slice: groups must be a positive int, got {groups!r}")
    B, Cin, H, W = input.shape
    _, Cg, GD, GH, GW = grid.shape
    if grid.shape[0] != B or guide.shape[0] != B:
        raise ValueError(
            f"bilateral_slice: batch sizes differ: grid {grid.shape[0]}, guide {guide.shape[0]}, input {B}"
        )
    if tuple(guide.shape[1:]) != (H, W):
        raise ValueError(
            f"bilateral_slice: guide must be (B, H, W) = ({B}, {H}, {W}) to match input, "
            f"got shape {tuple(guide.shape)}"
        )
    for name, t in (("grid", grid), ("input", input)):
        if any(s == 0 for s in t.shape[1:]):
            raise ValueError(
                f"bilateral_slice: {name} has an empty dimension, shape {tuple(t.shape)}; only B may be 0"
            )
    if Cin % groups:
        raise ValueError(
            f"bilateral_slice: input's channel count {Cin} is not divisible by groups={groups}"
        )
    kin = Cin // groups
    K = kin + int(has_offset)
    if Cg % (groups * K):
        raise ValueError(
            f"bilateral_slice: grid's channel count {Cg} must be a multiple of "
            f"groups*(Cin/groups + has_offset) = {groups}*{K} = {groups * K} "
            f"(Cin={Cin}, groups={groups}, has_offset={has_offset})"
        )
    return SliceShape(B, Cg, GD, GH, GW, H, W, Cin, groups, kin, K, Cg // (groups * K))


def check_grad_output(grad_output, shape: SliceShape):
    """The backward ops' grad_output: (B, Cout, H, W) of the forward's output."""
    want = (shape.B, shape.Cout, shape.H, shape.W)
    if not isinstance(grad_output, torch.Tensor) or tuple(grad_output.shape) != want:
        got = tuple(grad_output.shape) if isinstance(grad_output, torch.Tensor) else type(grad_output).__name__
        raise ValueError(f"bilateral_slice: grad_output must be {want}, got {got}")
