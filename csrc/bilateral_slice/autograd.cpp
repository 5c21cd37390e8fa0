// Autograd of the compiled operators, in C++ for every device: the forward's backward runs
// inside autograd's engine with no Python frame and no GIL. Measured on the H100 at the
// LLT configuration, Python's autograd wrapper made a forward+backward CPU-bound (0.78 ms
// of host time against 0.41 ms of kernels). The fake kernels stay in Python (ops.py).
// Second derivatives are not implemented: the backward operator's outputs, where a graph
// is being built through them (create_graph=True), carry a node that raises a clear error
// when differentiated, never a silent zero.
#include <torch/autograd.h>
#include <torch/library.h>

#include "bilateral_slice.h"

namespace bilateral_slice {
namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

// The operators through the dispatcher, below autograd (signatures as the kernels').
at::Tensor call_forward(const at::Tensor& grid, const at::Tensor& guide, const at::Tensor& input,
                        int64_t groups, bool has_offset, const std::string& mode) {
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("bilateral_slice::forward", "")
                             .typed<decltype(forward_cpu)>();
  return op.call(grid, guide, input, groups, has_offset, mode);
}

Grads call_backward(const at::Tensor& grad_output, const at::Tensor& grid, const at::Tensor& guide,
                    const at::Tensor& input, int64_t groups, bool has_offset,
                    const std::string& mode, std::array<bool, 3> output_mask) {
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("bilateral_slice::backward", "")
                             .typed<decltype(backward_cpu)>();
  return op.call(grad_output, grid, guide, input, groups, has_offset, mode, output_mask);
}

class SliceApply : public torch::autograd::Function<SliceApply> {
 public:
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& grid, const at::Tensor& guide,
                            const at::Tensor& input, int64_t groups, bool has_offset,
                            const std::string& mode) {
    at::AutoDispatchBelowADInplaceOrView below_autograd;
    ctx->save_for_backward({grid, guide, input});
    ctx->saved_data["groups"] = groups;
    ctx->saved_data["has_offset"] = has_offset;
    ctx->saved_data["mode"] = mode;
    return call_forward(grid, guide, input, groups, has_offset, mode);
  }

  static variable_list backward(AutogradContext* ctx, variable_list grad_outputs) {
    const auto saved = ctx->get_saved_variables();
    const std::array<bool, 3> mask{ctx->needs_input_grad(0), ctx->needs_input_grad(1),
                                   ctx->needs_input_grad(2)};
    auto [grad_grid, grad_guide, grad_input] = call_backward(
        grad_outputs[0].contiguous(), saved[0], saved[1], saved[2],
        ctx->saved_data["groups"].toInt(), ctx->saved_data["has_offset"].toBool(),
        ctx->saved_data["mode"].toStringRef(), mask);
    // An ungrad input gets an undefined tensor (None), not the op's empty placeholder.
    return {mask[0] ? grad_grid : at::Tensor(), mask[1] ? grad_guide : at::Tensor(),
            mask[2] ? grad_input : at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

constexpr const char* kNoDoubleBackward =
    "bilateral_slice: second derivatives (double backward) of bilateral_slice_apply are not implemented "
    "by the native backend; use backend='reference' to differentiate its gradients";

// The backward operator where autograd records it: its results are correct first
// derivatives, and differentiating them again raises.
class SliceApplyBackward : public torch::autograd::Function<SliceApplyBackward> {
 public:
  static variable_list forward(AutogradContext* ctx, const at::Tensor& grad_output, const at::Tensor& grid,
                               const at::Tensor& guide, const at::Tensor& input, int64_t groups, bool has_offset,
                               const std::string& mode, std::array<bool, 3> output_mask) {
    at::AutoDispatchBelowADInplaceOrView below_autograd;
    auto [grad_grid, grad_guide, grad_input] =
        call_backward(grad_output, grid, guide, input, groups, has_offset, mode, output_mask);
    return {grad_grid, grad_guide, grad_input};
  }

  static variable_list backward(AutogradContext*, variable_list) { TORCH_CHECK(false, kNoDoubleBackward); }
};

Grads backward_autograd(const at::Tensor& grad_output, const at::Tensor& grid, const at::Tensor& guide,
                        const at::Tensor& input, int64_t groups, bool has_offset, const std::string& mode,
                        std::array<bool, 3> output_mask) {
  const bool recorded = torch::autograd::GradMode::is_enabled() &&
                        (grad_output.requires_grad() || grid.requires_grad() || guide.requires_grad() ||
                         input.requires_grad());
  if (!recorded) {  // the usual backward: nothing to record
    at::AutoDispatchBelowADInplaceOrView below_autograd;
    return call_backward(grad_output, grid, guide, input, groups, has_offset, mode, output_mask);
  }
  const auto grads = SliceApplyBackward::apply(grad_output, grid, guide, input, groups, has_offset, mode, output_mask);
  return {grads[0], grads[1], grads[2]};
}

at::Tensor forward_autograd(const at::Tensor& grid, const at::Tensor& guide, const at::Tensor& input,
                            int64_t groups, bool has_offset, const std::string& mode) {
  return SliceApply::apply(grid, guide, input, groups, has_offset, mode);
}

}  // namespace

TORCH_LIBRARY_IMPL(bilateral_slice, Autograd, m) {
  m.impl("forward", &forward_autograd);
  m.impl("backward", &backward_autograd);
}

}  // namespace bilateral_slice
