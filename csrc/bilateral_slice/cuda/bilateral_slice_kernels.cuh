// Torch-free interface of bilateral_slice's CUDA kernels: raw pointers, sizes and a
// stream. The torch-facing launcher is bilateral_slice_cuda.cpp. Every function
// returns the launch's error code (cudaSuccess when all launches succeeded).
#pragma once

#include <cuda_runtime.h>

#include "../geometry.h"

namespace bilateral_slice {
namespace cuda {

// out (B, Cout, H, W) from the channel-last grid copy (B, GD, GH, GW, Cg).
template <typename T>
cudaError_t forward(const SliceShape& s, const T* grid_cl, const T* guide, const T* input,
                    T* out, cudaStream_t stream);

// grad_input (B, Cin, H, W) and grad_guide (B, H, W); either may be null (not needed).
template <typename T>
cudaError_t backward_pixels(const SliceShape& s, const T* grid_cl, const T* guide,
                            const T* input, const T* grad_out, T* grad_input, T* grad_guide,
                            cudaStream_t stream);

// How the grid gradient is split: `splits` blocks share each cell's footprint, each
// writing a partial sum that a second kernel adds in a fixed order. The launcher
// allocates workspace_elements() accumulator values (float, or double for double).
struct GridGradPlan {
  int64_t splits;
  int64_t workspace_elements;
};
GridGradPlan plan_backward_grid(const SliceShape& s, bool accumulator_is_output, int sm_count);

// grad_grid (B, Cg, GD, GH, GW). workspace: plan.workspace_elements accumulators or null.
template <typename T, typename A>
cudaError_t backward_grid(const SliceShape& s, const GridGradPlan& plan, const T* guide,
                          const T* input, const T* grad_out, T* grad_grid, A* workspace,
                          cudaStream_t stream);

}  // namespace cuda
}  // namespace bilateral_slice
