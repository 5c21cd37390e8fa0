// Torch-facing declarations of bilateral_slice's device implementations and the
// shape checks they share. The schema lives in ops.cpp; each device registers its
// implementation in its own file (cpu/, cuda/).
#pragma once

#include <ATen/ATen.h>

#include <array>
#include <string>
#include <tuple>

#include "geometry.h"

namespace bilateral_slice {

// Validates the three tensors against the contract (docs/semantics.md) and derives
// every size. The Python wrapper runs the same checks first with friendlier errors;
// these guard direct calls of torch.ops.bilateral_slice.*.
inline SliceShape make_shape(const at::Tensor& grid, const at::Tensor& guide,
                             const at::Tensor& input, int64_t groups, bool has_offset,
                             const std::string& mode) {
  TORCH_CHECK(grid.dim() == 5, "bilateral_slice: grid must be 5-D (B, Cg, GD, GH, GW), got ",
              grid.sizes());
  TORCH_CHECK(guide.dim() == 3, "bilateral_slice: guide must be 3-D (B, H, W), got ",
              guide.sizes());
  TORCH_CHECK(input.dim() == 4, "bilateral_slice: input must be 4-D (B, Cin, H, W), got ",
              input.sizes());
  TORCH_CHECK(mode == "hdrnet" || mode == "llt",
              "bilateral_slice: mode must be 'hdrnet' or 'llt', got '", mode, "'");
  TORCH_CHECK(grid.scalar_type() == input.scalar_type() &&
                  guide.scalar_type() == input.scalar_type(),
              "bilateral_slice: grid, guide and input must share one dtype, got ",
              grid.scalar_type(), ", ", guide.scalar_type(), ", ", input.scalar_type());
  TORCH_CHECK(grid.device() == input.device() && guide.device() == input.device(),
              "bilateral_slice: grid, guide and input must be on one device");
  SliceShape s;
  s.B = input.size(0);
  s.Cin = input.size(1);
  s.H = input.size(2);
  s.W = input.size(3);
  s.Cg = grid.size(1);
  s.GD = grid.size(2);
  s.GH = grid.size(3);
  s.GW = grid.size(4);
  TORCH_CHECK(grid.size(0) == s.B && guide.size(0) == s.B,
              "bilateral_slice: batch sizes differ: grid ", grid.size(0), ", guide ",
              guide.size(0), ", input ", s.B);
  TORCH_CHECK(guide.size(1) == s.H && guide.size(2) == s.W,
              "bilateral_slice: guide must be (B, H, W) = (", s.B, ", ", s.H, ", ", s.W,
              ") like input, got ", guide.sizes());
  TORCH_CHECK(groups >= 1 && s.Cin % groups == 0, "bilateral_slice: groups (", groups,
              ") must be >= 1 and divide input's channel count ", s.Cin);
  s.groups = groups;
  s.kin = s.Cin / groups;
  s.has_offset = has_offset;
  s.K = s.kin + (has_offset ? 1 : 0);
  TORCH_CHECK(s.Cg % (groups * s.K) == 0, "bilateral_slice: grid channels (", s.Cg,
              ") must be a multiple of groups*(Cin/groups + has_offset) = ", groups * s.K);
  s.kout = s.Cg / (groups * s.K);
  s.Cout = groups * s.kout;
  s.llt = mode == "llt";
  TORCH_CHECK(s.Cg > 0 && s.GD > 0 && s.GH > 0 && s.GW > 0 && s.H > 0 && s.W > 0 && s.Cin > 0,
              "bilateral_slice: empty tensors (other than B = 0) are not supported");
  return s;
}

inline void check_grad_output(const at::Tensor& grad_output, const at::Tensor& input,
                              const SliceShape& s) {
  TORCH_CHECK(grad_output.dim() == 4 && grad_output.size(0) == s.B && grad_output.size(1) == s.Cout &&
                  grad_output.size(2) == s.H && grad_output.size(3) == s.W,
              "bilateral_slice: grad_output must be (", s.B, ", ", s.Cout, ", ", s.H, ", ", s.W,
              "), got ", grad_output.sizes());
  TORCH_CHECK(grad_output.device() == input.device(),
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

at::Tensor forward_cpu(const at::Tensor& grid, const at::Tensor& guide,
                       const at::Tensor& input, int64_t groups, bool has_offset,
                       const std::string& mode);
Grads backward_cpu(const at::Tensor& grad_output, const at::Tensor& grid,
                   const at::Tensor& guide, const at::Tensor& input, int64_t groups,
                   bool has_offset, const std::string& mode, std::array<bool, 3> output_mask);

}  // namespace bilateral_slice
