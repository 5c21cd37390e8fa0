// The argument checks of bilagrid_slice's native ops (the public torch.ops boundary), shared
// by the CPU (cpu/bilagrid_cpu.cpp) and CUDA (cuda/bilagrid_cuda.cpp) registrations, and the
// CPU kernels' grids: the ones grid_index uses, channel-last. Nothing here reads a CUDA
// tensor's data (no host sync): the CUDA kernels assert grid_index's range on the device.
#pragma once

#include <ATen/ATen.h>

#include <tuple>

#include "geometry.h"

namespace bilateral_slice {
namespace bilagrid {

// Checks the op's arguments for the native kernel of `device` (CPU or CUDA): every tensor
// on one device of that type.
inline Shape check_args(const at::Tensor& grids, const at::Tensor& rgb, const at::Tensor& xy,
                        const at::Tensor& grid_index, int64_t height, int64_t width, c10::DeviceType device) {
  const char* kernel = device == c10::DeviceType::CUDA ? "CUDA" : "CPU";
  TORCH_CHECK_VALUE(grids.dim() == 5 && grids.size(1) == kCoefs,
                    "bilagrid_slice: grids must be (N, 12, L, H, W), got ", grids.sizes());
  TORCH_CHECK_VALUE(rgb.dim() == 3 && rgb.size(2) == 3, "bilagrid_slice: rgb must be (B, P, 3), got ",
                    rgb.sizes());
  // The CPU kernel loads and stores the half types (float32 arithmetic); the CUDA kernel
  // takes float32 and float64 only for now.
  const auto dtype = grids.scalar_type();
  const bool half = dtype == at::kHalf || dtype == at::kBFloat16;
  const bool supported = dtype == at::kFloat || dtype == at::kDouble || (half && device == c10::DeviceType::CPU);
  TORCH_CHECK_TYPE(supported, "bilagrid_slice: the native ", kernel, " kernel supports ",
                   device == c10::DeviceType::CUDA ? "float32 and float64" : "float32, float64, float16 and bfloat16",
                   ", got ", dtype, " (backend='reference' takes others)");
  TORCH_CHECK_TYPE(rgb.scalar_type() == grids.scalar_type(), "bilagrid_slice: rgb is ", rgb.scalar_type(),
                   " but grids are ", grids.scalar_type(), "; they must share one dtype");
  const auto on = [&](const at::Tensor& t) { return t.device() == grids.device(); };
  TORCH_CHECK_VALUE(grids.device().type() == device && on(rgb) && on(xy) && on(grid_index),
                    "bilagrid_slice: the ", kernel, " kernel takes ", kernel,
                    " tensors, all on one device");
  Shape s{grids.size(0), grids.size(2), grids.size(3), grids.size(4), rgb.size(0), rgb.size(1), height, width,
          xy.numel() == 0};
  TORCH_CHECK_VALUE(s.N > 0 && s.L > 0 && s.GH > 0 && s.GW > 0, "bilagrid_slice: grids has an empty dimension: ",
                    grids.sizes());
  if (s.centres) {
    TORCH_CHECK_VALUE(height >= 0 && width >= 0 && height * width == s.P, "bilagrid_slice: without xy, rgb's P = ",
                      s.P, " pixels must be height * width = ", height, " * ", width);
  } else {
    TORCH_CHECK_VALUE(xy.dim() == 3 && xy.size(0) == s.B && xy.size(1) == s.P && xy.size(2) == 2,
                      "bilagrid_slice: xy must be (B, P, 2) = (", s.B, ", ", s.P, ", 2) or empty, got ", xy.sizes());
    TORCH_CHECK_TYPE(xy.scalar_type() == grids.scalar_type(), "bilagrid_slice: xy is ", xy.scalar_type(),
                     " but grids are ", grids.scalar_type());
  }
  TORCH_CHECK_TYPE(grid_index.scalar_type() == at::kLong, "bilagrid_slice: grid_index must be int64, got ",
                   grid_index.scalar_type());
  TORCH_CHECK_VALUE(grid_index.dim() == 1 && grid_index.size(0) == s.B,
                    "bilagrid_slice: grid_index must be (B,) = (", s.B, ",), got ", grid_index.sizes());
  if (device == c10::DeviceType::CPU && s.B > 0) {  // CUDA: cuda/bilagrid_kernels.cuh, gather_grids
    const auto lo = grid_index.min().item<int64_t>(), hi = grid_index.max().item<int64_t>();
    TORCH_CHECK_INDEX(lo >= 0 && hi < s.N, "bilagrid_slice: grid_index must lie in [0, ", s.N, "), got values in [",
                      lo, ", ", hi, "]");
  }
  return s;
}

inline void check_grad_output(const at::Tensor& grad_output, const at::Tensor& rgb, const Shape& s,
                              bool xy_grad_asked) {
  TORCH_CHECK_VALUE(grad_output.sizes() == rgb.sizes(), "bilagrid_slice: grad_output must be ", rgb.sizes(),
                    ", got ", grad_output.sizes());
  TORCH_CHECK_VALUE(grad_output.device() == rgb.device(), "bilagrid_slice: grad_output is on ",
                    grad_output.device(), " but rgb on ", rgb.device());
  TORCH_CHECK_VALUE(!xy_grad_asked || !s.centres, "bilagrid_slice: no xy was given, so it has no gradient");
}

// The grids that grid_index uses, in increasing order, and each image's slot among them.
inline std::tuple<at::Tensor, at::Tensor> used_grids(const at::Tensor& grid_index) {
  auto [used, inverse] = at::_unique(grid_index, /*sorted=*/true, /*return_inverse=*/true);
  return {used, inverse.contiguous()};
}

// The used grids channel-last, (slots, L, GH, GW, 12) contiguous: each cell's twelve
// coefficients side by side, as the kernels read them, in the arithmetic's type `dtype`
// (the grids' own, or float32 for the CPU kernel's half types).
inline at::Tensor channel_last(const at::Tensor& grids, const at::Tensor& used, at::ScalarType dtype) {
  return grids.index_select(0, used).permute({0, 2, 3, 4, 1}).to(dtype).contiguous();
}

inline at::Tensor channel_last(const at::Tensor& grids, const at::Tensor& used) {
  return channel_last(grids, used, grids.scalar_type());
}

}  // namespace bilagrid
}  // namespace bilateral_slice
