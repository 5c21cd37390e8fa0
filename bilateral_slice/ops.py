"""Python-side registration of bilateral_slice's operators: fake (meta) kernels and
autocast for the compiled ops (schemas in csrc/bilateral_slice/ops.cpp; their autograd
is in C++, csrc/bilateral_slice/autograd.cpp, so that a backward runs without Python),
and the Warp backend's ops, defined here as torch.library custom ops with the same
schema, with their autograd.

Every op computes the contract of docs/semantics.md. Backward ops return an empty
tensor for a gradient that output_mask does not ask for.
"""

import torch

from . import _extension
from ._backends import WARP_DTYPES
from ._checks import check_args, check_grad_output

LIB = "bilateral_slice"


def _fake_forward(grid, guide, input, groups, has_offset, mode):
    s = check_args(grid, guide, input, groups, has_offset, mode)
    return input.new_empty(s.B, s.Cout, s.H, s.W)


def _fake_backward(grad_output, grid, guide, input, groups, has_offset, mode, output_mask):
    check_grad_output(grad_output, check_args(grid, guide, input, groups, has_offset, mode))
    return tuple(
        t.new_empty(t.shape) if need else t.new_empty(0)
        for t, need in zip((grid, guide, input), output_mask)
    )


def _setup_context(ctx, inputs, output):
    grid, guide, input, groups, has_offset, mode = inputs
    ctx.save_for_backward(grid, guide, input)
    ctx.config = (groups, has_offset, mode)


def _make_autograd(backward_op):
    def backward(ctx, grad_output):
        grid, guide, input = ctx.saved_tensors
        mask = list(ctx.needs_input_grad[:3])
        grads = backward_op(grad_output.contiguous(), grid, guide, input, *ctx.config, mask)
        return tuple(g if need else None for g, need in zip(grads, mask)) + (None, None, None)

    return backward


def _register(forward_op, backward_op, autograd=True):
    torch.library.register_fake(forward_op)(_fake_forward)
    torch.library.register_fake(backward_op)(_fake_backward)
    if autograd:
        torch.library.register_autograd(forward_op, _make_autograd(backward_op),
                                        setup_context=_setup_context)
    # Under autocast the three tensors may arrive in different dtypes: run in float32.
    torch.library.register_autocast(forward_op, "cuda", torch.float32)


native_forward = native_backward = None
if _extension.C is not None:
    native_forward = torch.ops.bilateral_slice.forward.default
    native_backward = torch.ops.bilateral_slice.backward.default
    _register(native_forward, native_backward, autograd=False)  # autograd: C++


# --- Warp backend: Python custom ops whose kernels are Warp kernels (_warp_kernels.py).

@torch.library.custom_op(f"{LIB}::warp_forward", mutates_args=())
def warp_forward(grid: torch.Tensor, guide: torch.Tensor, input: torch.Tensor, groups: int,
                 has_offset: bool, mode: str) -> torch.Tensor:
    from . import _warp_kernels

    _check_warp_dtype(check_args(grid, guide, input, groups, has_offset, mode), grid)  # a public op: the API's checks
    return _warp_kernels.forward(grid, guide, input, groups, has_offset, mode)


@torch.library.custom_op(f"{LIB}::warp_backward", mutates_args=())
def warp_backward(grad_output: torch.Tensor, grid: torch.Tensor, guide: torch.Tensor,
                  input: torch.Tensor, groups: int, has_offset: bool, mode: str,
                  output_mask: list[bool]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    from . import _warp_kernels

    s = check_args(grid, guide, input, groups, has_offset, mode)
    check_grad_output(grad_output, s)
    _check_warp_dtype(s, grid)
    return _warp_kernels.backward(grad_output, grid, guide, input, groups, has_offset, mode,
                                  output_mask)


def _check_warp_dtype(shape, grid):
    if grid.dtype not in WARP_DTYPES:
        raise TypeError(f"bilateral_slice: the warp kernels support {[str(d) for d in WARP_DTYPES]}, not "
                        f"{grid.dtype} (backend='native' on CUDA or 'reference' take it)")


_register(warp_forward, warp_backward)


def _no_double_backward(ctx, *grads):
    raise RuntimeError(
        "bilateral_slice: second derivatives (double backward) of bilateral_slice_apply are not implemented "
        "by the warp backend; use backend='reference' to differentiate its gradients")


# The backward op's results are correct first derivatives; differentiating them raises
# (as the native backend's do, csrc/bilateral_slice/autograd.cpp), never gives zeros.
torch.library.register_autograd(warp_backward, _no_double_backward, setup_context=lambda ctx, inputs, output: None)
