// The CUDA kernels of bilagrid_slice (docs/semantics.md, "bilagrid_slice"), torch-free
// (the launcher is bilagrid_cuda.cpp). The per-pixel arithmetic is ../geometry.h, shared
// with the CPU kernels, so a pixel's output and its rgb and xy gradients have the CPU's
// bits. Three parts: the forward, the pixels' gradients (a thread per pixel each), and
// the grid gradient (a block per run of pixels, deterministic without atomics).
#include "bilagrid_kernels.cuh"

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
// Forward: a thread per pixel.

template <typename T>
__global__ void __launch_bounds__(kPixelThreads)
    forward_kernel(Shape s, const T* __restrict__ gridT, const int64_t* __restrict__ slot,
                   const T* __restrict__ rgb, const T* __restrict__ xy, T* __restrict__ out) {
  const int64_t q = int64_t(blockIdx.x) * kPixelThreads + threadIdx.x;
  if (q >= s.B * s.P) return;
  const int64_t b = q / s.P, p = q - b * s.P;
  Taps<T> tx, ty;
  pixel_taps(s, xy, b, p, tx, ty);
  T c[3], o[3];
  for (int k = 0; k < 3; ++k) c[k] = rgb[3 * q + k];
  forward_pixel(s, gridT + slot[b] * s.cells() * kCoefs, c, tx, ty, o);
  for (int k = 0; k < 3; ++k) out[3 * q + k] = o[k];
}

// ---------------------------------------------------------------------------------------
// Backward, the pixels' gradients: a thread per pixel.

template <typename T>
__global__ void __launch_bounds__(kPixelThreads)
    backward_pixels_kernel(Shape s, const T* __restrict__ gridT, const int64_t* __restrict__ slot,
                           const T* __restrict__ rgb, const T* __restrict__ xy, const T* __restrict__ grad_output,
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
  backward_pixel(s, gridT + slot[b] * s.cells() * kCoefs, c, tx, ty, go, gr, gx, static_cast<T*>(nullptr));
  if (grad_rgb)
    for (int k = 0; k < 3; ++k) grad_rgb[3 * q + k] = gr[k];
  if (grad_xy)
    for (int k = 0; k < 2; ++k) grad_xy[2 * q + k] = gx[k];
}

// ---------------------------------------------------------------------------------------
// Backward, the grid gradient. A block of 96 threads sums one run of pixels into its
// partial gradient (cell-major, 12 values a cell). Thread t owns coefficient t % 12 of the
// cells of parity class t / 12 (the parities of the cell's x, y and z indices), so every
// element of the partial has one owner, which adds its terms pixel by pixel and, within a
// pixel, tap by tap: the CPU kernel's order within a run, with no atomics and no barrier
// between pixels. A pixel's eight taps lie in eight distinct classes except where an axis
// clamps (its two taps in one cell), so each thread usually adds one term a pixel.
// The block stages 48 pixels at a time (their taps, colours and output gradients) in shared
// memory, few enough that a 16x16x8 float partial and the stage fit 99 KB (sm_86, sm_89).

constexpr int kGridThreads = 96;          // 12 coefficients x 8 parity classes
constexpr int kStage = 48;                // pixels staged at a time
constexpr int64_t kMinRun = 4096;         // pixels; a run's partial costs a grid's zeroing and copy
constexpr int64_t kMaxRuns = 1024;        // about: enough blocks for any card
constexpr int64_t kWorkBytes = 32 << 20;  // about: the partials' global workspace at most

template <typename T>
struct Staged {  // structure of arrays, kStage pixels
  T t[3][kStage], c[3][kStage], go[3][kStage];
  int32_t i0[3][kStage], i1[3][kStage];
};

template <typename T>
__global__ void __launch_bounds__(kGridThreads, 1)
    grid_gradient_kernel(Shape s, const int64_t* __restrict__ table, int64_t runs, int64_t slots, bool shared,
                         const T* __restrict__ rgb, const T* __restrict__ xy, const T* __restrict__ grad_output,
                         T* __restrict__ work, T* __restrict__ grad_gridT) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  const int64_t cellsC = s.cells() * kCoefs;
  const int64_t* run = table + 4 * int64_t(blockIdx.x);
  const int64_t k_slot = run[0], begin = run[1], end = run[2], buffer = run[3];
  const int64_t* first_image = table + 4 * runs + (slots + 1);
  const int64_t* images = first_image + (slots + 1) + first_image[k_slot];
  T* target = buffer < 0 ? grad_gridT + k_slot * cellsC : work + buffer * cellsC;
  T* acc = shared ? reinterpret_cast<T*>(smem_raw) : target;
  Staged<T>& st = *reinterpret_cast<Staged<T>*>(smem_raw + (shared ? cellsC * sizeof(T) : 0));
  const int tid = threadIdx.x, j = tid % kCoefs, cls = tid / kCoefs;
  const int GH = int(s.GH), GW = int(s.GW);  // a grid's elements fit int (plan_grid_gradient's caller checks)

  for (int64_t e = tid; e < cellsC; e += kGridThreads) acc[e] = T(0);
  for (int64_t base = begin; base < end; base += kStage) {
    __syncthreads();  // the zeroing, or the previous batch's reads, are done
    const int64_t q = base + tid;
    if (tid < kStage && q < end) {
      const int64_t m = q / s.P, b = images[m], p = q - m * s.P, pixel = b * s.P + p;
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

// The partials of each grid with several runs, added in run order.
template <typename T>
__global__ void __launch_bounds__(kPixelThreads)
    add_partials_kernel(int64_t cellsC, const int64_t* __restrict__ table, int64_t runs, int64_t slots,
                        const T* __restrict__ work, T* __restrict__ grad_gridT) {
  const int64_t e = int64_t(blockIdx.x) * kPixelThreads + threadIdx.x;
  if (e >= slots * cellsC) return;
  const int64_t k = e / cellsC, offset = e - k * cellsC;
  const int64_t* first_run = table + 4 * runs;
  const int64_t r0 = first_run[k], r1 = first_run[k + 1];
  if (r1 - r0 < 2) return;  // one run wrote the gradient itself
  T sum = T(0);
  for (int64_t r = r0; r < r1; ++r) sum = add(sum, work[table[4 * r + 3] * cellsC + offset]);
  grad_gridT[e] = sum;
}

}  // namespace

template <typename T>
cudaError_t forward(const Shape& s, const T* gridT, const int64_t* slot, const T* rgb, const T* xy, T* out,
                    cudaStream_t stream) {
  if (s.B * s.P == 0) return cudaSuccess;
  forward_kernel<T><<<unsigned(pixel_blocks(s)), kPixelThreads, 0, stream>>>(s, gridT, slot, rgb, xy, out);
  return cudaGetLastError();
}

template <typename T>
cudaError_t backward_pixels(const Shape& s, const T* gridT, const int64_t* slot, const T* rgb, const T* xy,
                            const T* grad_output, T* grad_rgb, T* grad_xy, cudaStream_t stream) {
  if (s.B * s.P == 0 || (grad_rgb == nullptr && grad_xy == nullptr)) return cudaSuccess;
  backward_pixels_kernel<T><<<unsigned(pixel_blocks(s)), kPixelThreads, 0, stream>>>(s, gridT, slot, rgb, xy, grad_output,
                                                                           grad_rgb, grad_xy);
  return cudaGetLastError();
}

GridGradPlan plan_grid_gradient(const Shape& s, const int64_t* slot, int64_t slots, int64_t element_bytes,
                                int64_t shared_limit) {
  GridGradPlan plan;
  plan.slots = slots;
  const int64_t pixels = s.B * s.P, grid_bytes = s.cells() * kCoefs * element_bytes;
  int64_t run = (pixels + kMaxRuns - 1) / kMaxRuns;
  run = run > kMinRun ? run : kMinRun;
  const int64_t for_memory = (pixels * grid_bytes + kWorkBytes - 1) / kWorkBytes;  // at most ~kWorkBytes of partials
  plan.run = run > for_memory ? run : for_memory;
  std::vector<std::vector<int64_t>> images(slots);
  for (int64_t b = 0; b < s.B; ++b) images[slot[b]].push_back(b);
  std::vector<int64_t> runs, first_run, first_image;
  int64_t image_count = 0;
  for (int64_t k = 0; k < slots; ++k) {
    first_run.push_back(int64_t(runs.size() / 4));
    first_image.push_back(image_count);
    image_count += int64_t(images[k].size());
    const int64_t total = int64_t(images[k].size()) * s.P;
    const int64_t n = total == 0 ? 0 : (total + plan.run - 1) / plan.run;
    for (int64_t i = 0; i < n; ++i) {
      const int64_t stop = (i + 1) * plan.run < total ? (i + 1) * plan.run : total;
      runs.insert(runs.end(), {k, i * plan.run, stop, n == 1 ? -1 : plan.buffers++});
    }
  }
  first_run.push_back(int64_t(runs.size() / 4));
  first_image.push_back(image_count);
  plan.runs = int64_t(runs.size() / 4);
  plan.table = runs;
  plan.table.insert(plan.table.end(), first_run.begin(), first_run.end());
  plan.table.insert(plan.table.end(), first_image.begin(), first_image.end());
  for (const auto& list : images) plan.table.insert(plan.table.end(), list.begin(), list.end());
  const int64_t staged = element_bytes == 8 ? sizeof(Staged<double>) : sizeof(Staged<float>);
  plan.shared = grid_bytes + staged <= shared_limit;
  plan.shared_bytes = (plan.shared ? grid_bytes : 0) + staged;
  return plan;
}

int64_t grid_gradient_workspace(const Shape& s, const GridGradPlan& plan) { return plan.buffers * s.cells() * kCoefs; }

template <typename T>
cudaError_t backward_grid(const Shape& s, const GridGradPlan& plan, const int64_t* table, const T* rgb, const T* xy,
                          const T* grad_output, T* work, T* grad_gridT, cudaStream_t stream) {
  if (plan.runs == 0) return cudaSuccess;
  if (plan.shared_bytes > 48 * 1024) {
    const cudaError_t err = cudaFuncSetAttribute(grid_gradient_kernel<T>, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                                 int(plan.shared_bytes));
    if (err != cudaSuccess) return err;
  }
  grid_gradient_kernel<T><<<unsigned(plan.runs), kGridThreads, plan.shared_bytes, stream>>>(
      s, table, plan.runs, plan.slots, plan.shared, rgb, xy, grad_output, work, grad_gridT);
  if (plan.buffers > 0) {
    const int64_t cellsC = s.cells() * kCoefs, blocks = (plan.slots * cellsC + kPixelThreads - 1) / kPixelThreads;
    add_partials_kernel<T><<<unsigned(blocks), kPixelThreads, 0, stream>>>(cellsC, table, plan.runs, plan.slots, work,
                                                                 grad_gridT);
  }
  return cudaGetLastError();
}

#define BILAGRID_INSTANTIATE(T)                                                                                  \
  template cudaError_t forward<T>(const Shape&, const T*, const int64_t*, const T*, const T*, T*, cudaStream_t); \
  template cudaError_t backward_pixels<T>(const Shape&, const T*, const int64_t*, const T*, const T*, const T*,   \
                                          T*, T*, cudaStream_t);                                                 \
  template cudaError_t backward_grid<T>(const Shape&, const GridGradPlan&, const int64_t*, const T*, const T*,    \
                                        const T*, T*, T*, cudaStream_t);
BILAGRID_INSTANTIATE(float)
BILAGRID_INSTANTIATE(double)

}  // namespace cuda
}  // namespace bilagrid
}  // namespace bilateral_slice
