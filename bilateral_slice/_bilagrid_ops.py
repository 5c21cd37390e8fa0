"""Registration of bilagrid_slice's operators (schemas in csrc/bilateral_slice/ops.cpp):
fake kernels and autograd of the native ops, and the Warp backend's ops with the same
schema. Every op computes docs/semantics.md, "bilagrid_slice", on canonical shapes:
grids (N, 12, L, GH, GW), rgb (B, P, 3), xy (B, P, 2) or empty for the pixel centres of a
height x width image, grid_index (B,) int64. Backward ops return an empty tensor for a
gradient that output_mask does not ask for.
"""

import torch

from . import _extension
from ._backends import WARP_DTYPES

LIB = "bilateral_slice"


def check_canonical(grids, rgb, xy, grid_index, height, width):
    """The ops' argument checks (the public torch.ops boundary): one message naming the argument."""
    if grids.dim() != 5 or grids.shape[1] != 12:
        raise ValueError(f"bilagrid_slice: grids must be (N, 12, L, H, W), got {tuple(grids.shape)}")
    if min(grids.shape) == 0:
        raise ValueError(f"bilagrid_slice: grids has an empty dimension: {tuple(grids.shape)}")
    if rgb.dim() != 3 or rgb.shape[2] != 3:
        raise ValueError(f"bilagrid_slice: rgb must be (B, P, 3), got {tuple(rgb.shape)}")
    if not grids.is_floating_point() or rgb.dtype != grids.dtype:
        raise TypeError(f"bilagrid_slice: grids ({grids.dtype}) and rgb ({rgb.dtype}) must share one floating dtype")
    B, P = rgb.shape[:2]
    if xy.numel() == 0:
        if height < 0 or width < 0 or height * width != P:
            raise ValueError(f"bilagrid_slice: without xy, rgb's P = {P} pixels must be height * width = "
                             f"{height} * {width}")
    elif tuple(xy.shape) != (B, P, 2) or xy.dtype != rgb.dtype:
        raise ValueError(f"bilagrid_slice: xy must be {rgb.dtype} of shape ({B}, {P}, 2), or empty; got "
                         f"{xy.dtype} {tuple(xy.shape)}")
    if grid_index.dtype != torch.int64 or tuple(grid_index.shape) != (B,):
        raise ValueError(f"bilagrid_slice: grid_index must be int64 of shape ({B},), got {grid_index.dtype} "
                         f"{tuple(grid_index.shape)}")
    if len({t.device for t in (grids, rgb, xy, grid_index)}) != 1:
        raise ValueError("bilagrid_slice: grids, rgb, xy and grid_index must be on one device")


def _fake_forward(grids, rgb, xy, grid_index, height, width):
    check_canonical(grids, rgb, xy, grid_index, height, width)
    return rgb.new_empty(rgb.shape)


def _fake_backward(grad_output, grids, rgb, xy, grid_index, height, width, output_mask):
    check_canonical(grids, rgb, xy, grid_index, height, width)
    B, P, _ = rgb.shape
    shapes = (grids.shape, (B, P, 3), (B, P, 2))
    return tuple(rgb.new_empty(s) if need else rgb.new_empty(0) for s, need in zip(shapes, output_mask))


def _setup_context(ctx, inputs, output):
    grids, rgb, xy, grid_index, height, width = inputs
    ctx.save_for_backward(grids, rgb, xy, grid_index)
    ctx.size = (height, width)


def _make_autograd(backward_op):
    def backward(ctx, grad_output):
        grids, rgb, xy, grid_index = ctx.saved_tensors
        mask = [ctx.needs_input_grad[0], ctx.needs_input_grad[1], ctx.needs_input_grad[2] and xy.numel() > 0]
        grads = backward_op(grad_output.contiguous(), grids, rgb, xy, grid_index, *ctx.size, mask)
        return tuple(g if need else None for g, need in zip(grads, mask)) + (None, None, None)

    return backward


def _no_double_backward(ctx, *grads):
    raise RuntimeError("bilateral_slice: second derivatives of bilagrid_slice are implemented by the "
                       "reference backend only (backend='reference')")


def _register(forward_op, backward_op):
    torch.library.register_fake(forward_op)(_fake_forward)
    torch.library.register_fake(backward_op)(_fake_backward)
    torch.library.register_autograd(forward_op, _make_autograd(backward_op), setup_context=_setup_context)
    torch.library.register_autograd(backward_op, _no_double_backward,
                                    setup_context=lambda ctx, inputs, output: None)


native_forward = native_backward = None
if _extension.C is not None:
    native_forward = torch.ops.bilateral_slice.bilagrid_forward.default
    native_backward = torch.ops.bilateral_slice.bilagrid_backward.default
    _register(native_forward, native_backward)


@torch.library.custom_op(f"{LIB}::bilagrid_warp_forward", mutates_args=())
def warp_forward(grids: torch.Tensor, rgb: torch.Tensor, xy: torch.Tensor, grid_index: torch.Tensor,
                 height: int, width: int) -> torch.Tensor:
    from . import _bilagrid_warp

    _checked_for_warp(grids, rgb, xy, grid_index, height, width)
    return _bilagrid_warp.forward(grids, rgb, xy, grid_index, height, width)


@torch.library.custom_op(f"{LIB}::bilagrid_warp_backward", mutates_args=())
def warp_backward(grad_output: torch.Tensor, grids: torch.Tensor, rgb: torch.Tensor, xy: torch.Tensor,
                  grid_index: torch.Tensor, height: int, width: int,
                  output_mask: list[bool]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    from . import _bilagrid_warp

    _checked_for_warp(grids, rgb, xy, grid_index, height, width)
    if tuple(grad_output.shape) != tuple(rgb.shape):
        raise ValueError(f"bilagrid_slice: grad_output must be {tuple(rgb.shape)}, got {tuple(grad_output.shape)}")
    if output_mask[2] and xy.numel() == 0:
        raise ValueError("bilagrid_slice: no xy was given, so it has no gradient")
    return _bilagrid_warp.backward(grad_output, grids, rgb, xy, grid_index, height, width, output_mask)


def _checked_for_warp(grids, rgb, xy, grid_index, height, width):
    check_canonical(grids, rgb, xy, grid_index, height, width)
    if grids.dtype not in WARP_DTYPES:
        raise TypeError(f"bilagrid_slice: the warp kernels support {[str(d) for d in WARP_DTYPES]}, not "
                        f"{grids.dtype} (backend='reference' takes it)")
    if grid_index.numel() and not (0 <= int(grid_index.min()) and int(grid_index.max()) < grids.shape[0]):
        raise IndexError(f"bilagrid_slice: grid_index must lie in [0, {grids.shape[0]})")


_register(warp_forward, warp_backward)
