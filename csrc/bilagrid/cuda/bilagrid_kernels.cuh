// Torch-free interface of bilagrid_slice's CUDA kernels (bilagrid_kernels.cu): raw
// pointers, sizes and a stream. The torch-facing launcher is bilagrid_cuda.cpp. Every
// launching function returns the launch's error code (cudaSuccess when all succeeded).
//
// Layouts, as the CPU kernels take them: gridT (slots, L, GH, GW, 12), the grids that
// grid_index uses, channel-last (checks.h, channel_last); slot (B,) each image's grid among
// them; rgb, out, grad_output (B, P, 3); xy (B, P, 2) or null for the pixel centres.
#pragma once

#include <cuda_runtime.h>

#include <cstdint>
#include <vector>

#include "../geometry.h"

namespace bilateral_slice {
namespace bilagrid {
namespace cuda {

// out from gridT at each pixel's taps.
template <typename T>
cudaError_t forward(const Shape& s, const T* gridT, const int64_t* slot, const T* rgb, const T* xy, T* out,
                    cudaStream_t stream);

// grad_rgb (B, P, 3) and grad_xy (B, P, 2), either null where not needed.
template <typename T>
cudaError_t backward_pixels(const Shape& s, const T* gridT, const int64_t* slot, const T* rgb, const T* xy,
                            const T* grad_output, T* grad_rgb, T* grad_xy, cudaStream_t stream);

// The grid gradient's plan, made on the host from the images' slots (its runs depend on
// the shapes only, so the bits do): per used grid, its images in batch order, their pixels
// cut into runs of one length; one thread block sums each run into a partial gradient of
// its own, in shared memory where it fits, else in global memory; the partials of a grid
// are then added in run order. A grid with one run writes its gradient directly.
struct GridGradPlan {
  int64_t slots = 0, runs = 0, run = 0;  // run: the pixels of a run (the last of a grid fewer)
  int64_t buffers = 0;                   // partial gradients in the workspace
  bool shared = false;                   // the partial in shared memory (else in global memory)
  int64_t shared_bytes = 0;              // dynamic shared memory per block
  // The table the kernels read (copied to the device by the caller), int64:
  // [runs x (slot, begin, end, buffer)] [first run of each slot, slots + 1]
  // [first image of each slot, slots + 1] [the images by slot, B]; begin and end count
  // the pixels of the slot's images concatenated; buffer -1: the slot's gradient itself.
  std::vector<int64_t> table;
};

// `slot` on the host; shared_limit: the bytes of dynamic shared memory a block may opt in
// to on this device (the partial goes to global memory where it does not fit).
GridGradPlan plan_grid_gradient(const Shape& s, const int64_t* slot, int64_t slots, int64_t element_bytes,
                                int64_t shared_limit);

// Elements of T the workspace holds for this plan.
int64_t grid_gradient_workspace(const Shape& s, const GridGradPlan& plan);

// grad_gridT (slots, L, GH, GW, 12), every element written; table: plan.table on the device.
template <typename T>
cudaError_t backward_grid(const Shape& s, const GridGradPlan& plan, const int64_t* table, const T* rgb, const T* xy,
                          const T* grad_output, T* work, T* grad_gridT, cudaStream_t stream);

}  // namespace cuda
}  // namespace bilagrid
}  // namespace bilateral_slice
