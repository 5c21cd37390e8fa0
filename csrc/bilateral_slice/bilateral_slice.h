// Torch-facing declarations of bilateral_slice's device implementations and the
// shape checks they share. The schema lives in ops.cpp; each device registers its
// implementation in its own file (cpu/, cuda/).
#pragma once

#include <ATen/ATen.h>

#include <array>
#include <string>
#include <tuple>
#include <utility>

#include "geometry.h"

namespace bilateral_slice {

// A size list as Python prints a tuple, so that these errors read like the Python wrapper's.
inline std::string shape_str(c10::IntArrayRef sizes) {
  std::string out = "(";
  for (size_t i = 0; i < sizes.size(); ++i) out += (i ? ", " : "") + std::to_string(sizes[i]);
  return out + (sizes.size() == 1 ? ",)" : ")");
}

// A dtype as Python names it (torch.float32).
inline std::string dtype_str(c10::ScalarType t) {
  switch (t) {
    case at::kFloat: return "torch.float32";
    case at::kDouble: return "torch.float64";
    case at::kHalf: return "torch.float16";
    case at::kBFloat16: return "torch.bfloat16";
    default: return std::string("torch.") + c10::toString(t);
  }
}

// Every size from grid (B, Cg, GD, GH, GW) and input (B, Cin, H, W), checked against the
// contract (docs/semantics.md) with the messages of bilateral_slice/_checks.py.
inline SliceShape shape_from_sizes(c10::IntArrayRef grid, c10::IntArrayRef input, int64_t groups, bool has_offset,
                                   const std::string& mode) {
  TORCH_CHECK_VALUE(mode == "hdrnet" || mode == "llt",
                    "bilateral_slice: mode must be one of ('hdrnet', 'llt'), got '", mode, "'");
  TORCH_CHECK_VALUE(groups >= 1, "bilateral_slice: groups must be a positive int, got ", groups);
  for (const auto& [name, sizes] : {std::pair{"grid", grid}, std::pair{"input", input}})
    for (size_t d = 1; d < sizes.size(); ++d)
      TORCH_CHECK_VALUE(sizes[d] > 0, "bilateral_slice: ", name, " has an empty dimension, shape ",
                        shape_str(sizes), "; only B may be 0");
  SliceShape s;
  s.B = input[0];
  s.Cin = input[1];
  s.H = input[2];
  s.W = input[3];
  s.Cg = grid[1];
  s.GD = grid[2];
  s.GH = grid[3];
  s.GW = grid[4];
  TORCH_CHECK_VALUE(s.Cin % groups == 0, "bilateral_slice: input's channel count ", s.Cin,
                    " is not divisible by groups=", groups);
  s.groups = groups;
  s.kin = s.Cin / groups;
  s.has_offset = has_offset;
  s.K = s.kin + (has_offset ? 1 : 0);
  TORCH_CHECK_VALUE(s.Cg % (groups * s.K) == 0, "bilateral_slice: grid's channel count ", s.Cg,
                    " must be a multiple of groups*(Cin/groups + has_offset) = ", groups, "*", s.K, " = ",
                    groups * s.K, " (Cin=", s.Cin, ", groups=", groups, ", has_offset=",
                    has_offset ? "True" : "False", ")");
  s.kout = s.Cg / (groups * s.K);
  s.Cout = groups * s.kout;
  s.llt = mode == "llt";
  return s;
}

// Validates the three tensors against the contract and derives every size. The Python
// wrapper runs the same checks first (bilateral_slice/_checks.py, the same messages); these
// guard direct calls of torch.ops.bilateral_slice.* (torch.compile, export).
inline SliceShape make_shape(const at::Tensor& grid, const at::Tensor& guide, const at::Tensor& input,
                             int64_t groups, bool has_offset, const std::string& mode) {
  const std::pair<const char*, const at::Tensor*> args[] = {{"grid", &grid}, {"guide", &guide}, {"input", &input}};
  const char* layouts[] = {"5-D (B, Cg, GD, GH, GW)", "3-D (B, H, W)", "4-D (B, Cin, H, W)"};
  const int64_t dims[] = {5, 3, 4};
  for (int i = 0; i < 3; ++i) {
    const at::Tensor& t = *args[i].second;
    TORCH_CHECK_TYPE(at::isFloatingType(t.scalar_type()), "bilateral_slice: ", args[i].first,
                     " must be a floating-point tensor, got ", dtype_str(t.scalar_type()));
    TORCH_CHECK_VALUE(t.dim() == dims[i], "bilateral_slice: ", args[i].first, " must be ", layouts[i],
                      ", got shape ", shape_str(t.sizes()));
  }
  TORCH_CHECK_TYPE(grid.scalar_type() == input.scalar_type() && guide.scalar_type() == input.scalar_type(),
                   "bilateral_slice: grid, guide and input must share one dtype, got grid ",
                   dtype_str(grid.scalar_type()), ", guide ", dtype_str(guide.scalar_type()), ", input ",
                   dtype_str(input.scalar_type()));
  TORCH_CHECK_VALUE(grid.device() == input.device() && guide.device() == input.device(),
                    "bilateral_slice: grid, guide and input must be on one device, got grid ", grid.device(),
                    ", guide ", guide.device(), ", input ", input.device());
  TORCH_CHECK_VALUE(grid.size(0) == input.size(0) && guide.size(0) == input.size(0),
                    "bilateral_slice: batch sizes differ: grid ", grid.size(0), ", guide ", guide.size(0),
                    ", input ", input.size(0));
  TORCH_CHECK_VALUE(guide.size(1) == input.size(2) && guide.size(2) == input.size(3),
                    "bilateral_slice: guide must be (B, H, W) = (", input.size(0), ", ", input.size(2), ", ",
                    input.size(3), ") to match input, got shape ", shape_str(guide.sizes()));
  return shape_from_sizes(grid.sizes(), input.sizes(), groups, has_offset, mode);
}

inline void check_grad_output(const at::Tensor& grad_output, const at::Tensor& input,
                              const SliceShape& s) {
  TORCH_CHECK_VALUE(grad_output.dim() == 4 && grad_output.size(0) == s.B && grad_output.size(1) == s.Cout &&
                        grad_output.size(2) == s.H && grad_output.size(3) == s.W,
                    "bilateral_slice: grad_output must be (", s.B, ", ", s.Cout, ", ", s.H, ", ", s.W, "), got ",
                    shape_str(grad_output.sizes()));
  TORCH_CHECK_VALUE(grad_output.device() == input.device(),
                    "bilateral_slice: grad_output must be on the inputs' device");
}

// The kernels read the grid channel-last, (B, GD, GH, GW, Cg): a tap's channels are
// then one contiguous vector. A copy of the grid's size, small beside the images.
inline at::Tensor channel_last_grid(const at::Tensor& grid) {
  return grid.permute({0, 2, 3, 4, 1}).contiguous();
}

// Backward outputs follow output_mask = (grid, guide, input); a gradient that is not
// asked for comes back as an empty tensor (the op schema cannot return None).
using Grads = std::tuple<at::Tensor, at::Tensor, at::Tensor>;

// The backward's outputs, uninitialised: each asked-for gradient the shape of its tensor,
// the others separate empty tensors (outputs must not alias).
inline Grads empty_grads(const at::Tensor& grid, const at::Tensor& guide, const at::Tensor& input,
                         std::array<bool, 3> output_mask) {
  const at::Tensor* of[] = {&grid, &guide, &input};
  at::Tensor g[3];
  for (int i = 0; i < 3; ++i) g[i] = at::empty(output_mask[i] ? of[i]->sizes() : at::IntArrayRef{0}, input.options());
  return {g[0], g[1], g[2]};
}

at::Tensor forward_cpu(const at::Tensor& grid, const at::Tensor& guide,
                       const at::Tensor& input, int64_t groups, bool has_offset,
                       const std::string& mode);
Grads backward_cpu(const at::Tensor& grad_output, const at::Tensor& grid,
                   const at::Tensor& guide, const at::Tensor& input, int64_t groups,
                   bool has_offset, const std::string& mode, std::array<bool, 3> output_mask);

}  // namespace bilateral_slice
