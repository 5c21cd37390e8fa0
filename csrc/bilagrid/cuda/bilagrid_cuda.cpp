// Torch-facing launcher of bilagrid_slice's CUDA kernels (bilagrid_kernels.cu): the checks
// shared with the CPU kernels (../checks.h), device guard, current stream, dtype dispatch
// (float32, float64; others a clear error, as on the CPU), the grid gradient's workspace.
// No host sync: grid_index's range is asserted on the device and the kernels' plans depend
// on the shapes only. Registers the CUDA implementations of the operators declared in
// csrc/bilateral_slice/ops.cpp.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <array>
#include <tuple>

#include "../checks.h"
#include "bilagrid_kernels.cuh"

namespace bilateral_slice {
namespace bilagrid {
namespace {

template <typename T>
T* mutable_or_null(at::Tensor& t) {
  return t.numel() ? t.mutable_data_ptr<T>() : nullptr;
}

// Each image's grid channel-last, (B, L, GH, GW, 12); asserts grid_index's range on the device.
template <typename T>
at::Tensor gathered_grids(const Shape& s, const at::Tensor& grids, const at::Tensor& grid_index, cudaStream_t stream) {
  auto gridT = at::empty({s.B, s.L, s.GH, s.GW, kCoefs}, grids.options().memory_format(at::MemoryFormat::Contiguous));
  C10_CUDA_CHECK(cuda::gather_grids<T>(s, grids.const_data_ptr<T>(), grid_index.const_data_ptr<int64_t>(),
                                       gridT.mutable_data_ptr<T>(), stream));
  return gridT;
}

at::Tensor forward_cuda(const at::Tensor& grids, const at::Tensor& rgb, const at::Tensor& xy,
                        const at::Tensor& grid_index, int64_t height, int64_t width) {
  const Shape s = check_args(grids, rgb, xy, grid_index, height, width, c10::DeviceType::CUDA);
  const c10::cuda::CUDAGuard guard(rgb.device());
  auto out = at::empty({s.B, s.P, 3}, rgb.options());
  if (s.B == 0) return out;  // images without pixels still have grid_index checked, as on the CPU
  const auto grids_c = grids.contiguous(), index_c = grid_index.contiguous();
  const auto rgb_c = rgb.contiguous(), xy_c = xy.contiguous();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(rgb.scalar_type(), "bilagrid_forward_cuda", [&] {
    const auto gridT = gathered_grids<scalar_t>(s, grids_c, index_c, stream);
    C10_CUDA_CHECK(cuda::forward<scalar_t>(s, gridT.const_data_ptr<scalar_t>(), rgb_c.const_data_ptr<scalar_t>(),
                                           s.centres ? nullptr : xy_c.const_data_ptr<scalar_t>(),
                                           out.mutable_data_ptr<scalar_t>(), stream));
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> backward_cuda(const at::Tensor& grad_output, const at::Tensor& grids,
                                                             const at::Tensor& rgb, const at::Tensor& xy,
                                                             const at::Tensor& grid_index, int64_t height,
                                                             int64_t width, std::array<bool, 3> output_mask) {
  const Shape s = check_args(grids, rgb, xy, grid_index, height, width, c10::DeviceType::CUDA);
  check_grad_output(grad_output, rgb, s, output_mask[2]);
  const c10::cuda::CUDAGuard guard(rgb.device());
  auto grad_rgb = output_mask[1] ? at::empty({s.B, s.P, 3}, rgb.options()) : rgb.new_empty(0);
  auto grad_xy = output_mask[2] ? at::empty({s.B, s.P, 2}, rgb.options()) : rgb.new_empty(0);
  if (s.B == 0) {  // images without pixels still have grid_index checked, as on the CPU
    auto grad_grids = output_mask[0] ? at::zeros_like(grids, at::MemoryFormat::Contiguous) : grids.new_empty(0);
    return {grad_grids, grad_rgb, grad_xy};
  }
  TORCH_CHECK_VALUE(!output_mask[0] || s.cells() * kCoefs <= INT32_MAX,
                    "bilagrid_slice: the CUDA grid gradient takes grids of at most ", INT32_MAX / kCoefs,
                    " cells (L * H * W), got ", s.cells());
  const auto grids_c = grids.contiguous(), index_c = grid_index.contiguous();
  const auto rgb_c = rgb.contiguous(), xy_c = xy.contiguous();
  const auto gout_c = grad_output.to(rgb.scalar_type()).contiguous();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  at::Tensor grad_grids = grids.new_empty(0);
  AT_DISPATCH_FLOATING_TYPES(rgb.scalar_type(), "bilagrid_backward_cuda", [&] {
    const scalar_t* xy_p = s.centres ? nullptr : xy_c.const_data_ptr<scalar_t>();
    if (output_mask[1] || output_mask[2]) {
      const auto gridT = gathered_grids<scalar_t>(s, grids_c, index_c, stream);
      C10_CUDA_CHECK(cuda::backward_pixels<scalar_t>(
          s, gridT.const_data_ptr<scalar_t>(), rgb_c.const_data_ptr<scalar_t>(), xy_p,
          gout_c.const_data_ptr<scalar_t>(), mutable_or_null<scalar_t>(grad_rgb), mutable_or_null<scalar_t>(grad_xy),
          stream));
    }
    if (!output_mask[0]) return;
    int shared_limit = 0;  // a device attribute: no wait on the stream
    C10_CUDA_CHECK(cudaDeviceGetAttribute(&shared_limit, cudaDevAttrMaxSharedMemoryPerBlockOptin, rgb.get_device()));
    const cuda::GridGradPlan plan = cuda::plan_grid_gradient(s, sizeof(scalar_t), shared_limit);
    auto work = at::empty({cuda::grid_gradient_workspace(s, plan)}, rgb.options());
    grad_grids = at::empty({s.N, kCoefs, s.L, s.GH, s.GW}, grids.options().memory_format(at::MemoryFormat::Contiguous));
    C10_CUDA_CHECK(cuda::backward_grid<scalar_t>(s, plan, index_c.const_data_ptr<int64_t>(),
                                                 rgb_c.const_data_ptr<scalar_t>(), xy_p,
                                                 gout_c.const_data_ptr<scalar_t>(), mutable_or_null<scalar_t>(work),
                                                 grad_grids.mutable_data_ptr<scalar_t>(), stream));
  });
  return {grad_grids, grad_rgb, grad_xy};
}

}  // namespace

TORCH_LIBRARY_IMPL(bilateral_slice, CUDA, m) {
  m.impl("bilagrid_forward", &forward_cuda);
  m.impl("bilagrid_backward", &backward_cuda);
}

}  // namespace bilagrid
}  // namespace bilateral_slice
