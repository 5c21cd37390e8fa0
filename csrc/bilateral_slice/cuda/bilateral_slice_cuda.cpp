// Torch-facing launcher of the CUDA kernels (bilateral_slice_kernels.cu): checks,
// device guard, current stream, dtype dispatch, workspace. Registers the CUDA
// implementations of the operators declared in ops.cpp.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <torch/library.h>

#include "../bilateral_slice.h"
#include "bilateral_slice_kernels.cuh"

namespace bilateral_slice {
namespace {

// torch's scalar types -> the kernels' (layout-compatible) CUDA types.
template <typename T>
struct KernelType {
  using type = T;
};
template <>
struct KernelType<c10::Half> {
  using type = __half;
};
template <>
struct KernelType<c10::BFloat16> {
  using type = __nv_bfloat16;
};

template <typename scalar_t>
const typename KernelType<scalar_t>::type* ptr(const at::Tensor& t) {
  return reinterpret_cast<const typename KernelType<scalar_t>::type*>(t.const_data_ptr<scalar_t>());
}
template <typename scalar_t>
typename KernelType<scalar_t>::type* mutable_ptr(at::Tensor& t) {
  return t.numel() ? reinterpret_cast<typename KernelType<scalar_t>::type*>(t.mutable_data_ptr<scalar_t>())
                   : nullptr;
}

// The kernels' channel-last grid: a caller's channel-last grid as it is, a contiguous one
// through the tiled transpose kernel, anything else through torch's copy.
template <typename scalar_t>
at::Tensor channel_last_grid_cuda(const at::Tensor& grid, const SliceShape& s, cudaStream_t stream) {
  const auto view = grid.permute({0, 2, 3, 4, 1});
  if (view.is_contiguous() || !grid.is_contiguous()) return view.contiguous();
  auto grid_cl = at::empty(view.sizes(), grid.options());
  C10_CUDA_CHECK(cuda::channel_last_grid(s, ptr<scalar_t>(grid), mutable_ptr<scalar_t>(grid_cl), stream));
  return grid_cl;
}

// The private ops' tuning choices (cuda::LaunchOptions), checked at the boundary.
cuda::LaunchOptions launch_options(int64_t stage_kb, int64_t row_blend, bool grid_prefetch,
                                   int64_t grid_blocks_per_sm) {
  TORCH_CHECK_VALUE(stage_kb >= 0 && stage_kb <= 227,
                    "bilateral_slice: stage_kb must be in [0, 227] (KB of shared memory), got ", stage_kb);
  TORCH_CHECK_VALUE(row_blend >= 0 && row_blend <= 2, "bilateral_slice: row_blend must be 0, 1 or 2, got ",
                    row_blend);
  TORCH_CHECK_VALUE(grid_blocks_per_sm == 2 || grid_blocks_per_sm == 3,
                    "bilateral_slice: grid_blocks_per_sm must be 2 or 3, got ", grid_blocks_per_sm);
  cuda::LaunchOptions opt;
  opt.stage_kb = stage_kb;
  opt.row_blend = static_cast<int>(row_blend);
  opt.grid_prefetch = grid_prefetch;
  opt.grid_blocks_per_sm = static_cast<int>(grid_blocks_per_sm);
  return opt;
}

at::Tensor forward_with(const at::Tensor& grid, const at::Tensor& guide, const at::Tensor& input,
                        int64_t groups, bool has_offset, const std::string& mode,
                        const cuda::LaunchOptions& opt) {
  const SliceShape s = make_shape(grid, guide, input, groups, has_offset, mode);
  const c10::cuda::CUDAGuard guard(input.device());
  auto out = at::empty({s.B, s.Cout, s.H, s.W}, input.options());
  if (s.B == 0) return out;
  const auto guide_c = guide.contiguous(), input_c = input.contiguous();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, input.scalar_type(),
                                  "bilateral_slice_forward_cuda", [&] {
    const auto grid_cl = channel_last_grid_cuda<scalar_t>(grid, s, stream);
    C10_CUDA_CHECK(cuda::forward(s, ptr<scalar_t>(grid_cl), ptr<scalar_t>(guide_c),
                                 ptr<scalar_t>(input_c), mutable_ptr<scalar_t>(out), stream, opt));
  });
  return out;
}

Grads backward_with(const at::Tensor& grad_output, const at::Tensor& grid, const at::Tensor& guide,
                    const at::Tensor& input, int64_t groups, bool has_offset,
                    const std::string& mode, std::array<bool, 3> output_mask,
                    const cuda::LaunchOptions& opt) {
  const SliceShape s = make_shape(grid, guide, input, groups, has_offset, mode);
  check_grad_output(grad_output, input, s);
  const c10::cuda::CUDAGuard guard(input.device());
  auto grad_grid = at::empty(output_mask[0] ? grid.sizes() : at::IntArrayRef{0}, input.options());
  auto grad_guide = at::empty(output_mask[1] ? guide.sizes() : at::IntArrayRef{0}, input.options());
  auto grad_input = at::empty(output_mask[2] ? input.sizes() : at::IntArrayRef{0}, input.options());
  if (s.B == 0) return {grad_grid, grad_guide, grad_input};
  const auto guide_c = guide.contiguous(), input_c = input.contiguous();
  const auto gout_c = grad_output.to(input.scalar_type()).contiguous();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, input.scalar_type(),
                                  "bilateral_slice_backward_cuda", [&] {
    if (output_mask[1] || output_mask[2]) {
      const auto grid_cl = channel_last_grid_cuda<scalar_t>(grid, s, stream);
      C10_CUDA_CHECK(cuda::backward_pixels(
          s, ptr<scalar_t>(grid_cl), ptr<scalar_t>(guide_c), ptr<scalar_t>(input_c),
          ptr<scalar_t>(gout_c), mutable_ptr<scalar_t>(grad_input),
          mutable_ptr<scalar_t>(grad_guide), stream, opt));
    }
    if (output_mask[0]) {
      using kernel_t = typename KernelType<scalar_t>::type;
      using acc_t = std::conditional_t<std::is_same_v<scalar_t, double>, double, float>;
      const auto acc_dtype = std::is_same_v<acc_t, double> ? at::kDouble : at::kFloat;
      auto work = at::empty({cuda::backward_grid_workspace<acc_t>(s)}, input.options().dtype(acc_dtype));
      C10_CUDA_CHECK((cuda::backward_grid<kernel_t, acc_t>(
          s, ptr<scalar_t>(guide_c), ptr<scalar_t>(input_c), ptr<scalar_t>(gout_c),
          work.mutable_data_ptr<acc_t>(), mutable_ptr<scalar_t>(grad_grid), stream, opt)));
    }
  });
  return {grad_grid, grad_guide, grad_input};
}

at::Tensor forward_cuda(const at::Tensor& grid, const at::Tensor& guide, const at::Tensor& input,
                        int64_t groups, bool has_offset, const std::string& mode) {
  return forward_with(grid, guide, input, groups, has_offset, mode, cuda::LaunchOptions());
}

Grads backward_cuda(const at::Tensor& grad_output, const at::Tensor& grid, const at::Tensor& guide,
                    const at::Tensor& input, int64_t groups, bool has_offset,
                    const std::string& mode, std::array<bool, 3> output_mask) {
  return backward_with(grad_output, grid, guide, input, groups, has_offset, mode, output_mask,
                       cuda::LaunchOptions());
}

at::Tensor forward_tuned(const at::Tensor& grid, const at::Tensor& guide, const at::Tensor& input, int64_t groups,
                         bool has_offset, const std::string& mode, int64_t stage_kb, int64_t row_blend,
                         bool grid_prefetch, int64_t grid_blocks_per_sm) {
  return forward_with(grid, guide, input, groups, has_offset, mode,
                      launch_options(stage_kb, row_blend, grid_prefetch, grid_blocks_per_sm));
}

Grads backward_tuned(const at::Tensor& grad_output, const at::Tensor& grid, const at::Tensor& guide,
                     const at::Tensor& input, int64_t groups, bool has_offset, const std::string& mode,
                     std::array<bool, 3> output_mask, int64_t stage_kb, int64_t row_blend, bool grid_prefetch,
                     int64_t grid_blocks_per_sm) {
  return backward_with(grad_output, grid, guide, input, groups, has_offset, mode, output_mask,
                       launch_options(stage_kb, row_blend, grid_prefetch, grid_blocks_per_sm));
}

}  // namespace

TORCH_LIBRARY_IMPL(bilateral_slice, CUDA, m) {
  m.impl("forward", &forward_cuda);
  m.impl("backward", &backward_cuda);
  m.impl("_forward_cuda_tuned", &forward_tuned);
  m.impl("_backward_cuda_tuned", &backward_tuned);
}

}  // namespace bilateral_slice
