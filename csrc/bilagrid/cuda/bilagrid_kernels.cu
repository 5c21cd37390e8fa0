// The CUDA kernels of bilagrid_slice (docs/semantics.md, "bilagrid_slice"), torch-free
// (the launcher is bilagrid_cuda.cpp). The per-pixel arithmetic is ../geometry.h, shared
// with the CPU kernels, so a pixel's output and its rgb and xy gradients have the CPU's
// bits. Four parts: each image's grid gathered channel-last (grid_index's range asserted
// there), the forward, the pixels' gradients (a thread per pixel each), and the grid
// gradient (a block per run of pixels, then a fixed-order sum per grid: deterministic
// without atomics). No part reads device data on the host.
#include <cassert>

#include "bilagrid_kernels.cuh"

// A device-side assert that NDEBUG does not remove, as c10's CUDA_KERNEL_ASSERT: a failing
// thread stops the kernel with cudaErrorAssert (raised at the next synchronising call).
#define BILAGRID_KERNEL_ASSERT(cond)                                                     \
  do {                                                                                   \
    if (!(cond)) __assert_fail(#cond, __FILE__, static_cast<unsigned>(__LINE__), __func__); \
  } while (0)

namespace bilateral_slice {
namespace bilagrid {
namespace cuda {
namespace {

constexpr int kPixelThreads = 256;

// A pixel's x and y taps: from xy, or the centre of its column and row.
template <typename T>
__device__ __forceinline__ void pixel_taps(const Shape& s, const T* xy, int64_t b, int64_t p, Taps<T>& tx,
                                           Taps<T>& ty) {
  if (xy == nullptr) {
    tx = Taps<T>(centre<T>(p % s.W, s.W), s.GW);
    ty = Taps<T>(centre<T>(p / s.W, s.H), s.GH);
  } else {
    const T* v = xy + 2 * (b * s.P + p);
    tx = Taps<T>(v[0], s.GW);
    ty = Taps<T>(v[1], s.GH);
  }
}

int64_t pixel_blocks(const Shape& s) { return (s.B * s.P + kPixelThreads - 1) / kPixelThreads; }

// ---------------------------------------------------------------------------------------
// Each image's grid, channel-last: a thread per element of gridT, reading grids (N, 12,
// L, GH, GW). Every thread checks its image's grid_index (a small copy: B grids).

template <typename T>
__global__ void __launch_bounds__(kPixelThreads)
    gather_grids_kernel(Shape s, const T* __restrict__ grids, const int64_t* __restrict__ grid_index,
                        T* __restrict__ gridT) {
  const int64_t cells = s.cells(), cellsC = cells * kCoefs;
  const int64_t e = int64_t(blockIdx.x) * kPixelThreads + threadIdx.x;
  if (e >= s.B * cellsC) return;
  const int64_t b = e / cellsC, offset = e - b * cellsC, cell = offset / kCoefs, j = offset - cell * kCoefs;
  const int64_t n = grid_index[b];
  BILAGRID_KERNEL_ASSERT(n >= 0 && n < s.N && "bilagrid_slice: grid_index must lie in [0, N), N the grids' count");
  gridT[e] = grids[(n * kCoefs + j) * cells + cell];
}

// ---------------------------------------------------------------------------------------
// Forward: a thread per pixel.

template <typename T>
__global__ void __launch_bounds__(kPixelThreads)
    forward_kernel(Shape s, const T* __restrict__ gridT, const T* __restrict__ rgb, const T* __restrict__ xy, T* __restrict__ out) {
  const int64_t q = int64_t(blockIdx.x) * kPixelThreads + threadIdx.x;
  if (q >= s.B * s.P) return;
  const int64_t b = q / s.P, p = q - b * s.P;
  Taps<T> tx, ty;
  pixel_taps(s, xy, b, p, tx, ty);
  T c[3], o[3];
  for (int k = 0; k < 3; ++k) c[k] = rgb[3 * q + k];
  forward_pixel(s, gridT + b * s.cells() * kCoefs, c, tx, ty, o);
  for (int k = 0; k < 3; ++k) out[3 * q + k] = o[k];
}

// ---------------------------------------------------------------------------------------
// Backward, the pixels' gradients: a thread per pixel.

template <typename T>
__global__ void __launch_bounds__(kPixelThreads)
    backward_pixels_kernel(Shape s, const T* __restrict__ gridT, const T* __restrict__ rgb, const T* __restrict__ xy, const T* __restrict__ grad_output,
                           T* __restrict__ grad_rgb, T* __restrict__ grad_xy) {
  const int64_t q = int64_t(blockIdx.x) * kPixelThreads + threadIdx.x;
  if (q >= s.B * s.P) return;
  const int64_t b = q / s.P, p = q - b * s.P;
  Taps<T> tx, ty;
  pixel_taps(s, xy, b, p, tx, ty);
  T c[3], go[3], gr[3], gx[2];
  for (int k = 0; k < 3; ++k) {
    c[k] = rgb[3 * q + k];
    go[k] = grad_output[3 * q + k];
  }
  // both always (registers; an address chosen at run time would put them in local memory)
  backward_pixel(s, gridT + b * s.cells() * kCoefs, c, tx, ty, go, gr, gx, static_cast<T*>(nullptr));
  if (grad_rgb)
    for (int k = 0; k < 3; ++k) grad_rgb[3 * q + k] = gr[k];
  if (grad_xy)
    for (int k = 0; k < 2; ++k) grad_xy[2 * q + k] = gx[k];
}

// ---------------------------------------------------------------------------------------
// Backward, the grid gradient. A block of 96 threads sums one run of pixels (of one
// image) into its partial gradient (cell-major, 12 values a cell). Thread t owns
// coefficient t % 12 of the cells of parity class t / 12 (the parities of the cell's x, y
// and z indices), so every element of the partial has one owner, which adds its terms
// pixel by pixel and, within a pixel, tap by tap: the CPU kernel's order within a run, with
// no atomics and no barrier between pixels. A pixel's eight taps lie in eight distinct classes except where an axis
// clamps (its two taps in one cell), so each thread usually adds one term a pixel.
// The block stages 48 pixels at a time (their taps, colours and output gradients) in shared
// memory, few enough that a 16x16x8 float partial and the stage fit 99 KB (sm_86, sm_89).

constexpr int kGridThreads = 96;          // 12 coefficients x 8 parity classes
constexpr int kStage = 48;                // pixels staged at a time
constexpr int64_t kMinRun = 4096;         // pixels; a run's partial costs a grid's zeroing and copy
constexpr int64_t kMaxRuns = 1024;        // about: enough blocks for any card
constexpr int64_t kWorkBytes = 32 << 20;  // about: the partials' workspace at most (but one partial an image)

template <typename T>
struct Staged {  // structure of arrays, kStage pixels
  T t[3][kStage], c[3][kStage], go[3][kStage];
  int32_t i0[3][kStage], i1[3][kStage];
};

template <typename T>
__global__ void __launch_bounds__(kGridThreads, 1)
    grid_gradient_kernel(Shape s, int64_t run_length, int64_t runs_per_image, bool shared,
                         const T* __restrict__ rgb, const T* __restrict__ xy, const T* __restrict__ grad_output,
                         T* __restrict__ work) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  const int64_t cellsC = s.cells() * kCoefs;
  const int64_t r = blockIdx.x, b = r / runs_per_image, begin = (r - b * runs_per_image) * run_length;
  const int64_t end = begin + run_length < s.P ? begin + run_length : s.P;  // image b's pixels [begin, end)
  T* target = work + r * cellsC;
  T* acc = shared ? reinterpret_cast<T*>(smem_raw) : target;
  Staged<T>& st = *reinterpret_cast<Staged<T>*>(smem_raw + (shared ? cellsC * sizeof(T) : 0));
  const int tid = threadIdx.x, j = tid % kCoefs, cls = tid / kCoefs;
  const int GH = int(s.GH), GW = int(s.GW);  // a grid's elements fit int (the launcher checks)

  for (int64_t e = tid; e < cellsC; e += kGridThreads) acc[e] = T(0);
  for (int64_t base = begin; base < end; base += kStage) {
    __syncthreads();  // the zeroing, or the previous batch's reads, are done
    const int64_t p = base + tid;
    if (tid < kStage && p < end) {
      const int64_t pixel = b * s.P + p;
      Taps<T> tx, ty;
      pixel_taps(s, xy, b, p, tx, ty);
      T c[3];
      for (int a = 0; a < 3; ++a) c[a] = rgb[3 * pixel + a];
      const Taps<T> tz(gray_of(c), s.L);
      st.t[0][tid] = tx.t;
      st.t[1][tid] = ty.t;
      st.t[2][tid] = tz.t;
      st.i0[0][tid] = int32_t(tx.i0);
      st.i0[1][tid] = int32_t(ty.i0);
      st.i0[2][tid] = int32_t(tz.i0);
      st.i1[0][tid] = int32_t(tx.i1);
      st.i1[1][tid] = int32_t(ty.i1);
      st.i1[2][tid] = int32_t(tz.i1);
      for (int a = 0; a < 3; ++a) {
        st.c[a][tid] = c[a];
        st.go[a][tid] = grad_output[3 * pixel + a];
      }
    }
    __syncthreads();
    const int n = end - base < kStage ? int(end - base) : kStage;
    for (int i = 0; i < n; ++i) {
      Taps<T> tx, ty, tz;
      tx.t = st.t[0][i];
      ty.t = st.t[1][i];
      tz.t = st.t[2][i];
      const T c[3] = {st.c[0][i], st.c[1][i], st.c[2][i]};
      const T go[3] = {st.go[0][i], st.go[1][i], st.go[2][i]};
      const T gA = coefficient_grad(c, go, j);
#pragma unroll
      for (int k = 0; k < 8; ++k) {
        const int ix = (k & 1) ? st.i1[0][i] : st.i0[0][i];
        const int iy = (k & 2) ? st.i1[1][i] : st.i0[1][i];
        const int iz = (k & 4) ? st.i1[2][i] : st.i0[2][i];
        if (((ix & 1) | (iy & 1) << 1 | (iz & 1) << 2) != cls) continue;
        const int e = ((iz * GH + iy) * GW + ix) * kCoefs + j;
        acc[e] = add(acc[e], mul(corner_weight(tx, ty, tz, k), gA));
      }
    }
  }
  if (!shared) return;
  __syncthreads();
  for (int64_t e = tid; e < cellsC; e += kGridThreads) target[e] = acc[e];
}

// Grid n's gradient: the partials of the images b with grid_index[b] == n, in increasing
// b, each image's runs in order, added from zero (zero where no image uses grid n). A
// thread per element of grad_grids (N, 12, L, GH, GW), as the op returns it. Each thread
// asserts every grid_index's range: a backward asked for the grid gradient only gathers no
// grid, so nothing else would.
template <typename T>
__global__ void __launch_bounds__(kPixelThreads)
    add_partials_kernel(Shape s, int64_t runs_per_image, const int64_t* __restrict__ grid_index,
                        const T* __restrict__ work, T* __restrict__ grad_grids) {
  const int64_t cells = s.cells(), cellsC = cells * kCoefs;
  const int64_t e = int64_t(blockIdx.x) * kPixelThreads + threadIdx.x;
  if (e >= s.N * cellsC) return;
  const int64_t n = e / cellsC, j = (e - n * cellsC) / cells, cell = e - n * cellsC - j * cells;
  const int64_t offset = cell * kCoefs + j;  // in a partial, channel-last
  T sum = T(0);
  for (int64_t b = 0; b < s.B; ++b) {
    const int64_t image_grid = grid_index[b];
    BILAGRID_KERNEL_ASSERT(image_grid >= 0 && image_grid < s.N &&
                           "bilagrid_slice: grid_index must lie in [0, N), N the grids' count");
    if (image_grid != n) continue;
    for (int64_t r = b * runs_per_image; r < (b + 1) * runs_per_image; ++r) sum = add(sum, work[r * cellsC + offset]);
  }
  grad_grids[e] = sum;
}

}  // namespace

template <typename T>
cudaError_t gather_grids(const Shape& s, const T* grids, const int64_t* grid_index, T* gridT, cudaStream_t stream) {
  if (s.B == 0) return cudaSuccess;
  const int64_t blocks = (s.B * s.cells() * kCoefs + kPixelThreads - 1) / kPixelThreads;
  gather_grids_kernel<T><<<unsigned(blocks), kPixelThreads, 0, stream>>>(s, grids, grid_index, gridT);
  return cudaGetLastError();
}

template <typename T>
cudaError_t forward(const Shape& s, const T* gridT, const T* rgb, const T* xy, T* out, cudaStream_t stream) {
  if (s.B * s.P == 0) return cudaSuccess;
  forward_kernel<T><<<unsigned(pixel_blocks(s)), kPixelThreads, 0, stream>>>(s, gridT, rgb, xy, out);
  return cudaGetLastError();
}

template <typename T>
cudaError_t backward_pixels(const Shape& s, const T* gridT, const T* rgb, const T* xy, const T* grad_output,
                            T* grad_rgb, T* grad_xy, cudaStream_t stream) {
  if (s.B * s.P == 0 || (grad_rgb == nullptr && grad_xy == nullptr)) return cudaSuccess;
  backward_pixels_kernel<T><<<unsigned(pixel_blocks(s)), kPixelThreads, 0, stream>>>(s, gridT, rgb, xy, grad_output,
                                                                                   grad_rgb, grad_xy);
  return cudaGetLastError();
}

GridGradPlan plan_grid_gradient(const Shape& s, int64_t element_bytes, int64_t shared_limit) {
  GridGradPlan plan;
  if (s.B * s.P == 0) return plan;
  const int64_t pixels = s.B * s.P, grid_bytes = s.cells() * kCoefs * element_bytes;
  int64_t run = (pixels + kMaxRuns - 1) / kMaxRuns;
  run = run > kMinRun ? run : kMinRun;
  const int64_t for_memory = (pixels * grid_bytes + kWorkBytes - 1) / kWorkBytes;  // ~kWorkBytes of partials
  run = run > for_memory ? run : for_memory;
  plan.run = run < s.P ? run : s.P;  // runs stay within one image
  plan.runs_per_image = (s.P + plan.run - 1) / plan.run;
  plan.runs = s.B * plan.runs_per_image;
  const int64_t staged = element_bytes == 8 ? sizeof(Staged<double>) : sizeof(Staged<float>);
  plan.shared = grid_bytes + staged <= shared_limit;
  plan.shared_bytes = (plan.shared ? grid_bytes : 0) + staged;
  return plan;
}

int64_t grid_gradient_workspace(const Shape& s, const GridGradPlan& plan) { return plan.runs * s.cells() * kCoefs; }

template <typename T>
cudaError_t backward_grid(const Shape& s, const GridGradPlan& plan, const int64_t* grid_index, const T* rgb,
                          const T* xy, const T* grad_output, T* work, T* grad_grids, cudaStream_t stream) {
  const int64_t cellsC = s.cells() * kCoefs;
  if (plan.runs > 0) {
    if (plan.shared_bytes > 48 * 1024) {
      const cudaError_t err = cudaFuncSetAttribute(grid_gradient_kernel<T>,
                                                   cudaFuncAttributeMaxDynamicSharedMemorySize, int(plan.shared_bytes));
      if (err != cudaSuccess) return err;
    }
    grid_gradient_kernel<T><<<unsigned(plan.runs), kGridThreads, plan.shared_bytes, stream>>>(
        s, plan.run, plan.runs_per_image, plan.shared, rgb, xy, grad_output, work);
  }
  const int64_t blocks = (s.N * cellsC + kPixelThreads - 1) / kPixelThreads;
  add_partials_kernel<T><<<unsigned(blocks), kPixelThreads, 0, stream>>>(s, plan.runs_per_image, grid_index, work,
                                                                        grad_grids);
  return cudaGetLastError();
}

#define BILAGRID_INSTANTIATE(T)                                                                                \
  template cudaError_t gather_grids<T>(const Shape&, const T*, const int64_t*, T*, cudaStream_t);             \
  template cudaError_t forward<T>(const Shape&, const T*, const T*, const T*, T*, cudaStream_t);              \
  template cudaError_t backward_pixels<T>(const Shape&, const T*, const T*, const T*, const T*, T*, T*,       \
                                          cudaStream_t);                                                       \
  template cudaError_t backward_grid<T>(const Shape&, const GridGradPlan&, const int64_t*, const T*, const T*, \
                                        const T*, T*, T*, cudaStream_t);
BILAGRID_INSTANTIATE(float)
BILAGRID_INSTANTIATE(double)

}  // namespace cuda
}  // namespace bilagrid
}  // namespace bilateral_slice
