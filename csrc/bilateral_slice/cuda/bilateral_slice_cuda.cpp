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

at::Tensor forward_cuda(const at::Tensor& grid, const at::Tensor& guide, const at::Tensor& input,
                        int64_t groups, bool has_offset, const std::string& mode) {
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
                                 ptr<scalar_t>(input_c), mutable_ptr<scalar_t>(out), stream));
  });
  return out;
}

Grads backward_cuda(const at::Tensor& grad_output, const at::Tensor& grid, const at::Tensor& guide,
                    const at::Tensor& input, int64_t groups, bool has_offset,
                    const std::string& mode, std::array<bool, 3> output_mask) {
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
          mutable_ptr<scalar_t>(grad_guide), stream));
    }
    if (output_mask[0]) {
      using kernel_t = typename KernelType<scalar_t>::type;
      using acc_t = std::conditional_t<std::is_same_v<scalar_t, double>, double, float>;
      const auto acc_dtype = std::is_same_v<acc_t, double> ? at::kDouble : at::kFloat;
      auto work = at::empty({cuda::backward_grid_workspace<acc_t>(s)}, input.options().dtype(acc_dtype));
      C10_CUDA_CHECK((cuda::backward_grid<kernel_t, acc_t>(
          s, ptr<scalar_t>(guide_c), ptr<scalar_t>(input_c), ptr<scalar_t>(gout_c),
          work.mutable_data_ptr<acc_t>(), mutable_ptr<scalar_t>(grad_grid), stream)));
    }
  });
  return {grad_grid, grad_guide, grad_input};
}

}  // namespace

TORCH_LIBRARY_IMPL(bilateral_slice, CUDA, m) {
  m.impl("forward", &forward_cuda);
  m.impl("backward", &backward_cuda);
}

}  // namespace bilateral_slice
