// Torch-free interface of bilagrid_slice's CUDA kernels (bilagrid_kernels.cu): raw
// pointers, sizes and a stream. The torch-facing launcher is bilagrid_cuda.cpp. Every
// launching function returns the launch's error code (cudaSuccess when all succeeded).
//
// Nothing here reads device data on the host: grid_index's range is asserted on the device
// (gather_grids), and the grid gradient's plan depends on the shapes only, so a call queues
// its kernels without waiting for the device.
//
// Layouts: grids (N, 12, L, GH, GW) as the op takes them; gridT (B, L, GH, GW, 12), each
// image's grid channel-last (gather_grids); rgb, out, grad_output (B, P, 3); xy (B, P, 2) or
// null for the pixel centres.
#pragma once

#include <cuda_runtime.h>

#include <cstdint>

#include "../geometry.h"

namespace bilateral_slice {
namespace bilagrid {
namespace cuda {

// gridT[b] = grids[grid_index[b]] channel-last. A grid_index outside [0, N) fails the launch
// with a device-side assert (as PyTorch's index kernels do): the next synchronising call
// raises, and the CUDA context is unusable after it.
template <typename T>
cudaError_t gather_grids(const Shape& s, const T* grids, const int64_t* grid_index, T* gridT, cudaStream_t stream);

// out from gridT at each pixel's taps.
template <typename T>
cudaError_t forward(const Shape& s, const T* gridT, const T* rgb, const T* xy, T* out, cudaStream_t stream);

// grad_rgb (B, P, 3) and grad_xy (B, P, 2), either null where not needed.
template <typename T>
cudaError_t backward_pixels(const Shape& s, const T* gridT, const T* rgb, const T* xy, const T* grad_output,
                            T* grad_rgb, T* grad_xy, cudaStream_t stream);

// The grid gradient's plan, from the shapes only (so the bits depend on them only): each
// image's pixels cut into runs of one length; one thread block sums each run into a
// partial gradient of its own in the workspace (accumulated in shared memory where it
// fits, else in place); then each grid n adds, in a fixed order, the partials of the
// images b with grid_index[b] == n in increasing b, each image's runs in order.
struct GridGradPlan {
  int64_t run = 0;             // the pixels of a run (an image's last run fewer)
  int64_t runs_per_image = 0;  // ceil(P / run)
  int64_t runs = 0;            // B * runs_per_image: the partials in the workspace
  bool shared = false;         // the partial accumulated in shared memory (else in global memory)
  int64_t shared_bytes = 0;    // dynamic shared memory per block
};

// shared_limit: the bytes of dynamic shared memory a block may opt in to on this device
// (the partial stays in global memory where it does not fit).
GridGradPlan plan_grid_gradient(const Shape& s, int64_t element_bytes, int64_t shared_limit);

// Elements of T the workspace holds for this plan.
int64_t grid_gradient_workspace(const Shape& s, const GridGradPlan& plan);

// grad_grids (N, 12, L, GH, GW), every element written (zero for a grid no image uses);
// grid_index (B,) on the device, its range asserted here too.
template <typename T>
cudaError_t backward_grid(const Shape& s, const GridGradPlan& plan, const int64_t* grid_index, const T* rgb,
                          const T* xy, const T* grad_output, T* work, T* grad_grids, cudaStream_t stream);

}  // namespace cuda
}  // namespace bilagrid
}  // namespace bilateral_slice
