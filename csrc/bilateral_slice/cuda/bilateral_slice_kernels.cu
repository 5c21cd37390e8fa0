// CUDA kernels of bilateral_slice: forward, the per-pixel backward (input and guide
// gradients) and the grid gradient as a gather. Torch-free (raw pointers, templates)
// so that they compile with plain nvcc; bilateral_slice_cuda.cpp launches them.
//
// Forward and backward_pixels: one thread per pixel, blocks of 32x8 pixels (a warp is
// 32 consecutive pixels of a row: coalesced; a block's grid taps fall on a few cells:
// L1 hits). The eight taps of a pixel are eight channel vectors of the channel-last
// grid copy, read with 16-byte loads where type and channel count allow (VEC = 4
// floats); coefficients live in registers only. No integer division in the loops. The
// group shapes of LLT and HDRNet have compile-time kernels (*_fixed_kernel): one aligned
// run of K coefficients per output channel, a group's inputs in registers. Where a block's
// cells are wide, those shapes take the row-blending kernels (*_rows_kernel, below): each
// warp (one pixel row) first blends its cells along y, so a pixel reads 4 taps, not 8,
// and each group's per-pixel values arrive by asynchronous copies a few groups ahead.
//
// Grid gradient: a block sweeps the cell rows of one segment of one cell column gx and
// takes, row by row, the pixels whose lower taps are (gy, gx), so each pixel is visited
// once; each thread owns one grid channel and sums, in registers and in pixel order, its
// contributions to the 2x2 cells (gy..gy+1, gx..gx+1) times the depth bins, a pixel row
// at a time (the row's pixels share their y weights, applied once at its end). A row is
// complete once the next row's pixels are in (the sums for gy + 1 are carried in
// registers), and is written once into a workspace of two sides per cell (what the
// cell's own column and its left neighbour add); a small kernel sums the sides and the
// segment boundaries' carried rows in a fixed order while transposing into grad_grid's
// layout. No atomics, no read-modify-write: the same bits every run. Each round stages
// the pixels' output gradients and inputs in shared memory, a warp per channel row (in
// float and double by asynchronous copies, one round ahead of the sums; 16 bytes a copy
// where the cell's pixel rows are aligned runs, as with LLT's 8-pixel cells).
#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <cuda_pipeline.h>

#include <algorithm>
#include <cstdint>
#include <type_traits>

#include "bilateral_slice_kernels.cuh"

namespace bilateral_slice {
namespace cuda {
namespace {

constexpr int kThreads = 256;
constexpr int kTileX = 32, kTileY = 8;  // pixels of a forward/backward_pixels block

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

// One spatial tap's two depth terms of a coefficient's slope in the depth position,
// dw0 * v0 + dw1 * v1, each product and the sum rounded on its own (__fmul_rn, __fadd_rn:
// nvcc may not contract them into a fused multiply-add). Where hdrnet clamps both depth
// taps onto one bin (v0 == v1, dw1 == -dw0) the pair is then an exact zero, as on the CPU
// and the reference (docs/semantics.md, "Non-finite values"); a fused dw1 * v1 + round(dw0
// * v0) would keep a rounding residue.
__device__ __forceinline__ float depth_pair(float dw0, float v0, float dw1, float v1) {
  return __fadd_rn(__fmul_rn(dw0, v0), __fmul_rn(dw1, v1));
}
__device__ __forceinline__ double depth_pair(double dw0, double v0, double dw1, double v1) {
  return __dadd_rn(__dmul_rn(dw0, v0), __dmul_rn(dw1, v1));
}

// VEC consecutive channels of one tap, as accumulators; from shared memory when
// STAGED, else through the read-only cache.
template <int VEC, bool STAGED, typename T, typename A>
__device__ __forceinline__ void load_channels(const T* p, A* out) {
#pragma unroll
  for (int k = 0; k < VEC; ++k) out[k] = to_acc<A>(STAGED ? p[k] : __ldg(p + k));
}
template <>
__device__ __forceinline__ void load_channels<4, false, float, float>(const float* p, float* out) {
  const float4 v = __ldg(reinterpret_cast<const float4*>(p));
  out[0] = v.x;
  out[1] = v.y;
  out[2] = v.z;
  out[3] = v.w;
}
template <>
__device__ __forceinline__ void load_channels<4, true, float, float>(const float* p, float* out) {
  const float4 v = *reinterpret_cast<const float4*>(p);
  out[0] = v.x;
  out[1] = v.y;
  out[2] = v.z;
  out[3] = v.w;
}

template <>
__device__ __forceinline__ void load_channels<2, false, float, float>(const float* p, float* out) {
  const float2 v = __ldg(reinterpret_cast<const float2*>(p));
  out[0] = v.x;
  out[1] = v.y;
}
template <>
__device__ __forceinline__ void load_channels<2, true, float, float>(const float* p, float* out) {
  const float2 v = *reinterpret_cast<const float2*>(p);
  out[0] = v.x;
  out[1] = v.y;
}

// N consecutive channels, as 16-byte loads where N allows (p aligned to N elements).
template <int N, bool STAGED, typename T, typename A>
__device__ __forceinline__ void load_run(const T* p, A* out) {
  if constexpr (N % 4 == 0) {
#pragma unroll
    for (int q = 0; q < N; q += 4) load_channels<4, STAGED>(p + q, out + q);
  } else {
    load_channels<N, STAGED>(p, out);
  }
}

// The part of an image's channel-last grid that a kernel reads through: either the
// whole grid in global memory (cells y0 = x0 = 0, ny = GH, nx = GW, cell stride Cg) or
// the block's window of it staged in shared memory (cell stride Cg + pad, so that
// threads reading one channel of different cells hit different banks).
struct Window {
  int64_t y0, x0, ny, nx, cell_stride;
};

// The eight taps of one pixel: element offsets (of type I) into the window, weights,
// and the weights' slopes in the depth position (tap k + 4 is tap k's upper depth bin).
template <typename A, typename I>
struct PixelTaps {
  I off[8];
  A w[8];
  A dw[8];
};

// Offsets into a window staged in shared memory fit 32 bits (half the registers and
// the integer work of 64-bit ones); into a whole grid in global memory they may not.
template <bool STAGED>
using window_index_t = std::conditional_t<STAGED, int, int64_t>;

template <typename A, typename I>
__device__ __forceinline__ PixelTaps<A, I> pixel_taps(const SliceShape& s, const Window& win,
                                                       int64_t y, int64_t x, A guide) {
  const Taps<A> ty = spatial_taps<A>(y, s.H, s.GH);
  const Taps<A> tx = spatial_taps<A>(x, s.W, s.GW);
  const Taps<A> tz = depth_taps<A>(guide, s.GD, s.llt);
  PixelTaps<A, I> p;
#pragma unroll
  for (int k = 0; k < 8; ++k) {
    const int64_t z = (k & 4) ? tz.i1 : tz.i0, yy = ((k & 2) ? ty.i1 : ty.i0) - win.y0,
                  xx = ((k & 1) ? tx.i1 : tx.i0) - win.x0;
    const A wxy = ((k & 2) ? ty.w1 : ty.w0) * ((k & 1) ? tx.w1 : tx.w0);
    p.off[k] = static_cast<I>(((z * win.ny + yy) * win.nx + xx) * win.cell_stride);
    p.w[k] = ((k & 4) ? tz.w1 : tz.w0) * wxy;
    p.dw[k] = ((k & 4) ? tz.dw1 : tz.dw0) * wxy;
  }
  return p;
}

// Vector loads need their addresses aligned; the grid copy usually is (a fresh
// allocation), a caller's already channel-last view need not be.
bool aligned16(const void* p) { return reinterpret_cast<uintptr_t>(p) % 16 == 0; }

dim3 pixel_blocks(const SliceShape& s) {
  return dim3(static_cast<unsigned int>((s.W + kTileX - 1) / kTileX),
              static_cast<unsigned int>((s.H + kTileY - 1) / kTileY), static_cast<unsigned int>(s.B));
}

// Shared-memory staging of a block's grid window: most cells a 32x8 pixel block can
// touch, and whether that fits the budget (else the kernels read global memory).
constexpr int kCellPad = 4;

struct Staging {
  int64_t ny, nx;  // window cells (upper bounds over all blocks)
  bool enabled;
  size_t bytes(const SliceShape& s, size_t elem) const {  // the cells, then their offsets
    const size_t cells = size_t(s.GD * ny * nx);
    return enabled ? cells * (s.Cg + kCellPad) * elem + cells * sizeof(int64_t) + 16 : 0;
  }
};

// The widest window of any block along one axis, computed with the kernels' own tap
// arithmetic (A), so that the allocation and the device agree exactly.
template <typename A>
int64_t widest_window(int64_t tile, int64_t size, int64_t cells) {
  int64_t widest = 1;
  for (int64_t first = 0; first < size; first += tile) {
    const int64_t last = std::min(first + tile - 1, size - 1);
    widest = std::max(widest, spatial_taps<A>(last, size, cells).i1 -
                                  spatial_taps<A>(first, size, cells).i0 + 1);
  }
  return widest;
}

// The staging budget (LaunchOptions::stage_kb; 0 turns staging off).
size_t stage_budget(const LaunchOptions& opt) { return static_cast<size_t>(opt.stage_kb) * 1024; }

template <typename A>
Staging staging_for(const SliceShape& s, size_t elem, const LaunchOptions& opt) {
  Staging st{widest_window<A>(kTileY, s.H, s.GH), widest_window<A>(kTileX, s.W, s.GW), true};
  st.enabled = st.bytes(s, elem) <= stage_budget(opt);
  return st;
}

// The cells that the taps of this pixel block fall on (cell_stride left to the caller).
template <typename A>
__device__ __forceinline__ Window block_cells(const SliceShape& s) {
  const int64_t x_first = static_cast<int64_t>(blockIdx.x) * kTileX;
  const int64_t y_first = static_cast<int64_t>(blockIdx.y) * kTileY;
  const int64_t x_last = min(x_first + kTileX - 1, s.W - 1), y_last = min(y_first + kTileY - 1, s.H - 1);
  Window w;
  w.x0 = spatial_taps<A>(x_first, s.W, s.GW).i0;
  w.y0 = spatial_taps<A>(y_first, s.H, s.GH).i0;
  w.nx = spatial_taps<A>(x_last, s.W, s.GW).i1 - w.x0 + 1;
  w.ny = spatial_taps<A>(y_last, s.H, s.GH).i1 - w.y0 + 1;
  w.cell_stride = 0;
  return w;
}

// Copies the block's window into shared memory (all threads take part) and returns it.
template <typename T, typename A>
__device__ Window stage_window(const SliceShape& s, const T* __restrict__ grid_b, T* s_grid) {
  Window w = block_cells<A>(s);
  w.cell_stride = s.Cg + kCellPad;
  const int Cg = static_cast<int>(s.Cg);
  const int cells = static_cast<int>(s.GD * w.ny * w.nx);
  const int tid = threadIdx.y * blockDim.x + threadIdx.x, nthreads = blockDim.x * blockDim.y;
  // Global offset of each window cell, then the copy without per-element division.
  const size_t table = (size_t(cells) * w.cell_stride * sizeof(T) + 7) / 8 * 8;  // 8-byte aligned
  int64_t* cell_offset = reinterpret_cast<int64_t*>(reinterpret_cast<unsigned char*>(s_grid) + table);
  for (int cell = tid; cell < cells; cell += nthreads) {
    const int cx = cell % static_cast<int>(w.nx), rest = cell / static_cast<int>(w.nx);
    const int cy = rest % static_cast<int>(w.ny), z = rest / static_cast<int>(w.ny);
    cell_offset[cell] = ((z * s.GH + w.y0 + cy) * s.GW + w.x0 + cx) * s.Cg;
  }
  __syncthreads();
  int cell = tid / Cg, c = tid - cell * Cg;
  const int dcell = nthreads / Cg, dc = nthreads - dcell * Cg;
  while (cell < cells) {
    s_grid[cell * w.cell_stride + c] = grid_b[cell_offset[cell] + c];
    cell += dcell;
    c += dc;
    if (c >= Cg) {
      c -= Cg;
      ++cell;
    }
  }
  __syncthreads();
  return w;
}

// The grid that a pixel block reads: its image's channel-last grid, or (STAGED) the
// block's window of it copied into shared memory; win describes which.
template <typename T, typename A, bool STAGED>
__device__ __forceinline__ const T* block_grid(const SliceShape& s, const T* __restrict__ grid_cl,
                                               unsigned char* smem, Window& win) {
  const T* grid_b = grid_cl + static_cast<int64_t>(blockIdx.z) * s.GD * s.GH * s.GW * s.Cg;
  win = Window{0, 0, s.GH, s.GW, s.Cg};
  if (!STAGED) return grid_b;
  win = stage_window<T, A>(s, grid_b, reinterpret_cast<T*>(smem));
  return reinterpret_cast<const T*>(smem);
}

template <typename T, typename A, int VEC, bool STAGED>
__global__ void __launch_bounds__(kThreads)
    forward_kernel(const SliceShape s, const T* __restrict__ grid_cl, const T* __restrict__ guide,
                   const T* __restrict__ input, T* __restrict__ out) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  const int64_t x = static_cast<int64_t>(blockIdx.x) * kTileX + threadIdx.x;
  const int64_t y = static_cast<int64_t>(blockIdx.y) * kTileY + threadIdx.y;
  const int64_t b = blockIdx.z;
  Window win;
  const T* grid_b = block_grid<T, A, STAGED>(s, grid_cl, smem_raw, win);
  if (x >= s.W || y >= s.H) return;
  const int64_t HW = s.H * s.W, p = y * s.W + x;
  const auto t = pixel_taps<A, window_index_t<STAGED>>(s, win, y, x, to_acc<A>(guide[b * HW + p]));
  // Channels run in order c = (g*kout + o)*K + i; the counters follow them.
  const T* v = input + b * s.Cin * HW + p;  // input channel g*kin of the current group
  T* o_ptr = out + b * s.Cout * HW + p;     // output channel g*kout + o
  int64_t i = 0, o = 0;
  A acc = A(0);
  for (int64_t c0 = 0; c0 < s.Cg; c0 += VEC) {
    A a[VEC];
#pragma unroll
    for (int k = 0; k < VEC; ++k) a[k] = A(0);
#pragma unroll
    for (int tap = 0; tap < 8; ++tap) {
      A g[VEC];
      load_channels<VEC, STAGED>(grid_b + t.off[tap] + c0, g);
#pragma unroll
      for (int k = 0; k < VEC; ++k) a[k] += t.w[tap] * g[k];
    }
#pragma unroll
    for (int k = 0; k < VEC; ++k) {
      acc += i < s.kin ? a[k] * to_acc<A>(v[i * HW]) : a[k];
      if (++i == s.K) {
        *o_ptr = from_acc<T>(acc);
        o_ptr += HW;
        acc = A(0);
        i = 0;
        if (++o == s.kout) {
          o = 0;
          v += s.kin * HW;
        }
      }
    }
  }
}

// forward for a compile-time group shape (KIN inputs, OFFSET): a group's inputs are read
// once into registers, and each output channel's K = KIN + OFFSET coefficients are one
// aligned run of the grid (16-byte loads for float), with none of the generic kernel's
// per-channel bookkeeping (which made that one bound by integer instructions).
// (At most 64 registers: four blocks per SM, as many as the staged window allows.)
template <typename T, typename A, int KIN, bool OFFSET, bool STAGED>
__global__ void __launch_bounds__(kThreads, 4)
    forward_fixed_kernel(const SliceShape s, const T* __restrict__ grid_cl, const T* __restrict__ guide,
                         const T* __restrict__ input, T* __restrict__ out) {
  constexpr int K = KIN + (OFFSET ? 1 : 0);
  extern __shared__ __align__(16) unsigned char smem_raw[];
  const int64_t x = static_cast<int64_t>(blockIdx.x) * kTileX + threadIdx.x;
  const int64_t y = static_cast<int64_t>(blockIdx.y) * kTileY + threadIdx.y;
  const int64_t b = blockIdx.z;
  Window win;
  const T* grid_b = block_grid<T, A, STAGED>(s, grid_cl, smem_raw, win);
  if (x >= s.W || y >= s.H) return;
  const int64_t HW = s.H * s.W, p = y * s.W + x;
  const auto t = pixel_taps<A, window_index_t<STAGED>>(s, win, y, x, to_acc<A>(guide[b * HW + p]));
  const T* in = input + b * s.Cin * HW + p;
  T* o_ptr = out + b * s.Cout * HW + p;
  const T* coef = grid_b;  // output channel co's run starts at co * K
  // (Loading the next group's inputs ahead, as backward_pixels_fixed does, spills
  // registers here under the 64-register bound.)
  for (int64_t g = 0; g < s.groups; ++g, in += KIN * HW) {
    A v[KIN];
#pragma unroll
    for (int i = 0; i < KIN; ++i) v[i] = to_acc<A>(in[i * HW]);
    for (int64_t o = 0; o < s.kout; ++o, coef += K, o_ptr += HW) {
      A a[K];
#pragma unroll
      for (int k = 0; k < K; ++k) a[k] = A(0);
#pragma unroll
      for (int tap = 0; tap < 8; ++tap) {
        A val[K];
        load_run<K, STAGED>(coef + t.off[tap], val);
#pragma unroll
        for (int k = 0; k < K; ++k) a[k] += t.w[tap] * val[k];
      }
      A acc = OFFSET ? a[K - 1] : A(0);
#pragma unroll
      for (int i = 0; i < KIN; ++i) acc += a[i] * v[i];
      *o_ptr = from_acc<T>(acc);
    }
  }
}

template <typename T, typename A, bool STAGED>
__global__ void __launch_bounds__(kThreads)
    backward_pixels_kernel(const SliceShape s, const T* __restrict__ grid_cl,
                           const T* __restrict__ guide, const T* __restrict__ input,
                           const T* __restrict__ grad_out, T* __restrict__ grad_input,
                           T* __restrict__ grad_guide) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  const int64_t x = static_cast<int64_t>(blockIdx.x) * kTileX + threadIdx.x;
  const int64_t y = static_cast<int64_t>(blockIdx.y) * kTileY + threadIdx.y;
  const int64_t b = blockIdx.z;
  Window win;
  const T* grid_b = block_grid<T, A, STAGED>(s, grid_cl, smem_raw, win);
  if (x >= s.W || y >= s.H) return;
  const int64_t HW = s.H * s.W, p = y * s.W + x;
  const auto t = pixel_taps<A, window_index_t<STAGED>>(s, win, y, x, to_acc<A>(guide[b * HW + p]));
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
        for (int tap = 0; tap < 4; ++tap) {  // a spatial tap's two depth bins at a time
          A lower, upper;
          load_channels<1, STAGED>(grid_b + t.off[tap] + c, &lower);
          load_channels<1, STAGED>(grid_b + t.off[tap + 4] + c, &upper);
          a += t.w[tap] * lower;
          a += t.w[tap + 4] * upper;
          da += depth_pair(t.dw[tap], lower, t.dw[tap + 4], upper);
        }
        acc += a * gout;
        gguide += da * (gout * v);  // the slope times the coefficient's gradient
      }
      if (gin && is_input) gin[(g * s.kin + i) * HW] = from_acc<T>(acc);
    }
  }
  if (grad_guide) grad_guide[b * HW + p] = from_acc<T>(gguide * A(s.GD));  // z's slope in the guide
}

// backward_pixels for a compile-time group shape (KIN inputs, OFFSET): each output
// channel's K = KIN + OFFSET coefficients are one aligned run of the grid (16-byte loads
// for float), and the group's input gradients stay in registers.
template <typename T, typename A, int KIN, bool OFFSET, bool STAGED>
__global__ void __launch_bounds__(kThreads)
    backward_pixels_fixed_kernel(const SliceShape s, const T* __restrict__ grid_cl,
                                 const T* __restrict__ guide, const T* __restrict__ input,
                                 const T* __restrict__ grad_out, T* __restrict__ grad_input,
                                 T* __restrict__ grad_guide) {
  constexpr int K = KIN + (OFFSET ? 1 : 0);
  extern __shared__ __align__(16) unsigned char smem_raw[];
  const int64_t x = static_cast<int64_t>(blockIdx.x) * kTileX + threadIdx.x;
  const int64_t y = static_cast<int64_t>(blockIdx.y) * kTileY + threadIdx.y;
  const int64_t b = blockIdx.z;
  Window win;
  const T* grid_b = block_grid<T, A, STAGED>(s, grid_cl, smem_raw, win);
  if (x >= s.W || y >= s.H) return;
  const int64_t HW = s.H * s.W, p = y * s.W + x;
  const auto t = pixel_taps<A, window_index_t<STAGED>>(s, win, y, x, to_acc<A>(guide[b * HW + p]));
  const T* in = input + b * s.Cin * HW + p;
  const T* go = grad_out + b * s.Cout * HW + p;
  T* gin = grad_input ? grad_input + b * s.Cin * HW + p : nullptr;
  A gguide = A(0);
  // (Loading the next group's inputs and output gradients ahead measured slower on the
  // H100: 1.53 against 1.43 ms at llt-camera.)
  for (int64_t g = 0; g < s.groups; ++g) {
    A v[KIN], gsum[KIN];
#pragma unroll
    for (int i = 0; i < KIN; ++i) {
      v[i] = to_acc<A>(in[(g * KIN + i) * HW]);
      gsum[i] = A(0);
    }
    for (int64_t co = g * s.kout; co < (g + 1) * s.kout; ++co) {
      const A gout = to_acc<A>(go[co * HW]);
      A a[K], da[K];
#pragma unroll
      for (int k = 0; k < K; ++k) a[k] = da[k] = A(0);
#pragma unroll
      for (int tap = 0; tap < 4; ++tap) {  // a spatial tap's two depth bins at a time
        A lower[K], upper[K];
        load_run<K, STAGED>(grid_b + t.off[tap] + co * K, lower);
        load_run<K, STAGED>(grid_b + t.off[tap + 4] + co * K, upper);
#pragma unroll
        for (int k = 0; k < K; ++k) {
          a[k] += t.w[tap] * lower[k];
          a[k] += t.w[tap + 4] * upper[k];
          da[k] += depth_pair(t.dw[tap], lower[k], t.dw[tap + 4], upper[k]);
        }
      }
#pragma unroll
      for (int i = 0; i < KIN; ++i) {
        gsum[i] += a[i] * gout;
        gguide += da[i] * (gout * v[i]);  // the slope times the coefficient's gradient
      }
      if (OFFSET) gguide += da[K - 1] * gout;
    }
    if (gin) {
#pragma unroll
      for (int i = 0; i < KIN; ++i) gin[(g * KIN + i) * HW] = from_acc<T>(gsum[i]);
    }
  }
  if (grad_guide) grad_guide[b * HW + p] = from_acc<T>(gguide * A(s.GD));  // z's slope in the guide
}

// Row blending, for the compile-time group shapes where a block's cells are wide (few
// cells per pixel row): a block's warps are its pixel rows (kTileX = 32), and all pixels
// of a row share their y taps. So each warp first blends, kRowChunk coefficient channels
// at a time, the block's cells along y with its row's two taps into a buffer of its own,
// [GD][nx][kRowStride] in the accumulator type, and its pixels then read 4 taps (two
// depth bins x two cell columns) instead of 8: the per-pixel kernels are bound by these
// shared-memory reads (8 taps x Cg values a pixel). The cells come from the channel-last
// grid through L1 (staging the block's window first measured slower on the H100: 1.63
// against 1.10 ms forward at llt-camera). Two buffers per warp: building the next chunk
// never overwrites one that a lane may still read, one __syncwarp a chunk.
constexpr int kRowChunk = 16;  // K (2, 4 or 8) divides it: a chunk holds whole output channels
constexpr int kRowStride = kRowChunk + 4;  // a quarter-warp's different cells on different banks

// A group's per-pixel values (its inputs; in the backward also its output gradients) are
// copied into shared memory asynchronously kPrefetch groups ahead, so that more of the
// memory traffic is in flight than one group's loads. Each lane copies its own pixel's
// values and reads them back itself: no barrier, only the wait on its own copies.
constexpr int kPrefetch = 4;

// Row blending pays where building a row's buffer (3 loads or stores per cell and
// channel, shared by the row's 32 pixels) costs less than the 4 taps it saves a pixel.
constexpr int64_t kRowMaxCells = 42;  // GD x nx: 3 * GD * nx * Cg / 32 < 4 * Cg

// Shared memory of a block: each warp's two row buffers, then (prefetching) each warp's
// kPrefetch slots of `per_group` values a lane.
size_t row_buffer_bytes(const SliceShape& s, const Staging& st, size_t acc) {
  return size_t(kTileY) * 2 * s.GD * st.nx * kRowStride * acc;
}
size_t prefetch_bytes(int per_group, size_t elem) { return size_t(kTileY) * kPrefetch * per_group * 32 * elem; }

// How the warp's lanes split one chunk's cells: lane l takes channels [q*VB, q*VB + VB) of
// cells l / per_cell, + step, + 2 step, ...; lanes past step * per_cell idle.
struct RowSplit {
  int per_cell, step, q, z, cx;
  bool active;
};
template <int VB>
__device__ __forceinline__ RowSplit row_split(int n_ch, int nx, int lane) {
  RowSplit r;
  r.per_cell = n_ch / VB;
  r.step = 32 / r.per_cell;
  const int cell = lane / r.per_cell;
  r.q = lane - cell * r.per_cell;
  r.active = cell < r.step;
  r.z = cell / nx;
  r.cx = cell - r.z * nx;
  return r;
}

// Where a warp's row reads the cells it blends, in 32-bit offsets (row_plan checks that an
// image's grid fits them): `lower` is the cell (depth 0, the row's lower grid row, the
// block's first cell column), `upper` the step to the upper grid row; wy0 and wy1 the
// row's y weights.
template <typename T, typename A>
struct RowSource {
  const T* lower;
  int upper, depth_step, cell_stride, nx, n_cells;
  A wy0, wy1;
};

// Builds a warp's buffer for the chunk's channels [c0, c0 + n_ch) (the split's): every
// depth bin and cell column of the block, blended along y.
template <int VB, typename T, typename A>
__device__ __forceinline__ void blend_rows(const RowSource<T, A>& r, const RowSplit& sp, int c0, A* buf) {
  if (!sp.active) return;
  const T* p = r.lower + c0 + sp.q * VB;
  A* d = buf + sp.q * VB;
  int z = sp.z, cx = sp.cx;
  for (int cell = z * r.nx + cx; cell < r.n_cells; cell += sp.step) {
    const int at = z * r.depth_step + cx * r.cell_stride;
    A g0[VB], g1[VB];
    load_run<VB, false>(p + at, g0);
    load_run<VB, false>(p + at + r.upper, g1);
#pragma unroll
    for (int k = 0; k < VB; ++k) d[cell * kRowStride + k] = r.wy0 * g0[k] + r.wy1 * g1[k];
    for (cx += sp.step; cx >= r.nx; cx -= r.nx) ++z;
  }
}

// A pixel's 4 taps into its row's buffer: t = 2 * (upper depth bin) + (upper cell column).
template <typename A>
struct RowTaps {
  int off[4];
  A w[4];
  A dw[4];
};

// What a row-blending kernel's warp sets up: where its row's cells come from, its two
// buffers, its pixel's taps into them, its prefetch slots. Pixels past the image's right
// edge (x >= W) take part in building and in the warp's barriers with the taps of the
// last column.
template <typename T, typename A>
struct RowWarp {
  RowSource<T, A> src;
  A* buffers;
  T* slots;
  RowTaps<A> taps;
};
template <typename T, typename A>
__device__ __forceinline__ RowWarp<T, A> row_warp(const SliceShape& s, const T* grid_b, unsigned char* smem,
                                                  int per_group, int64_t x, int64_t y, A guide) {
  const Window cells = block_cells<A>(s);
  const Taps<A> ty = spatial_taps<A>(y, s.H, s.GH);
  RowWarp<T, A> w;
  RowSource<T, A>& r = w.src;
  r.lower = grid_b + (ty.i0 * s.GW + cells.x0) * s.Cg;
  r.upper = static_cast<int>((ty.i1 - ty.i0) * s.GW * s.Cg);
  r.depth_step = static_cast<int>(s.GH * s.GW * s.Cg);
  r.cell_stride = static_cast<int>(s.Cg);
  r.nx = static_cast<int>(cells.nx);
  r.n_cells = static_cast<int>(s.GD * cells.nx);
  r.wy0 = ty.w0;
  r.wy1 = ty.w1;
  const int buffer = r.n_cells * kRowStride;
  w.buffers = reinterpret_cast<A*>(smem) + threadIdx.y * 2 * buffer;
  w.slots = reinterpret_cast<T*>(reinterpret_cast<A*>(smem) + kTileY * 2 * buffer) +
            threadIdx.y * kPrefetch * per_group * 32;
  const Taps<A> tx = spatial_taps<A>(x, s.W, s.GW);
  const Taps<A> tz = depth_taps<A>(guide, s.GD, s.llt);
#pragma unroll
  for (int t = 0; t < 4; ++t) {
    const int64_t z = (t & 2) ? tz.i1 : tz.i0, cx = ((t & 1) ? tx.i1 : tx.i0) - cells.x0;
    const A wx = (t & 1) ? tx.w1 : tx.w0;
    w.taps.off[t] = static_cast<int>((z * cells.nx + cx) * kRowStride);
    w.taps.w[t] = ((t & 2) ? tz.w1 : tz.w0) * wx;
    w.taps.dw[t] = ((t & 2) ? tz.dw1 : tz.dw0) * wx;
  }
  return w;
}

// A group's per-pixel values for one lane: n_a channel rows from `a` (stride HW) then n_b
// from `b`, either read now (PREFETCH false) or copied into the lane's slot for group g
// (of kPrefetch) and read back later. issue() commits a copy group even when it copies
// nothing, so that the count of groups in flight stays the same for every group.
template <typename T, bool PREFETCH>
struct GroupValues {
  T* slots;  // [kPrefetch][per_group][32], this warp's
  int per_group, lane;
  __device__ __forceinline__ void issue(int g, bool exists, const T* a, int n_a, const T* b, int n_b,
                                        int64_t HW) const {
    if constexpr (PREFETCH) {
      T* slot = slots + (g % kPrefetch) * per_group * 32 + lane;
      if (exists) {
        for (int i = 0; i < n_a; ++i) __pipeline_memcpy_async(slot + i * 32, a + i * HW, sizeof(T));
        for (int i = 0; i < n_b; ++i) __pipeline_memcpy_async(slot + (n_a + i) * 32, b + i * HW, sizeof(T));
      }
      __pipeline_commit();
    }
  }
  // Value i (< n_a: of a, else of b) of group g, whose copies issue(g) made kPrefetch
  // groups earlier (the wait leaves the kPrefetch - 1 later groups in flight).
  __device__ __forceinline__ void wait() const {
    if constexpr (PREFETCH) __pipeline_wait_prior(kPrefetch - 1);
  }
  __device__ __forceinline__ T get(int g, int i, const T* a, int n_a, const T* b, int64_t HW) const {
    if constexpr (PREFETCH) return slots[((g % kPrefetch) * per_group + i) * 32 + lane];
    return i < n_a ? a[i * HW] : b[(i - n_a) * HW];
  }
};

// A row-blending kernel's thread: its pixel (the last column's for x >= W) and image.
struct RowPixel {
  int64_t b, y, x, HW, p;  // x clamped into the image; p = y * W + x
  bool valid;              // x < W: the pixel is the image's
};
__device__ __forceinline__ RowPixel row_pixel(const SliceShape& s) {
  RowPixel px;
  const int64_t x = static_cast<int64_t>(blockIdx.x) * kTileX + threadIdx.x;
  px.y = static_cast<int64_t>(blockIdx.y) * kTileY + threadIdx.y;
  px.b = blockIdx.z;
  px.valid = x < s.W;
  px.x = min(x, s.W - 1);
  px.HW = s.H * s.W;
  px.p = px.y * s.W + px.x;
  return px;
}

// The chunks of a row-blending kernel: for each, the warp builds its buffer, then
// output(coefficients) runs for each of the chunk's output channels in order, with the
// channel's K coefficient columns at `coefficients` (offset by a tap's rw.taps.off).
template <int K, typename T, typename A, typename Output>
__device__ __forceinline__ void for_each_output(const SliceShape& s, const RowWarp<T, A>& rw, Output output) {
  constexpr int VB = K < 4 ? K : 4;
  const RowSplit full = row_split<VB>(kRowChunk, rw.src.nx, threadIdx.x);
  const int Cg = static_cast<int>(s.Cg), buffer = rw.src.n_cells * kRowStride;
  for (int c0 = 0, chunk = 0; c0 < Cg; c0 += kRowChunk, ++chunk) {
    const int n_ch = min(kRowChunk, Cg - c0);
    A* buf = rw.buffers + (chunk & 1) * buffer;
    blend_rows<VB>(rw.src, n_ch == kRowChunk ? full : row_split<VB>(n_ch, rw.src.nx, threadIdx.x), c0, buf);
    __syncwarp();
    for (int j = 0; j < n_ch; j += K) output(static_cast<const A*>(buf + j));
  }
}

// The pixel's sliced coefficients of one output channel (a) and, with DERIVATIVE, their
// slopes in the depth position (da), from the chunk's buffer. The forward's sum runs in
// tap order; with DERIVATIVE a cell column's two depth bins come together (depth_pair).
template <int K, bool DERIVATIVE, typename A>
__device__ __forceinline__ void slice_row_taps(const RowTaps<A>& taps, const A* coefficients, A (&a)[K], A (&da)[K]) {
#pragma unroll
  for (int k = 0; k < K; ++k) a[k] = da[k] = A(0);
  if constexpr (DERIVATIVE) {
#pragma unroll
    for (int tap = 0; tap < 2; ++tap) {  // tap + 2: the same cell column's upper depth bin
      A lower[K], upper[K];
      load_run<K, true>(coefficients + taps.off[tap], lower);
      load_run<K, true>(coefficients + taps.off[tap + 2], upper);
#pragma unroll
      for (int k = 0; k < K; ++k) {
        a[k] += taps.w[tap] * lower[k];
        a[k] += taps.w[tap + 2] * upper[k];
        da[k] += depth_pair(taps.dw[tap], lower[k], taps.dw[tap + 2], upper[k]);
      }
    }
  } else {
#pragma unroll
    for (int tap = 0; tap < 4; ++tap) {
      A val[K];
      load_run<K, true>(coefficients + taps.off[tap], val);
#pragma unroll
      for (int k = 0; k < K; ++k) a[k] += taps.w[tap] * val[k];
    }
  }
}

template <typename T, typename A, int KIN, bool OFFSET, bool PREFETCH>
__global__ void __launch_bounds__(kThreads, 4)
    forward_rows_kernel(const SliceShape s, const T* __restrict__ grid_cl, const T* __restrict__ guide,
                        const T* __restrict__ input, T* __restrict__ out) {
  constexpr int K = KIN + (OFFSET ? 1 : 0);
  extern __shared__ __align__(16) unsigned char smem_raw[];
  const RowPixel px = row_pixel(s);
  if (px.y >= s.H) return;  // the whole warp: no block-wide barrier in this kernel
  const int64_t HW = px.HW;
  const RowWarp<T, A> rw = row_warp<T, A>(s, grid_cl + px.b * s.GD * s.GH * s.GW * s.Cg, smem_raw, KIN, px.x, px.y,
                                          to_acc<A>(guide[px.b * HW + px.p]));
  const int kout = static_cast<int>(s.kout), groups = static_cast<int>(s.groups);
  const T* in = input + px.b * s.Cin * HW + px.p;
  T* o_ptr = out + px.b * s.Cout * HW + px.p;
  const GroupValues<T, PREFETCH> gv{rw.slots, KIN, static_cast<int>(threadIdx.x)};
  for (int g = 0; g < kPrefetch; ++g) gv.issue(g, g < groups, in + g * KIN * HW, KIN, nullptr, 0, HW);
  A v[KIN];
  int g = -1, o = kout;  // the current group and its output channel: at kout, the next group
  for_each_output<K>(s, rw, [&](const A* coefficients) {
    if (o == kout) {
      o = 0;
      ++g;
      gv.wait();
#pragma unroll
      for (int i = 0; i < KIN; ++i) v[i] = px.valid ? to_acc<A>(gv.get(g, i, in + g * KIN * HW, KIN, nullptr, HW)) : A(0);
    }
    A a[K], unused[K];
    slice_row_taps<K, false>(rw.taps, coefficients, a, unused);
    A acc = OFFSET ? a[K - 1] : A(0);
#pragma unroll
    for (int i = 0; i < KIN; ++i) acc += a[i] * v[i];
    if (px.valid) *o_ptr = from_acc<T>(acc);
    o_ptr += HW;
    if (++o == kout) {  // the group's slot is read (its values used): copy group g + kPrefetch into it
      const int next = g + kPrefetch;
      gv.issue(next, next < groups, in + next * KIN * HW, KIN, nullptr, 0, HW);
    }
  });
}

template <typename T, typename A, int KIN, bool OFFSET, bool PREFETCH>
__global__ void __launch_bounds__(kThreads)
    backward_pixels_rows_kernel(const SliceShape s, const T* __restrict__ grid_cl,
                                const T* __restrict__ guide, const T* __restrict__ input,
                                const T* __restrict__ grad_out, T* __restrict__ grad_input,
                                T* __restrict__ grad_guide) {
  constexpr int K = KIN + (OFFSET ? 1 : 0);
  extern __shared__ __align__(16) unsigned char smem_raw[];
  const RowPixel px = row_pixel(s);
  if (px.y >= s.H) return;  // the whole warp: no block-wide barrier in this kernel
  const int64_t HW = px.HW;
  const int kout = static_cast<int>(s.kout), groups = static_cast<int>(s.groups);
  const RowWarp<T, A> rw = row_warp<T, A>(s, grid_cl + px.b * s.GD * s.GH * s.GW * s.Cg, smem_raw, KIN + kout,
                                          px.x, px.y, to_acc<A>(guide[px.b * HW + px.p]));
  const T* in = input + px.b * s.Cin * HW + px.p;
  const T* go = grad_out + px.b * s.Cout * HW + px.p;
  T* gin = grad_input ? grad_input + px.b * s.Cin * HW + px.p : nullptr;
  const GroupValues<T, PREFETCH> gv{rw.slots, KIN + kout, static_cast<int>(threadIdx.x)};
  for (int g = 0; g < kPrefetch; ++g)
    gv.issue(g, g < groups, in + g * KIN * HW, KIN, go + g * kout * HW, kout, HW);
  A v[KIN], gsum[KIN], gguide = A(0);
  int g = -1, o = kout;  // the current group and its output channel: at kout, the next group
  for_each_output<K>(s, rw, [&](const A* coefficients) {
    if (o == kout) {
      o = 0;
      ++g;
      gv.wait();
#pragma unroll
      for (int i = 0; i < KIN; ++i) {
        v[i] = px.valid ? to_acc<A>(gv.get(g, i, in + g * KIN * HW, KIN, go + g * kout * HW, HW)) : A(0);
        gsum[i] = A(0);
      }
    }
    const A gout = px.valid ? to_acc<A>(gv.get(g, KIN + o, in + g * KIN * HW, KIN, go + g * kout * HW, HW)) : A(0);
    A a[K], da[K];
    slice_row_taps<K, true>(rw.taps, coefficients, a, da);
#pragma unroll
    for (int i = 0; i < KIN; ++i) {
      gsum[i] += a[i] * gout;
      gguide += da[i] * (gout * v[i]);  // the slope times the coefficient's gradient
    }
    if (OFFSET) gguide += da[K - 1] * gout;
    if (++o == kout) {
      // The group's slot is read (its values used): copy group g + kPrefetch into it.
      const int next = g + kPrefetch;
      gv.issue(next, next < groups, in + next * KIN * HW, KIN, go + next * kout * HW, kout, HW);
      if (gin && px.valid) {
#pragma unroll
        for (int i = 0; i < KIN; ++i) gin[(g * KIN + i) * HW] = from_acc<T>(gsum[i]);
      }
    }
  });
  if (grad_guide && px.valid) grad_guide[px.b * HW + px.p] = from_acc<T>(gguide * A(s.GD));  // z's slope in the guide
}

// A pixel's ZC depth weights in shared memory, padded to whole 16-byte loads.
BS_HOST_DEVICE constexpr int padded_depth(int zc) { return (zc + 3) / 4 * 4; }
// How a round stores a pixel's tap weights. The sums over a pixel row are separable: its
// pixels share their y weights, so a row sums d * (x weight x depth weight) into 2 x ZC
// partial sums and multiplies them onto the 2 cell rows once, at the row's end. At up to
// 3 depth bins a pass a pixel carries the 2 x ZC products of its x and depth weights (one
// multiply-add a cell column, bin and channel), then its 2 y weights. At more: its 2 x
// weights, its 2 y weights, then its padded ZC depth weights (2 multiplies more a pixel
// and channel, but 1 + ZP / 4 16-byte loads a pixel instead of ZC / 2: HDRNet's few
// channels leave the loads little to hide behind).
BS_HOST_DEVICE constexpr bool weight_products(int zc) { return zc <= 3; }
BS_HOST_DEVICE constexpr int summed_weights(int zc) { return weight_products(zc) ? (2 * zc + 3) / 4 * 4 : 4; }
BS_HOST_DEVICE constexpr int y_weights_at(int zc) { return weight_products(zc) ? 2 * zc : 2; }
BS_HOST_DEVICE constexpr int staged_weights(int zc) {
  return weight_products(zc) ? (2 * zc + 2 + 3) / 4 * 4 : 4 + padded_depth(zc);
}

// Most pixels a round of the grid gradient stages: whole warps of them (see the gather).
constexpr int kMaxStagePixels = 128;

// Launch geometry of the grid gradient: channels per block (a chunk of Cg, one per
// thread of a part), thread groups ("parts") splitting a chunk's pixels, pixels staged
// per round, depth bins held in registers per pass (ZC), and the most output and input
// channels that any chunk reads.
struct GridGradLayout {
  int channels, parts, pixels, zc, stage_co, stage_ci;
  int threads() const { return channels * parts; }
  // A staged channel row's length: 16-byte aligned rows for the gather's 16-byte copies
  // (a row 4 floats longer than a multiple of 32 puts 8 rows of one column in 8 banks).
  BS_HOST_DEVICE int row_stride() const { return pixels + 4; }
  // One round's staging buffer (pixel offsets, tap weights, the channel rows and a row of
  // ones, the offset channels' "input"), a whole number of 16-byte units so that the
  // next buffer is aligned too.
  BS_HOST_DEVICE size_t stage_bytes(size_t acc) const {
    const size_t bytes = size_t(pixels) * sizeof(int64_t) +
                         (size_t(pixels) * staged_weights(zc) + size_t(stage_co + stage_ci + 1) * row_stride()) * acc;
    return (bytes + 15) / 16 * 16;
  }
  BS_HOST_DEVICE size_t reduce_bytes(size_t acc) const { return parts > 1 ? size_t(parts) * 2 * zc * channels * acc : 0; }
  // `buffers` staging buffers, then the parts' reduction space.
  BS_HOST_DEVICE size_t smem_bytes(size_t acc, int buffers) const { return buffers * stage_bytes(acc) + reduce_bytes(acc); }
};

// Output channels [co_lo, co_lo + n_co) and input channels [ci_lo, ci_lo + n_ci) that the
// grid channels [c_begin, c_begin + n) read.
struct ChunkChannels {
  int64_t co_lo, n_co, ci_lo, n_ci;
};
BS_HOST_DEVICE ChunkChannels chunk_channels(const SliceShape& s, int64_t c_begin, int64_t n) {
  const int64_t co_lo = c_begin / s.K, co_hi = (c_begin + n - 1) / s.K;
  const int64_t g_lo = co_lo / s.kout, g_hi = co_hi / s.kout;
  return {co_lo, co_hi - co_lo + 1, g_lo * s.kin, (g_hi - g_lo + 1) * s.kin};
}

int depth_chunk(int64_t GD) { return GD <= 1 ? 1 : GD <= 2 ? 2 : GD <= 3 ? 3 : GD <= 4 ? 4 : 8; }

// The most pixels whose lower tap on one axis is a single cell.
template <typename A>
int64_t widest_cell(int64_t size, int64_t cells) {
  int64_t widest = 0;
  for (int64_t c = 0, first = 0; c < cells; ++c) {
    const int64_t next = first_pixel_from_cell<A>(c + 1, size, cells);
    widest = std::max(widest, next - first);
    first = next;
  }
  return widest;
}

template <typename A>
GridGradLayout grid_grad_layout(const SliceShape& s) {
  const size_t acc = sizeof(A), budget = 48 * 1024;  // per staging buffer, and for the parts' reduction
  const int64_t chunks = (s.Cg + kThreads - 1) / kThreads;
  // A round holds pixels of one cell row: a buffer for more than the largest cell row has
  // (in whole warps) would go unused (4-pixel cells: 64; with LLT's 8-pixel cells the first
  // cell row, 12 x 12 pixels, keeps kMaxStagePixels).
  const int64_t cell_row = widest_cell<A>(s.H, s.GH) * widest_cell<A>(s.W, s.GW);
  const int pixels = static_cast<int>(std::min<int64_t>(kMaxStagePixels, std::max<int64_t>(32, (cell_row + 31) / 32 * 32)));
  GridGradLayout l{static_cast<int>((s.Cg + chunks - 1) / chunks), 1, pixels, depth_chunk(s.GD), 0, 0};
  for (int64_t c = 0; c < s.Cg; c += l.channels) {
    const ChunkChannels cc = chunk_channels(s, c, std::min<int64_t>(l.channels, s.Cg - c));
    l.stage_co = std::max(l.stage_co, static_cast<int>(cc.n_co));
    l.stage_ci = std::max(l.stage_ci, static_cast<int>(cc.n_ci));
  }
  while (l.pixels > 4 && l.stage_bytes(acc) > budget) l.pixels -= 4;
  // Few channels (HDRNet: 12): several thread groups split the pixels.
  // (Blocks end up with at least 128 threads: the gather needs whole warps.)
  while ((l.parts + 1) * l.channels <= kThreads) {
    GridGradLayout more = l;
    ++more.parts;
    if (more.stage_bytes(acc) > budget || more.reduce_bytes(acc) > budget) break;
    l = more;
  }
  return l;
}

// How the grid gradient's blocks split the cell rows: each block sweeps rows_per_seg cell
// rows of one cell column; nseg segments cover GH.
struct GridGradSplit {
  int64_t rows_per_seg, nseg;
};

// Segments enough for about kGridGradBlocks blocks in all (fewer, longer segments carry
// more of the sums in registers; more give the GPU enough blocks to fill it), of at most
// kMaxSegmentRows cell rows (a block keeps its rows' first pixel rows in shared memory).
constexpr int64_t kGridGradBlocks = 1024, kMaxSegmentRows = 256;

GridGradSplit grid_grad_split(const SliceShape& s, const GridGradLayout& l) {
  const int64_t chunks = (s.Cg + l.channels - 1) / l.channels;
  const int64_t columns = std::max<int64_t>(1, s.GW * s.B * chunks);
  const int64_t wanted = std::max(std::min<int64_t>(s.GH, (kGridGradBlocks + columns - 1) / columns),
                                  (s.GH + kMaxSegmentRows - 1) / kMaxSegmentRows);
  const int64_t rows = (s.GH + wanted - 1) / wanted;
  return {rows, (s.GH + rows - 1) / rows};
}

// A grid-gradient block's shared memory: its staging buffers and the parts' reduction
// (GridGradLayout::smem_bytes), then the first pixel row of each of its segment's cell
// rows and of the row after them (int64, at a 16-byte boundary).
BS_HOST_DEVICE size_t row_table_offset(const GridGradLayout& l, size_t acc, int buffers) {
  return (l.smem_bytes(acc, buffers) + 15) / 16 * 16;
}
size_t grid_grad_smem(const GridGradLayout& l, const GridGradSplit& sp, size_t acc, int buffers) {
  return row_table_offset(l, acc, buffers) + size_t(sp.rows_per_seg + 1) * sizeof(int64_t);
}

// Workspace layout (accumulator type, channel-last like the sums): the two x sides of
// every cell, part[side][B][GD][GH][GW][Cg], then the segments' carried last rows,
// spill[side][seg][B][GD][GW][Cg]. Side 0 holds what the pixels of the cell's own column
// add to it, side 1 what the column on its left adds; a segment's spill row is the first
// row of the next segment.
struct GridGradWorkspace {
  int64_t part_side, spill_side, spill_seg;  // element strides
  GridGradWorkspace(const SliceShape& s, const GridGradSplit& sp)
      : part_side(s.B * s.GD * s.GH * s.GW * s.Cg),
        spill_side(sp.nseg * s.B * s.GD * s.GW * s.Cg),
        spill_seg(s.B * s.GD * s.GW * s.Cg) {}
  int64_t elements() const { return 2 * part_side + 2 * spill_side; }
  BS_HOST_DEVICE int64_t part(const SliceShape& s, int side, int64_t b, int64_t z, int64_t gy,
                              int64_t gx) const {
    return side * part_side + (((b * s.GD + z) * s.GH + gy) * s.GW + gx) * s.Cg;
  }
  BS_HOST_DEVICE int64_t spill(const SliceShape& s, int side, int64_t seg, int64_t b, int64_t z,
                               int64_t gx) const {
    return 2 * part_side + side * spill_side + seg * spill_seg + ((b * s.GD + z) * s.GW + gx) * s.Cg;
  }
};

// One round of a grid-gradient block: pixels [base, base + min(P, n - base)) of the n
// whose lower taps are cell (gy, gx) (row-major from pixel row ya), for the depth bins from
// z_begin. `valid` is false past the block's last round.
struct GridRound {
  int64_t z_begin, gy, ya, n, base;
  bool valid;
};

// A block's rounds in the order it sums them: depth passes, cell rows, `pixels` pixels at
// a time (a row without pixels has none). row_start[gy - gy_begin]: cell row gy's first
// pixel row.
struct GridRounds {
  int64_t gy_begin, gy_end, GD, width;
  const int64_t* row_start;
  int zc, pixels;
  __device__ __forceinline__ GridRound first() const {
    GridRound r{0, gy_begin, 0, 0, 0, true};
    enter_row(r);
    settle(r);
    return r;
  }
  __device__ __forceinline__ void next(GridRound& r) const {
    r.base += pixels;
    settle(r);
  }
  __device__ __forceinline__ void enter_row(GridRound& r) const {
    r.ya = row_start[r.gy - gy_begin];
    r.n = (row_start[r.gy - gy_begin + 1] - r.ya) * width;
  }
  // From a row's end (or a row without pixels) on to the next round that has pixels.
  __device__ __forceinline__ void settle(GridRound& r) const {
    while (r.valid && r.base >= r.n) {
      r.base = 0;
      if (++r.gy == gy_end) {
        r.gy = gy_begin;
        r.z_begin += zc;
      }
      r.valid = r.z_begin < GD;
      if (r.valid) enter_row(r);
    }
  }
};

// A round's staging buffer in shared memory (GridGradLayout::stage_bytes).
template <typename A>
struct GridStage {
  int64_t* pix;  // [P] pixel offsets in the image
  A* w;          // [P][staged_weights(ZC)]: see staged_weights
  A* gout;       // [stage_co][row_stride]
  A* in;         // [stage_ci + 1][row_stride]: the input rows, then ones
};
template <typename A, int ZC>
__device__ __forceinline__ GridStage<A> grid_stage(unsigned char* smem, const GridGradLayout& l, int buffer) {
  const int P = l.pixels;
  GridStage<A> st;
  st.pix = reinterpret_cast<int64_t*>(smem + buffer * l.stage_bytes(sizeof(A)));
  st.w = reinterpret_cast<A*>(st.pix + P);
  st.gout = st.w + staged_weights(ZC) * P;
  st.in = st.gout + l.stage_co * l.row_stride();
  return st;
}

// n / d and n % d (n >= 0, d > 0), in 32 bits where both fit: a 64-bit division is a
// subroutine call of many instructions.
__device__ __forceinline__ void div_mod(int64_t n, int64_t d, int64_t& quotient, int64_t& remainder) {
  if (((n | d) >> 31) == 0) {
    const uint32_t q = static_cast<uint32_t>(n) / static_cast<uint32_t>(d);
    quotient = q;
    remainder = n - int64_t(q) * d;
  } else {
    quotient = n / d;
    remainder = n - quotient * d;
  }
}

// The round's pixel offsets and tap weights onto the cells (gy..gy+1, gx..gx+1) x the ZC
// depth bins from z_begin: one thread a pixel.
template <typename T, typename A, int ZC>
__device__ __forceinline__ void stage_weights(const SliceShape& s, const GridRound& r, int count, int64_t gx,
                                              int64_t xa, int64_t width, const T* __restrict__ guide_b,
                                              const GridStage<A>& st) {
  constexpr int ZP = padded_depth(ZC);
  for (int k = threadIdx.x; k < count; k += blockDim.x) {
    int64_t row, col;
    div_mod(r.base + k, width, row, col);
    const int64_t y = r.ya + row, x = xa + col;
    const Taps<A> ty = spatial_taps<A>(y, s.H, s.GH), tx = spatial_taps<A>(x, s.W, s.GW);
    const Taps<A> tz = depth_taps<A>(to_acc<A>(guide_b[y * s.W + x]), s.GD, s.llt);
    // Cell (sy, sx) is (gy + sy, gx + sx); taps clamped onto one cell add up.
    const A wy0 = ty.w0 + (ty.i1 == r.gy ? ty.w1 : A(0)), wy1 = ty.i1 == r.gy ? A(0) : ty.w1;
    const A wx0 = tx.w0 + (tx.i1 == gx ? tx.w1 : A(0)), wx1 = tx.i1 == gx ? A(0) : tx.w1;
    A wz[ZP];
#pragma unroll
    for (int j = 0; j < ZP; ++j)
      wz[j] = j < ZC ? (tz.i0 == r.z_begin + j ? tz.w0 : A(0)) + (tz.i1 == r.z_begin + j ? tz.w1 : A(0)) : A(0);
    A* w = st.w + staged_weights(ZC) * k;
    if constexpr (weight_products(ZC)) {
#pragma unroll
      for (int j = 0; j < ZC; ++j) {
        w[j] = wx0 * wz[j];
        w[ZC + j] = wx1 * wz[j];
      }
    } else {
      w[0] = wx0;
      w[1] = wx1;
#pragma unroll
      for (int j = 0; j < ZP; ++j) w[4 + j] = wz[j];
    }
    w[y_weights_at(ZC)] = wy0;
    w[y_weights_at(ZC) + 1] = wy1;
    st.pix[k] = y * s.W + x;
  }
}

// The gather of a round's values (after its pixel offsets are in): whole warp w stages the
// channel rows w, w + nwarps, ... (output gradients, then inputs) and lane l the pixels
// l, l + 32, ..., whose offsets it keeps in registers. ASYNC: asynchronous copies, landed
// by the caller's __pipeline_wait_prior before its barrier; else loads and stores,
// kStageBatch channels' loads in flight per lane. VECTOR (asynchronous copies only; see
// vector_gather): 16-byte copies of kVectorPixels<T> pixels each, half a warp a channel
// row, so a warp stages two rows at a time.
constexpr int kStageBatch = 4;
template <typename T>
constexpr int kVectorPixels = 16 / sizeof(T);

// Asynchronous copies of BYTES each from `rows` channel rows of src (HW apart) into dst
// (`stride` apart): this thread's rows are first, first + step, ...; in each, element
// off[j] (none where -1) to element d0 + j * dstep.
template <int BYTES, int SLOTS, typename T>
__device__ __forceinline__ void copy_rows(const T* __restrict__ src, T* dst, int rows, int first, int step,
                                          int64_t HW, int stride, const int64_t (&off)[SLOTS], int d0, int dstep) {
  src += first * HW;
  dst += first * stride + d0;
  for (int r = first; r < rows; r += step, src += step * HW, dst += step * stride) {
#pragma unroll
    for (int j = 0; j < SLOTS; ++j)
      if (off[j] >= 0) __pipeline_memcpy_async(dst + j * dstep, src + off[j], BYTES);
  }
}

template <bool ASYNC, typename T, typename A>
__device__ __forceinline__ void stage_values(const GridStage<A>& st, int count, int stride, int n_co, int n_stage,
                                             const T* __restrict__ gout_b, const T* __restrict__ in_b, int64_t HW,
                                             bool vector) {
  static_assert(!ASYNC || std::is_same_v<T, A>, "asynchronous copies cannot convert");
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32, nwarps = blockDim.x / 32;
  if (warp >= nwarps) return;  // a partial last warp
  if constexpr (ASYNC) {
    if (vector) {
      constexpr int VP = kVectorPixels<T>, kSlots = kMaxStagePixels / (16 * VP);
      const int h = lane % 16;
      int64_t off[kSlots];  // of the first pixel of the lane's runs h, h + 16, ...
#pragma unroll
      for (int j = 0; j < kSlots; ++j) off[j] = VP * (h + 16 * j) < count ? st.pix[VP * (h + 16 * j)] : -1;
      copy_rows<16>(gout_b, st.gout, n_co, 2 * warp + lane / 16, 2 * nwarps, HW, stride, off, VP * h, 16 * VP);
      copy_rows<16>(in_b, st.in, n_stage - n_co, 2 * warp + lane / 16, 2 * nwarps, HW, stride, off, VP * h, 16 * VP);
      return;
    }
  }
  constexpr int kSlots = kMaxStagePixels / 32;
  int64_t off[kSlots];
#pragma unroll
  for (int j = 0; j < kSlots; ++j) off[j] = lane + 32 * j < count ? st.pix[lane + 32 * j] : -1;
  if constexpr (ASYNC) {
    copy_rows<sizeof(T)>(gout_b, st.gout, n_co, warp, nwarps, HW, stride, off, lane, 32);
    copy_rows<sizeof(T)>(in_b, st.in, n_stage - n_co, warp, nwarps, HW, stride, off, lane, 32);
  } else {
    auto source = [&](int ch) { return ch < n_co ? gout_b + ch * HW : in_b + (ch - n_co) * HW; };
    auto dest = [&](int ch) { return ch < n_co ? st.gout + ch * stride : st.in + (ch - n_co) * stride; };
    for (int ch0 = warp; ch0 < n_stage; ch0 += kStageBatch * nwarps) {
      T v[kStageBatch][kSlots];
#pragma unroll
      for (int u = 0; u < kStageBatch; ++u) {
        const int ch = ch0 + u * nwarps;
        if (ch >= n_stage) continue;
        const T* src = source(ch);
#pragma unroll
        for (int j = 0; j < kSlots; ++j)
          if (off[j] >= 0) v[u][j] = src[off[j]];
      }
#pragma unroll
      for (int u = 0; u < kStageBatch; ++u) {
        const int ch = ch0 + u * nwarps;
        if (ch >= n_stage) continue;
        A* dst = dest(ch);
#pragma unroll
        for (int j = 0; j < kSlots; ++j)
          if (off[j] >= 0) dst[lane + 32 * j] = to_acc<A>(v[u][j]);
      }
    }
  }
}

// One block: cell column gx = blockIdx.x, the cell rows of segment blockIdx.y, and
// blockIdx.z over (image, channel chunk). Row by row it takes the pixels whose lower taps
// are (gy, gx); each thread sums its channel's contributions to the cells (gy..gy+1,
// gx..gx+1) x ZC depth bins in registers, in pixel order (a pixel row's products with the
// x and depth weights, times the row's y weights at its end). Row gy is then complete
// (its other contributions came from row gy-1's pixels, carried in registers): it is
// written once, no read-modify-write and no atomics, into side 0 (cell gx) and side 1
// (cell gx+1) of the workspace; the carry past the segment's last row goes to its spill
// row. The pixels come in rounds of up to P staged in shared memory (whole pixel rows
// where they fit). ASYNC (LaunchOptions::grid_prefetch):
// two staging buffers, round r + 1's values copied asynchronously while round r is summed;
// else one buffer, loaded when its round begins. The sums' order is the same either way.
//
// MIN_BLOCKS: resident blocks per SM that the register allocation must allow (2: no
// spills; 3: spilled registers for 50% more warps. With the warp-per-channel gather, 2
// measured faster on the H100: 1.77 against 2.00 ms at llt-camera).
template <typename T, typename A, int ZC, int MIN_BLOCKS, bool ASYNC>
__global__ void __launch_bounds__(kThreads, MIN_BLOCKS)
    backward_grid_kernel(const SliceShape s, const GridGradLayout l, const GridGradSplit sp,
                         const GridGradWorkspace ws, const T* __restrict__ guide,
                         const T* __restrict__ input, const T* __restrict__ grad_out,
                         A* __restrict__ work) {
  const int64_t gx = blockIdx.x, seg = blockIdx.y;
  const int64_t gy_begin = seg * sp.rows_per_seg, gy_end = min(s.GH, gy_begin + sp.rows_per_seg);
  const int64_t chunks = (s.Cg + l.channels - 1) / l.channels;
  const int64_t b = blockIdx.z / chunks, c_begin = (blockIdx.z - b * chunks) * l.channels;
  const int n_ch = static_cast<int>(min(static_cast<int64_t>(l.channels), s.Cg - c_begin));
  const ChunkChannels cc = chunk_channels(s, c_begin, n_ch);

  extern __shared__ __align__(16) unsigned char smem_raw[];
  constexpr int kBuffers = ASYNC ? 2 : 1;
  const int stride = l.row_stride(), CC = l.channels;
  A* s_red = reinterpret_cast<A*>(smem_raw + kBuffers * l.stage_bytes(sizeof(A)));  // [part][side][bin][CC]

  const int part = threadIdx.x / CC, cl = threadIdx.x - part * CC;
  const bool active = cl < n_ch;
  const int64_t c = c_begin + cl;
  const int64_t co = c / s.K, i = c - co * s.K;
  const bool is_input = i < s.kin;
  const int row_out = static_cast<int>(co - cc.co_lo);
  const int row_in = is_input ? static_cast<int>((co / s.kout) * s.kin + i - cc.ci_lo) : l.stage_ci;  // ones

  const int64_t xa = first_pixel_from_cell<A>(gx, s.W, s.GW), xb = first_pixel_from_cell<A>(gx + 1, s.W, s.GW);
  const int64_t width = xb - xa;
  // Pixels a round: whole pixel rows of the cell where one fits in the staging buffer (the
  // row sums then end with the rounds), else the buffer's size.
  const int P = width > 0 && width <= l.pixels ? l.pixels / static_cast<int>(width) * static_cast<int>(width) : l.pixels;
  const int64_t HW = s.H * s.W;
  const T* guide_b = guide + b * HW;
  const T* gout_b = grad_out + (b * s.Cout + cc.co_lo) * HW;
  const T* in_b = input + (b * s.Cin + cc.ci_lo) * HW;
  const int n_stage = static_cast<int>(cc.n_co + cc.n_ci), n_co = static_cast<int>(cc.n_co);
  // 16-byte copies where every run of kVectorPixels<T> staged pixels is one aligned run in
  // memory: the rounds then hold whole runs (P, the cell's width and W multiples of one).
  constexpr int VP = kVectorPixels<T>;
  const bool vector_gather = ASYNC && (reinterpret_cast<uintptr_t>(grad_out) | reinterpret_cast<uintptr_t>(input)) % 16 == 0 &&
                             P % VP == 0 && s.W % VP == 0 && xa % VP == 0 && width % VP == 0;

  // Staging runs kBuffers - 1 rounds ahead of the sums: `ahead` is the next round to
  // stage, into buffer `staged` % kBuffers (free: the round last in it is summed).
  int64_t* row_start = reinterpret_cast<int64_t*>(smem_raw + row_table_offset(l, sizeof(A), kBuffers));
  for (int64_t r = threadIdx.x; r <= gy_end - gy_begin; r += blockDim.x)
    row_start[r] = first_pixel_from_cell<A>(gy_begin + r, s.H, s.GH);
  __syncthreads();
  const GridRounds rounds{gy_begin, gy_end, s.GD, width, row_start, ZC, P};
  GridRound ahead = rounds.first();
  int staged = 0;
  auto stage_next = [&]() {
    const GridStage<A> st = grid_stage<A, ZC>(smem_raw, l, staged % kBuffers);
    const int count = ahead.valid ? static_cast<int>(min(static_cast<int64_t>(P), ahead.n - ahead.base)) : 0;
    stage_weights<T, A, ZC>(s, ahead, count, gx, xa, width, guide_b, st);
    __syncthreads();  // the offsets in (and, ASYNC, the copies of the round before landed)
    stage_values<ASYNC>(st, count, stride, n_co, n_stage, gout_b, in_b, HW, vector_gather);
    if constexpr (ASYNC) {
      __pipeline_commit();
    } else {
      __syncthreads();
    }
    if (ahead.valid) rounds.next(ahead);
    ++staged;
  };
  for (int buffer = 0; buffer < kBuffers; ++buffer) {  // (before the first round's barrier)
    A* ones = grid_stage<A, ZC>(smem_raw, l, buffer).in + l.stage_ci * stride;
    for (int k = threadIdx.x; k < stride; k += blockDim.x) ones[k] = A(1);
  }
  if constexpr (ASYNC) stage_next();
  int summed = 0;  // rounds summed so far

  for (int64_t z_begin = 0; z_begin < s.GD; z_begin += ZC) {
    // sums[row][side][bin]: row 0 is the current cell row gy, row 1 the next (gy + 1).
    A sums[2][2][ZC];
#pragma unroll
    for (int r = 0; r < 2; ++r)
#pragma unroll
      for (int side = 0; side < 2; ++side)
#pragma unroll
        for (int j = 0; j < ZC; ++j) sums[r][side][j] = A(0);

    // Stores row 0 of the sums and moves row 1 into row 0. Side `side`, bin j of channel
    // c_begin goes to element base + side * side_step + j * bin_step, where cell gx + side
    // and bin z_begin + j are in the grid. With several parts, their fixed-order sum.
    auto flush = [&](int64_t base, int64_t side_step, int64_t bin_step) {
      auto dest = [&](int side, int j) -> int64_t {
        return gx + side < s.GW && z_begin + j < s.GD ? base + side * side_step + j * bin_step : -1;
      };
      if (l.parts == 1) {
        if (active) {
#pragma unroll
          for (int side = 0; side < 2; ++side) {
#pragma unroll
            for (int j = 0; j < ZC; ++j) {
              const int64_t d = dest(side, j);
              if (d >= 0) work[d + cl] = sums[0][side][j];
            }
          }
        }
      } else {
        __syncthreads();  // the previous flush's reads of s_red done
        if (active) {
#pragma unroll
          for (int side = 0; side < 2; ++side)
#pragma unroll
            for (int j = 0; j < ZC; ++j) s_red[((part * 2 + side) * ZC + j) * CC + cl] = sums[0][side][j];
        }
        __syncthreads();
        for (int k = threadIdx.x; k < 2 * ZC * n_ch; k += blockDim.x) {
          const int side = k / (ZC * n_ch), rest = k - side * ZC * n_ch;
          const int j = rest / n_ch, ch = rest - j * n_ch;
          const int64_t d = dest(side, j);
          if (d < 0) continue;
          A sum = A(0);
          for (int pt = 0; pt < l.parts; ++pt) sum += s_red[((pt * 2 + side) * ZC + j) * CC + ch];
          work[d + ch] = sum;
        }
      }
#pragma unroll
      for (int side = 0; side < 2; ++side)
#pragma unroll
        for (int j = 0; j < ZC; ++j) {
          sums[0][side][j] = sums[1][side][j];
          sums[1][side][j] = A(0);
        }
    };

    for (int64_t gy = gy_begin; gy < gy_end; ++gy) {
      const int64_t n = (row_start[gy - gy_begin + 1] - row_start[gy - gy_begin]) * width;
      int64_t col = 0;  // the column (from xa) of the round's first pixel
      for (int64_t base = 0; base < n; base += P) {
        const int count = static_cast<int>(min(static_cast<int64_t>(P), n - base));
        if constexpr (ASYNC) __pipeline_wait_prior(0);  // this round's copies (this thread's)
        stage_next();  // ASYNC: the next round; else this one
        const GridStage<A> st = grid_stage<A, ZC>(smem_raw, l, summed % kBuffers);
        const A* gorow = st.gout + row_out * stride;
        const A* inrow = st.in + row_in * stride;
        constexpr int ZP = padded_depth(ZC), SW = staged_weights(ZC), SUMMED = summed_weights(ZC);
        // The round's pixels [k0, k0 + len) of one pixel row at a time.
        for (int k0 = 0, len; k0 < count; k0 += len) {
          len = static_cast<int>(min(static_cast<int64_t>(count - k0), width - col));
          col = col + len == width ? 0 : col + len;
          if (!active) continue;
          A xz[2][ZC];  // the pixel row's sums by cell column and bin
#pragma unroll
          for (int sx = 0; sx < 2; ++sx)
#pragma unroll
            for (int j = 0; j < ZC; ++j) xz[sx][j] = A(0);
          // (one part: a step known at compile time, so the unrolled loads take fixed offsets)
          auto sum_row = [&](auto one_part) {
            const int step = one_part ? 1 : l.parts;
#pragma unroll 4
            for (int k = k0 + part; k < k0 + len; k += step) {
              const A d = gorow[k] * inrow[k];
              // Broadcast loads: one pixel for the whole part.
              if constexpr (weight_products(ZC)) {
                A w[SUMMED];
                load_run<SUMMED, true>(st.w + SW * k, w);
#pragma unroll
                for (int sx = 0; sx < 2; ++sx)
#pragma unroll
                  for (int j = 0; j < ZC; ++j) xz[sx][j] += d * w[sx * ZC + j];
              } else {
                A wx[4], wz[ZP];
                load_run<4, true>(st.w + SW * k, wx);
                load_run<ZP, true>(st.w + SW * k + 4, wz);
#pragma unroll
                for (int sx = 0; sx < 2; ++sx) {
                  const A dx = d * wx[sx];
#pragma unroll
                  for (int j = 0; j < ZC; ++j) xz[sx][j] += dx * wz[j];
                }
              }
            }
          };
          if (l.parts == 1) {
            sum_row(std::true_type{});
          } else {
            sum_row(std::false_type{});
          }
          // The row's sums are finite where its pixels' values and weights are: then the
          // merged weights of taps clamped onto one cell, and the zero weights of cells that
          // a pixel does not tap, change nothing but rounding. Where a sum is not finite,
          // the row's pixels add their eight taps one by one instead, each tap only to the
          // cell it indexes, also with weight zero (0 * Inf and 0 * NaN are NaN there and
          // nowhere else, as on the reference: docs/semantics.md, "Non-finite values").
          bool finite = true;
#pragma unroll
          for (int sx = 0; sx < 2; ++sx)
#pragma unroll
            for (int j = 0; j < ZC; ++j) finite &= isfinite(xz[sx][j]);
          if (finite) {
            A wy[2];
            load_channels<2, true>(st.w + SW * k0 + y_weights_at(ZC), wy);
#pragma unroll
            for (int sy = 0; sy < 2; ++sy)
#pragma unroll
              for (int sx = 0; sx < 2; ++sx)
#pragma unroll
                for (int j = 0; j < ZC; ++j) sums[sy][sx][j] += wy[sy] * xz[sx][j];
          } else {
            for (int k = k0 + part; k < k0 + len; k += l.parts) {
              const A d = gorow[k] * inrow[k];
              int64_t y, x;
              div_mod(st.pix[k], s.W, y, x);
              const Taps<A> ty = spatial_taps<A>(y, s.H, s.GH), tx = spatial_taps<A>(x, s.W, s.GW);
              const Taps<A> tz = depth_taps<A>(to_acc<A>(guide_b[st.pix[k]]), s.GD, s.llt);
#pragma unroll 1
              for (int tap = 0; tap < 8; ++tap) {  // bit 0: x's upper tap, bit 1: y's, bit 2: depth's
                const bool ux = tap & 1, uy = tap & 2, uz = tap & 4;
                const A term = ((d * (uz ? tz.w1 : tz.w0)) * (uy ? ty.w1 : ty.w0)) * (ux ? tx.w1 : tx.w0);
                const int64_t sy = (uy ? ty.i1 : ty.i0) - gy, sx = (ux ? tx.i1 : tx.i0) - gx;
                const int64_t j = (uz ? tz.i1 : tz.i0) - z_begin;
#pragma unroll
                for (int cy = 0; cy < 2; ++cy)
#pragma unroll
                  for (int cx = 0; cx < 2; ++cx)
#pragma unroll
                    for (int cz = 0; cz < ZC; ++cz)
                      if (sy == cy && sx == cx && j == cz) sums[cy][cx][cz] += term;
              }
            }
          }
        }
        ++summed;
        __syncthreads();  // the round's buffer free for the round after next
      }
      flush(ws.part(s, 0, b, z_begin, gy, gx) + c_begin, ws.part_side + s.Cg, s.GH * s.GW * s.Cg);
    }
    // The carry into the next segment's first row (zero past the grid's last row: taps
    // there clamp onto the last row).
    if (gy_end < s.GH)
      flush(ws.spill(s, 0, seg, b, z_begin, gx) + c_begin, ws.spill_side + s.Cg, s.GW * s.Cg);
  }
}

// grad_grid (B, Cg, GD, GH, GW) in T from the workspace: each cell's sides and, on a
// segment's first row, the previous segment's spill, summed in that fixed order; a
// 32x32 tile transposes channel-last into the grid's layout (both sides coalesced).
template <typename T, typename A>
__global__ void __launch_bounds__(kTileX * kTileY)
    grid_grad_finish_kernel(const SliceShape s, const GridGradSplit sp, const GridGradWorkspace ws,
                            const A* __restrict__ work, T* __restrict__ grad_grid) {
  __shared__ A tile[kTileX][kTileX + 1];
  const int64_t cells = s.GD * s.GH * s.GW, b = blockIdx.z;
  const int64_t cell0 = static_cast<int64_t>(blockIdx.x) * kTileX, c0 = static_cast<int64_t>(blockIdx.y) * kTileX;
  const int64_t c = c0 + threadIdx.x;
  for (int r = threadIdx.y; r < kTileX; r += kTileY) {
    const int64_t cell = cell0 + r;
    if (cell >= cells || c >= s.Cg) continue;
    const int64_t gx = cell % s.GW, zy = cell / s.GW, gy = zy % s.GH, z = zy / s.GH;
    A v = work[ws.part(s, 0, b, z, gy, gx) + c];
    if (gx > 0) v += work[ws.part(s, 1, b, z, gy, gx) + c];
    if (gy > 0 && gy % sp.rows_per_seg == 0) {
      const int64_t seg = gy / sp.rows_per_seg - 1;
      v += work[ws.spill(s, 0, seg, b, z, gx) + c];
      if (gx > 0) v += work[ws.spill(s, 1, seg, b, z, gx) + c];
    }
    tile[r][threadIdx.x] = v;
  }
  __syncthreads();
  const int64_t cell = cell0 + threadIdx.x;
  for (int r = threadIdx.y; r < kTileX; r += kTileY) {
    const int64_t cw = c0 + r;
    if (cell < cells && cw < s.Cg) grad_grid[(b * s.Cg + cw) * cells + cell] = from_acc<T>(tile[threadIdx.x][r]);
  }
}

// out (B, C, R) = in (B, R, C) transposed per image, through a 32x32 tile (both sides
// coalesced): the grid's channel-last copy (R = Cg, C = cells).
template <typename T>
__global__ void __launch_bounds__(kTileX * kTileY)
    transpose_kernel(const T* __restrict__ in, T* __restrict__ out, const int64_t R, const int64_t C) {
  __shared__ T tile[kTileX][kTileX + 1];
  const int64_t b = blockIdx.z, r0 = static_cast<int64_t>(blockIdx.y) * kTileX;
  const int64_t c0 = static_cast<int64_t>(blockIdx.x) * kTileX;
  in += b * R * C;
  out += b * R * C;
  for (int k = threadIdx.y; k < kTileX; k += kTileY)
    if (r0 + k < R && c0 + threadIdx.x < C) tile[k][threadIdx.x] = in[(r0 + k) * C + c0 + threadIdx.x];
  __syncthreads();
  for (int k = threadIdx.y; k < kTileX; k += kTileY)
    if (c0 + k < C && r0 + threadIdx.x < R) out[(c0 + k) * R + r0 + threadIdx.x] = tile[threadIdx.x][k];
}

template <typename T, typename A, int ZC>
cudaError_t launch_backward_grid(const SliceShape& s, const GridGradLayout& l, const GridGradSplit& sp,
                                 const T* guide, const T* input, const T* grad_out, A* work,
                                 T* grad_grid, cudaStream_t stream, const LaunchOptions& opt) {
  // The register budget (2 or 3 resident blocks per SM), and the asynchronous copies of
  // each round's values while the previous one is summed (float and double; half and
  // bfloat16 convert on the way and load them when the round begins).
  const bool two = opt.grid_blocks_per_sm != 3;
  auto kernel = two ? backward_grid_kernel<T, A, ZC, 2, false> : backward_grid_kernel<T, A, ZC, 3, false>;
  bool async = false;
  if constexpr (std::is_same_v<T, A>) {
    if ((async = opt.grid_prefetch))
      kernel = two ? backward_grid_kernel<T, A, ZC, 2, true> : backward_grid_kernel<T, A, ZC, 3, true>;
  }
  const size_t smem = grid_grad_smem(l, sp, sizeof(A), async ? 2 : 1);
  cudaError_t e;
  if (smem > 48 * 1024) {  // two staging buffers, or extreme channel counts
    e = cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(smem));
    if (e != cudaSuccess) return e;
  }
  const GridGradWorkspace ws(s, sp);
  const int64_t chunks = (s.Cg + l.channels - 1) / l.channels;
  const dim3 blocks(static_cast<unsigned int>(s.GW), static_cast<unsigned int>(sp.nseg),
                    static_cast<unsigned int>(s.B * chunks));
  kernel<<<blocks, l.threads(), smem, stream>>>(s, l, sp, ws, guide, input, grad_out, work);
  if ((e = cudaGetLastError()) != cudaSuccess) return e;
  const int64_t cells = s.GD * s.GH * s.GW;
  const dim3 tiles(static_cast<unsigned int>((cells + kTileX - 1) / kTileX),
                   static_cast<unsigned int>((s.Cg + kTileX - 1) / kTileX), static_cast<unsigned int>(s.B));
  grid_grad_finish_kernel<T, A><<<tiles, dim3(kTileX, kTileY), 0, stream>>>(s, sp, ws, work, grad_grid);
  return cudaGetLastError();
}

// The group shapes with compile-time kernels, those of LLT (64 channels in 32, 16 or 8
// groups) and of HDRNet: make(kin, offset) (std::integral_constant and std::bool_constant)
// gives the kernel for one; any other shape keeps the generic kernel. The fixed kernels'
// vector loads need an aligned grid (a caller's channel-last view at an odd offset is not).
template <typename Kernel, typename Make>
Kernel fixed_group_kernel(const SliceShape& s, Kernel generic, Make make) {
  using std::bool_constant, std::integral_constant;
  if (!s.has_offset && s.kin == 2) return make(integral_constant<int, 2>{}, bool_constant<false>{});
  if (!s.has_offset && s.kin == 4) return make(integral_constant<int, 4>{}, bool_constant<false>{});
  if (!s.has_offset && s.kin == 8) return make(integral_constant<int, 8>{}, bool_constant<false>{});
  if (s.has_offset && s.kin == 3) return make(integral_constant<int, 3>{}, bool_constant<true>{});
  return generic;
}

bool has_fixed_kernel(const SliceShape& s) {
  return fixed_group_kernel(s, false, [](auto, auto) { return true; });
}

// Whether the pixel kernels blend rows for this shape (LaunchOptions::row_blend: 0 never,
// 1 rows and prefetch where the dtype allows 4- or 8-byte asynchronous copies, 2 rows
// without prefetching), whether they prefetch, and the shared memory they then take
// (per_group: values prefetched a group).
struct RowPlan {
  bool enabled, prefetch;
  size_t smem;
};
template <typename A>
RowPlan row_plan(const SliceShape& s, const Staging& st, const void* grid_cl, size_t elem, int64_t per_group,
                 const LaunchOptions& opt) {
  const int mode = opt.row_blend;
  // (32-bit offsets into an image's grid: row_warp)
  const bool fits = s.GD * s.GH * s.GW * s.Cg < (int64_t(1) << 31);
  RowPlan r{mode != 0 && aligned16(grid_cl) && has_fixed_kernel(s) && s.GD * st.nx <= kRowMaxCells && fits,
            mode == 1 && (elem == 4 || elem == 8), 0};
  // (float at LLT's shapes: 35 KB forward, 51 KB backward; where prefetching does not
  // fit, rows are blended without it)
  const size_t budget = stage_budget(opt) + 48 * 1024, rows = row_buffer_bytes(s, st, sizeof(A));
  const size_t prefetch = prefetch_bytes(static_cast<int>(per_group), elem);
  r.prefetch = r.prefetch && rows + prefetch <= budget;
  r.smem = rows + (r.prefetch ? prefetch : 0);
  r.enabled = r.enabled && r.smem <= budget;
  return r;
}

}  // namespace

template <typename T>
cudaError_t forward(const SliceShape& s, const T* grid_cl, const T* guide, const T* input, T* out,
                    cudaStream_t stream, const LaunchOptions& opt) {
  if (s.B * s.H * s.W == 0) return cudaSuccess;
  using A = acc_t<T>;
  const dim3 threads(kTileX, kTileY);
  const Staging st = staging_for<A>(s, sizeof(T), opt);
  const RowPlan rows = row_plan<A>(s, st, grid_cl, sizeof(T), s.kin, opt);
  const size_t smem = rows.enabled ? rows.smem : st.bytes(s, sizeof(T));
  const bool vec4 = sizeof(T) == 4 && sizeof(A) == 4 && s.Cg % 4 == 0 && aligned16(grid_cl);
  auto kernel = vec4 ? (st.enabled ? forward_kernel<T, A, 4, true> : forward_kernel<T, A, 4, false>)
                     : (st.enabled ? forward_kernel<T, A, 1, true> : forward_kernel<T, A, 1, false>);
  if (aligned16(grid_cl))
    kernel = fixed_group_kernel(s, kernel, [&](auto kin, auto offset) {
      if (rows.enabled)
        return rows.prefetch ? forward_rows_kernel<T, A, kin.value, offset.value, true>
                             : forward_rows_kernel<T, A, kin.value, offset.value, false>;
      return st.enabled ? forward_fixed_kernel<T, A, kin.value, offset.value, true>
                        : forward_fixed_kernel<T, A, kin.value, offset.value, false>;
    });
  if (smem > 48 * 1024) {
    const cudaError_t e = cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                               static_cast<int>(smem));
    if (e != cudaSuccess) return e;
  }
  kernel<<<pixel_blocks(s), threads, smem, stream>>>(s, grid_cl, guide, input, out);
  return cudaGetLastError();
}

template <typename T>
cudaError_t backward_pixels(const SliceShape& s, const T* grid_cl, const T* guide, const T* input,
                            const T* grad_out, T* grad_input, T* grad_guide, cudaStream_t stream,
                            const LaunchOptions& opt) {
  if (s.B * s.H * s.W == 0 || (!grad_input && !grad_guide)) return cudaSuccess;
  using A = acc_t<T>;
  const Staging st = staging_for<A>(s, sizeof(T), opt);
  const RowPlan rows = row_plan<A>(s, st, grid_cl, sizeof(T), s.kin + s.kout, opt);
  const size_t smem = rows.enabled ? rows.smem : st.bytes(s, sizeof(T));
  auto kernel = st.enabled ? backward_pixels_kernel<T, A, true> : backward_pixels_kernel<T, A, false>;
  if (aligned16(grid_cl))
    kernel = fixed_group_kernel(s, kernel, [&](auto kin, auto offset) {
      if (rows.enabled)
        return rows.prefetch ? backward_pixels_rows_kernel<T, A, kin.value, offset.value, true>
                             : backward_pixels_rows_kernel<T, A, kin.value, offset.value, false>;
      return st.enabled ? backward_pixels_fixed_kernel<T, A, kin.value, offset.value, true>
                        : backward_pixels_fixed_kernel<T, A, kin.value, offset.value, false>;
    });
  if (smem > 48 * 1024) {
    const cudaError_t e = cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                               static_cast<int>(smem));
    if (e != cudaSuccess) return e;
  }
  kernel<<<pixel_blocks(s), dim3(kTileX, kTileY), smem, stream>>>(s, grid_cl, guide, input, grad_out,
                                                                 grad_input, grad_guide);
  return cudaGetLastError();
}

template <typename T>
cudaError_t channel_last_grid(const SliceShape& s, const T* grid, T* grid_cl, cudaStream_t stream) {
  const int64_t cells = s.GD * s.GH * s.GW;
  if (s.B * s.Cg * cells == 0) return cudaSuccess;
  const dim3 tiles(static_cast<unsigned int>((cells + kTileX - 1) / kTileX),
                   static_cast<unsigned int>((s.Cg + kTileX - 1) / kTileX), static_cast<unsigned int>(s.B));
  transpose_kernel<T><<<tiles, dim3(kTileX, kTileY), 0, stream>>>(grid, grid_cl, s.Cg, cells);
  return cudaGetLastError();
}

template <typename A>
int64_t backward_grid_workspace(const SliceShape& s) {
  if (s.B * s.Cg * s.GD * s.GH * s.GW == 0) return 0;
  const GridGradLayout l = grid_grad_layout<A>(s);
  return GridGradWorkspace(s, grid_grad_split(s, l)).elements();
}
template int64_t backward_grid_workspace<float>(const SliceShape&);
template int64_t backward_grid_workspace<double>(const SliceShape&);

template <typename T, typename A>
cudaError_t backward_grid(const SliceShape& s, const T* guide, const T* input, const T* grad_out,
                          A* work, T* grad_grid, cudaStream_t stream, const LaunchOptions& opt) {
  if (s.B * s.Cg * s.GD * s.GH * s.GW == 0) return cudaSuccess;
  const GridGradLayout l = grid_grad_layout<A>(s);
  const GridGradSplit sp = grid_grad_split(s, l);
  switch (l.zc) {
    case 1: return launch_backward_grid<T, A, 1>(s, l, sp, guide, input, grad_out, work, grad_grid, stream, opt);
    case 2: return launch_backward_grid<T, A, 2>(s, l, sp, guide, input, grad_out, work, grad_grid, stream, opt);
    case 3: return launch_backward_grid<T, A, 3>(s, l, sp, guide, input, grad_out, work, grad_grid, stream, opt);
    case 4: return launch_backward_grid<T, A, 4>(s, l, sp, guide, input, grad_out, work, grad_grid, stream, opt);
    default: return launch_backward_grid<T, A, 8>(s, l, sp, guide, input, grad_out, work, grad_grid, stream, opt);
  }
}

#define BS_INSTANTIATE(T)                                                                     \
  template cudaError_t channel_last_grid<T>(const SliceShape&, const T*, T*, cudaStream_t);    \
  template cudaError_t forward<T>(const SliceShape&, const T*, const T*, const T*, T*,          \
                                  cudaStream_t, const LaunchOptions&);                        \
  template cudaError_t backward_pixels<T>(const SliceShape&, const T*, const T*, const T*,      \
                                          const T*, T*, T*, cudaStream_t, const LaunchOptions&); \
  template cudaError_t backward_grid<T, acc_t<T>>(const SliceShape&, const T*, const T*,        \
                                                  const T*, acc_t<T>*, T*, cudaStream_t,      \
                                                  const LaunchOptions&);
BS_INSTANTIATE(float)
BS_INSTANTIATE(double)
BS_INSTANTIATE(__half)
BS_INSTANTIATE(__nv_bfloat16)
#undef BS_INSTANTIATE

}  // namespace cuda
}  // namespace bilateral_slice
