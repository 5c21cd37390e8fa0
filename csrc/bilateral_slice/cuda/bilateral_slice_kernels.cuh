// Torch-free interface of bilateral_slice's CUDA kernels: raw pointers, sizes and a
// stream. The torch-facing launcher is bilateral_slice_cuda.cpp. Every function
// returns the launch's error code (cudaSuccess when all launches succeeded).
#pragma once

#include <cuda_runtime.h>

#include "../geometry.h"

namespace bilateral_slice {
namespace cuda {

// grid_cl (B, GD, GH, GW, Cg) from a contiguous grid (B, Cg, GD, GH, GW).
template <typename T>
cudaError_t channel_last_grid(const SliceShape& s, const T* grid, T* grid_cl, cudaStream_t stream);

// out (B, Cout, H, W) from the channel-last grid copy (B, GD, GH, GW, Cg).
template <typename T>
cudaError_t forward(const SliceShape& s, const T* grid_cl, const T* guide, const T* input,
                    T* out, cudaStream_t stream);

// grad_input (B, Cin, H, W) and grad_guide (B, H, W); either may be null (not needed).
template <typename T>
cudaError_t backward_pixels(const SliceShape& s, const T* grid_cl, const T* guide,
                            const T* input, const T* grad_out, T* grad_input, T* grad_guide,
                            cudaStream_t stream);

// Elements of the accumulator type A (float, or double for double) that backward_grid
// needs as workspace for this shape.
template <typename A>
int64_t backward_grid_workspace(const SliceShape& s);

// grad_grid (B, Cg, GD, GH, GW), contiguous, every element written; work holds
// backward_grid_workspace<A>(s) elements.
template <typename T, typename A>
cudaError_t backward_grid(const SliceShape& s, const T* guide, const T* input, const T* grad_out,
                          A* work, T* grad_grid, cudaStream_t stream);

}  // namespace cuda
}  // namespace bilateral_slice
