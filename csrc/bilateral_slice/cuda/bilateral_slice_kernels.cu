// CUDA kernels of bilateral_slice: forward, the per-pixel backward (input and guide
// gradients) and the grid gradient as a gather. Torch-free (raw pointers, templates)
// so that they compile with plain nvcc; bilateral_slice_cuda.cpp launches them.
//
// Forward and backward_pixels: one thread per pixel. The eight grid taps of a pixel
// are eight channel vectors of the channel-last grid copy, read with 16-byte loads
// where the type and channel count allow (VEC = 4 floats); the coefficients live in
// registers only. Adjacent threads are adjacent pixels, so input/output accesses
// coalesce and the grid taps of a warp fall on a few cells (L1 hits).
//
// Grid gradient: one block per (cell, channel chunk, footprint split); its threads own
// (channel, depth bin) accumulators and loop in a fixed order over the pixels whose taps
// touch the cell, staged in shared memory. No atomics: the same bits every run.
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <algorithm>

#include "bilateral_slice_kernels.cuh"

namespace bilateral_slice {
namespace cuda {
namespace {

constexpr int kThreads = 256;

template <typename T>
struct AccType {
  using type = float;
};
template <>
struct AccType<double> {
  using type = double;
};
template <typename T>
using acc_t = typename AccType<T>::type;

template <typename A, typename T>
__device__ __forceinline__ A to_acc(T v) {
  return static_cast<A>(v);
}
template <>
__device__ __forceinline__ float to_acc<float, __half>(__half v) {
  return __half2float(v);
}
template <>
__device__ __forceinline__ float to_acc<float, __nv_bfloat16>(__nv_bfloat16 v) {
  return __bfloat162float(v);
}

template <typename T, typename A>
__device__ __forceinline__ T from_acc(A v) {
  return static_cast<T>(v);
}
template <>
__device__ __forceinline__ __half from_acc<__half, float>(float v) {
  return __float2half(v);
}
template <>
__device__ __forceinline__ __nv_bfloat16 from_acc<__nv_bfloat16, float>(float v) {
  return __float2bfloat16(v);
}

// VEC consecutive channels of one tap, as accumulators.
template <int VEC, typename T, typename A>
__device__ __forceinline__ void load_channels(const T* p, A* out) {
#pragma unroll
  for (int k = 0; k < VEC; ++k) out[k] = to_acc<A>(__ldg(p + k));
}
template <>
__device__ __forceinline__ void load_channels<4, float, float>(const float* p, float* out) {
  const float4 v = __ldg(reinterpret_cast<const float4*>(p));
  out[0] = v.x;
  out[1] = v.y;
  out[2] = v.z;
  out[3] = v.w;
}

// The eight taps of one pixel: element offsets into the image's channel-last grid,
// weights, and the weights' derivatives with respect to the guide.
template <typename A>
struct PixelTaps {
  int64_t off[8];
  A w[8];
  A dw[8];
};

template <typename A>
__device__ __forceinline__ PixelTaps<A> pixel_taps(const SliceShape& s, int64_t y, int64_t x,
                                                    A guide) {
  const Taps<A> ty = spatial_taps<A>(y, s.H, s.GH);
  const Taps<A> tx = spatial_taps<A>(x, s.W, s.GW);
  const Taps<A> tz = depth_taps<A>(guide, s.GD, s.llt);
  PixelTaps<A> p;
#pragma unroll
  for (int k = 0; k < 8; ++k) {
    const int64_t z = (k & 4) ? tz.i1 : tz.i0, yy = (k & 2) ? ty.i1 : ty.i0,
                  xx = (k & 1) ? tx.i1 : tx.i0;
    const A wxy = ((k & 2) ? ty.w1 : ty.w0) * ((k & 1) ? tx.w1 : tx.w0);
    p.off[k] = ((z * s.GH + yy) * s.GW + xx) * s.Cg;
    p.w[k] = ((k & 4) ? tz.w1 : tz.w0) * wxy;
    p.dw[k] = ((k & 4) ? tz.dw1 : tz.dw0) * wxy;
  }
  return p;
}

template <typename T, typename A, int VEC>
__global__ void __launch_bounds__(kThreads)
    forward_kernel(const SliceShape s, const T* __restrict__ grid_cl, const T* __restrict__ guide,
                   const T* __restrict__ input, T* __restrict__ out) {
  const int64_t HW = s.H * s.W;
  const int64_t idx = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (idx >= s.B * HW) return;
  const int64_t b = idx / HW, p = idx - b * HW, y = p / s.W, x = p - y * s.W;
  const PixelTaps<A> t = pixel_taps<A>(s, y, x, to_acc<A>(guide[idx]));
  const T* grid_b = grid_cl + b * s.GD * s.GH * s.GW * s.Cg;
  const T* in = input + b * s.Cin * HW + p;
  T* o = out + b * s.Cout * HW + p;
  // Channels run in order c = co*K + i; (co, i) advance with them.
  int64_t co = 0, i = 0;
  const T* v = in;
  A acc = A(0);
  for (int64_t c0 = 0; c0 < s.Cg; c0 += VEC) {
    A a[VEC];
#pragma unroll
    for (int k = 0; k < VEC; ++k) a[k] = A(0);
#pragma unroll
    for (int tap = 0; tap < 8; ++tap) {
      A g[VEC];
      load_channels<VEC>(grid_b + t.off[tap] + c0, g);
#pragma unroll
      for (int k = 0; k < VEC; ++k) a[k] += t.w[tap] * g[k];
    }
#pragma unroll
    for (int k = 0; k < VEC; ++k) {
      acc += i < s.kin ? a[k] * to_acc<A>(v[i * HW]) : a[k];
      if (++i == s.K) {
        o[co * HW] = from_acc<T>(acc);
        acc = A(0);
        i = 0;
        ++co;
        v = in + (co / s.kout) * s.kin * HW;
      }
    }
  }
}

template <typename T, typename A>
__global__ void __launch_bounds__(kThreads)
    backward_pixels_kernel(const SliceShape s, const T* __restrict__ grid_cl,
                           const T* __restrict__ guide, const T* __restrict__ input,
                           const T* __restrict__ grad_out, T* __restrict__ grad_input,
                           T* __restrict__ grad_guide) {
  const int64_t HW = s.H * s.W;
  const int64_t idx = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (idx >= s.B * HW) return;
  const int64_t b = idx / HW, p = idx - b * HW, y = p / s.W, x = p - y * s.W;
  const PixelTaps<A> t = pixel_taps<A>(s, y, x, to_acc<A>(guide[idx]));
  const T* grid_b = grid_cl + b * s.GD * s.GH * s.GW * s.Cg;
  const T* in = input + b * s.Cin * HW + p;
  const T* go = grad_out + b * s.Cout * HW + p;
  T* gin = grad_input ? grad_input + b * s.Cin * HW + p : nullptr;
  A gguide = A(0);
  for (int64_t g = 0; g < s.groups; ++g) {
    for (int64_t i = 0; i < s.K; ++i) {
      const bool is_input = i < s.kin;
      const A v = is_input ? to_acc<A>(in[(g * s.kin + i) * HW]) : A(1);
      A acc = A(0);
      for (int64_t o = 0; o < s.kout; ++o) {
        const int64_t co = g * s.kout + o, c = co * s.K + i;
        const A gout = to_acc<A>(go[co * HW]);
        A a = A(0), da = A(0);
#pragma unroll
        for (int tap = 0; tap < 8; ++tap) {
          const A val = to_acc<A>(__ldg(grid_b + t.off[tap] + c));
          a += t.w[tap] * val;
          da += t.dw[tap] * val;
        }
        acc += a * gout;
        gguide += da * gout * v;
      }
      if (gin && is_input) gin[(g * s.kin + i) * HW] = from_acc<T>(acc);
    }
  }
  if (grad_guide) grad_guide[idx] = from_acc<T>(gguide);
}

// Pixels staged per round in shared memory, and its layout: channel rows of
// (pixels + 1) values, the +1 keeping threads that read different channels of one
// pixel on different banks.
struct Staging {
  int pixels;
  size_t bytes(const SliceShape& s, size_t acc_size) const {
    return (s.Cin + s.Cout) * (pixels + 1) * acc_size + pixels * (2 * acc_size + 2 * sizeof(int));
  }
};

Staging staging_for(const SliceShape& s, size_t acc_size) {
  const size_t budget = 40 * 1024;
  int pixels = static_cast<int>(budget / ((s.Cin + s.Cout + 2) * acc_size + 2 * sizeof(int))) - 1;
  return Staging{std::max(1, std::min(64, pixels))};
}

template <typename T, typename A>
__global__ void __launch_bounds__(kThreads)
    backward_grid_kernel(const SliceShape s, const int pixels_per_round, const int64_t splits,
                         const T* __restrict__ guide, const T* __restrict__ input,
                         const T* __restrict__ grad_out, T* __restrict__ grad_grid,
                         A* __restrict__ partial) {
  extern __shared__ unsigned char smem_raw[];
  const int P = pixels_per_round, stride = P + 1;
  A* s_gout = reinterpret_cast<A*>(smem_raw);
  A* s_in = s_gout + s.Cout * stride;
  A* s_a0 = s_in + s.Cin * stride;
  A* s_a1 = s_a0 + P;
  int* s_z0 = reinterpret_cast<int*>(s_a1 + P);
  int* s_z1 = s_z0 + P;

  const int64_t cells = s.GH * s.GW;
  const int64_t b = blockIdx.x / cells, cell = blockIdx.x - b * cells;
  const int64_t gy = cell / s.GW, gx = cell - gy * s.GW;
  const int64_t cz = static_cast<int64_t>(blockIdx.y) * blockDim.x + threadIdx.x;
  const bool active = cz < s.Cg * s.GD;
  const int64_t c = active ? cz / s.GD : 0, z = active ? cz - c * s.GD : 0;
  const int64_t co = c / s.K, i = c - co * s.K;
  const int64_t ci = (co / s.kout) * s.kin + i;
  const bool is_input = i < s.kin;

  int64_t ylo, yhi, xlo, xhi;
  pixel_range_of_cell(gy, s.H, s.GH, &ylo, &yhi);
  pixel_range_of_cell(gx, s.W, s.GW, &xlo, &xhi);
  // This split's share of the footprint rows.
  const int64_t rows = yhi - ylo + 1, per_split = (rows + splits - 1) / splits;
  const int64_t y_begin = ylo + blockIdx.z * per_split;
  const int64_t y_end = min(yhi + 1, y_begin + per_split);
  const int64_t width = xhi - xlo + 1;
  const int64_t n = y_end > y_begin ? (y_end - y_begin) * width : 0;
  const int64_t HW = s.H * s.W;
  const T* guide_b = guide + b * HW;
  const T* in_b = input + b * s.Cin * HW;
  const T* gout_b = grad_out + b * s.Cout * HW;

  A acc = A(0);
  for (int64_t base = 0; base < n; base += P) {
    const int count = static_cast<int>(min(static_cast<int64_t>(P), n - base));
    __syncthreads();  // the previous round's reads are done
    // Weights of this cell for each staged pixel, zero where the cell is no tap of it.
    for (int k = threadIdx.x; k < count; k += blockDim.x) {
      const int64_t q = base + k, y = y_begin + q / width, x = xlo + q % width;
      const Taps<A> ty = spatial_taps<A>(y, s.H, s.GH), tx = spatial_taps<A>(x, s.W, s.GW);
      const A wy = (ty.i0 == gy ? ty.w0 : A(0)) + (ty.i1 == gy ? ty.w1 : A(0));
      const A wx = (tx.i0 == gx ? tx.w0 : A(0)) + (tx.i1 == gx ? tx.w1 : A(0));
      const Taps<A> tz = depth_taps<A>(to_acc<A>(guide_b[y * s.W + x]), s.GD, s.llt);
      s_a0[k] = wy * wx * tz.w0;
      s_a1[k] = wy * wx * tz.w1;
      s_z0[k] = static_cast<int>(tz.i0);
      s_z1[k] = static_cast<int>(tz.i1);
    }
    // Channel values of the staged pixels; consecutive threads read consecutive pixels.
    for (int64_t e = threadIdx.x; e < (s.Cin + s.Cout) * count; e += blockDim.x) {
      const int64_t ch = e / count, k = e - ch * count;
      const int64_t q = base + k, y = y_begin + q / width, x = xlo + q % width;
      const int64_t pix = y * s.W + x;
      if (ch < s.Cout)
        s_gout[ch * stride + k] = to_acc<A>(gout_b[ch * HW + pix]);
      else
        s_in[(ch - s.Cout) * stride + k] = to_acc<A>(in_b[(ch - s.Cout) * HW + pix]);
    }
    __syncthreads();
    if (active) {
      const A* gorow = s_gout + co * stride;
      const A* inrow = s_in + (is_input ? ci : 0) * stride;
      for (int k = 0; k < count; ++k) {
        const A w = (s_z0[k] == z ? s_a0[k] : A(0)) + (s_z1[k] == z ? s_a1[k] : A(0));
        acc += w * gorow[k] * (is_input ? inrow[k] : A(1));
      }
    }
  }
  if (!active) return;
  const int64_t out_index = (((b * s.Cg + c) * s.GD + z) * s.GH + gy) * s.GW + gx;
  if (partial) {
    partial[blockIdx.z * s.B * s.Cg * s.GD * cells + out_index] = acc;
  } else {
    grad_grid[out_index] = from_acc<T>(acc);
  }
}

template <typename T, typename A>
__global__ void __launch_bounds__(kThreads)
    reduce_splits_kernel(const A* __restrict__ partial, int64_t splits, int64_t n,
                         T* __restrict__ grad_grid) {
  const int64_t idx = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (idx >= n) return;
  A sum = A(0);
  for (int64_t k = 0; k < splits; ++k) sum += partial[k * n + idx];  // fixed order
  grad_grid[idx] = from_acc<T>(sum);
}

unsigned int blocks_for(int64_t n) { return static_cast<unsigned int>((n + kThreads - 1) / kThreads); }

}  // namespace

template <typename T>
cudaError_t forward(const SliceShape& s, const T* grid_cl, const T* guide, const T* input, T* out,
                    cudaStream_t stream) {
  const int64_t n = s.B * s.H * s.W;
  if (n == 0) return cudaSuccess;
  using A = acc_t<T>;
  if (sizeof(T) == 4 && sizeof(A) == 4 && s.Cg % 4 == 0)
    forward_kernel<T, A, 4><<<blocks_for(n), kThreads, 0, stream>>>(s, grid_cl, guide, input, out);
  else
    forward_kernel<T, A, 1><<<blocks_for(n), kThreads, 0, stream>>>(s, grid_cl, guide, input, out);
  return cudaGetLastError();
}

template <typename T>
cudaError_t backward_pixels(const SliceShape& s, const T* grid_cl, const T* guide, const T* input,
                            const T* grad_out, T* grad_input, T* grad_guide, cudaStream_t stream) {
  const int64_t n = s.B * s.H * s.W;
  if (n == 0 || (!grad_input && !grad_guide)) return cudaSuccess;
  backward_pixels_kernel<T, acc_t<T>><<<blocks_for(n), kThreads, 0, stream>>>(
      s, grid_cl, guide, input, grad_out, grad_input, grad_guide);
  return cudaGetLastError();
}

GridGradPlan plan_backward_grid(const SliceShape& s, bool accumulator_is_output, int sm_count) {
  const int64_t chunks = (s.Cg * s.GD + kThreads - 1) / kThreads;
  const int64_t blocks = s.B * s.GH * s.GW * chunks;
  int64_t ylo, yhi;
  pixel_range_of_cell(0, s.H, s.GH, &ylo, &yhi);
  const int64_t rows = yhi - ylo + 1;
  // Enough blocks to fill the card several times over, never more splits than rows.
  const int64_t target = 8 * static_cast<int64_t>(sm_count);
  int64_t splits = blocks >= target ? 1 : (target + blocks - 1) / blocks;
  splits = std::max<int64_t>(1, std::min<int64_t>({splits, rows, 64}));
  const int64_t numel = s.B * s.Cg * s.GD * s.GH * s.GW;
  const bool direct = splits == 1 && accumulator_is_output;
  return GridGradPlan{splits, direct ? 0 : splits * numel};
}

template <typename T, typename A>
cudaError_t backward_grid(const SliceShape& s, const GridGradPlan& plan, const T* guide,
                          const T* input, const T* grad_out, T* grad_grid, A* workspace,
                          cudaStream_t stream) {
  const int64_t numel = s.B * s.Cg * s.GD * s.GH * s.GW;
  if (numel == 0) return cudaSuccess;
  const Staging st = staging_for(s, sizeof(A));
  const size_t smem = st.bytes(s, sizeof(A));
  auto kernel = backward_grid_kernel<T, A>;
  if (smem > 48 * 1024) {
    cudaError_t e = cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                         static_cast<int>(smem));
    if (e != cudaSuccess) return e;
  }
  const dim3 grid(static_cast<unsigned int>(s.B * s.GH * s.GW),
                  static_cast<unsigned int>((s.Cg * s.GD + kThreads - 1) / kThreads),
                  static_cast<unsigned int>(plan.splits));
  kernel<<<grid, kThreads, smem, stream>>>(s, st.pixels, plan.splits, guide, input, grad_out,
                                           grad_grid, workspace);
  cudaError_t e = cudaGetLastError();
  if (e != cudaSuccess || !workspace) return e;
  reduce_splits_kernel<T, A><<<blocks_for(numel), kThreads, 0, stream>>>(workspace, plan.splits,
                                                                         numel, grad_grid);
  return cudaGetLastError();
}

#define BS_INSTANTIATE(T)                                                                     \
  template cudaError_t forward<T>(const SliceShape&, const T*, const T*, const T*, T*,          \
                                  cudaStream_t);                                              \
  template cudaError_t backward_pixels<T>(const SliceShape&, const T*, const T*, const T*,      \
                                          const T*, T*, T*, cudaStream_t);                    \
  template cudaError_t backward_grid<T, acc_t<T>>(const SliceShape&, const GridGradPlan&,       \
                                                  const T*, const T*, const T*, T*, acc_t<T>*, \
                                                  cudaStream_t);
BS_INSTANTIATE(float)
BS_INSTANTIATE(double)
BS_INSTANTIATE(__half)
BS_INSTANTIATE(__nv_bfloat16)
#undef BS_INSTANTIATE

}  // namespace cuda
}  // namespace bilateral_slice
