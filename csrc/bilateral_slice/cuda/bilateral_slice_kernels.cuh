// Torch-free interface of bilateral_slice's CUDA kernels: raw pointers, sizes and a
// stream. The torch-facing launcher is bilateral_slice_cuda.cpp. Every function
// returns the launch's error code (cudaSuccess when all launches succeeded).
#pragma once

#include <cuda_runtime.h>

#include "../geometry.h"

namespace bilateral_slice {
namespace cuda {

// The launch plan's tuning choices (docs/design.md, "The CUDA launch plan"). The defaults
// are the production path; benchmarks set others through the private ops
// _forward_cuda_tuned / _backward_cuda_tuned (bench/README.md). The host code of the
// kernel file picks each launch's kernel, grid, block and shared memory from the shape,
// the dtype, the grid copy's alignment and these, nothing else.
struct LaunchOptions {
  int64_t stage_kb = 64;       // budget (KB) under which the pixel kernels stage a block's grid
                               // window in shared memory; 0: never (at most 227 on Hopper)
  int row_blend = 1;           // 0: never blend rows; 1: blend rows and prefetch each group's
                               // values; 2: blend rows without the prefetch
  bool grid_prefetch = true;   // the grid gradient's asynchronous copies (float and double)
  int grid_blocks_per_sm = 2;  // the grid-gradient kernel's register budget: 2 or 3 blocks per SM
};

// grid_cl (B, GD, GH, GW, Cg) from a contiguous grid (B, Cg, GD, GH, GW).
template <typename T>
cudaError_t channel_last_grid(const SliceShape& s, const T* grid, T* grid_cl, cudaStream_t stream);

// out (B, Cout, H, W) from the channel-last grid copy (B, GD, GH, GW, Cg).
template <typename T>
cudaError_t forward(const SliceShape& s, const T* grid_cl, const T* guide, const T* input,
                    T* out, cudaStream_t stream, const LaunchOptions& opt = LaunchOptions());

// grad_input (B, Cin, H, W) and grad_guide (B, H, W); either may be null (not needed).
template <typename T>
cudaError_t backward_pixels(const SliceShape& s, const T* grid_cl, const T* guide,
                            const T* input, const T* grad_out, T* grad_input, T* grad_guide,
                            cudaStream_t stream, const LaunchOptions& opt = LaunchOptions());

// Elements of the accumulator type A (float, or double for double) that backward_grid
// needs as workspace for this shape.
template <typename A>
int64_t backward_grid_workspace(const SliceShape& s);

// grad_grid (B, Cg, GD, GH, GW), contiguous, every element written; work holds
// backward_grid_workspace<A>(s) elements.
template <typename T, typename A>
cudaError_t backward_grid(const SliceShape& s, const T* guide, const T* input, const T* grad_out,
                          A* work, T* grad_grid, cudaStream_t stream,
                          const LaunchOptions& opt = LaunchOptions());

}  // namespace cuda
}  // namespace bilateral_slice
