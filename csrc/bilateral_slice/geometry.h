// Sampling geometry of bilateral_slice_apply, shared by the CPU and CUDA kernels.
// Torch-free on purpose: the CUDA kernels include it and must compile with plain nvcc.
// The formulas are the contract in docs/semantics.md; keep the two in step.
#pragma once

#include <cmath>
#include <cstdint>

#if defined(__CUDACC__)
#define BS_HOST_DEVICE __host__ __device__ __forceinline__
#else
#define BS_HOST_DEVICE inline
#endif

namespace bilateral_slice {

// Every size the kernels need, derived once from the tensors by the launcher.
struct SliceShape {
  int64_t B, Cg, GD, GH, GW;  // grid (B, Cg, GD, GH, GW)
  int64_t H, W;               // guide (B, H, W), input (B, Cin, H, W)
  int64_t Cin, Cout;          // output (B, Cout, H, W)
  int64_t groups, kin, kout;  // Cin = groups*kin, Cout = groups*kout
  int64_t K;                  // coefficients per output channel: kin (+1 offset)
  bool has_offset;
  bool llt;                   // depth mode: false = "hdrnet", true = "llt"
};

BS_HOST_DEVICE int64_t clamp_index(int64_t i, int64_t n) {
  return i < 0 ? 0 : (i >= n ? n - 1 : i);
}

// Two linear-interpolation taps on one axis; weights w0 at i0, w1 at i1.
// dw0/dw1 are the weights' slopes in the depth position z (depth axis only: -1 and 1, or
// 0 for llt's taps outside the bins), not in the guide: the kernels multiply a pixel's
// guide gradient by z's slope GD once, at its end, as the reference's autograd does, so
// that no partial sum is GD times larger than the reference's (docs/semantics.md).
template <typename A>
struct Taps {
  int64_t i0, i1;
  A w0, w1;
  A dw0, dw1;
};

// x (or y) axis: u = (x + 0.5) * cells / size - 0.5, taps clamped to the grid.
template <typename A>
BS_HOST_DEVICE Taps<A> spatial_taps(int64_t x, int64_t size, int64_t cells) {
  const A u = (A(x) + A(0.5)) * A(cells) / A(size) - A(0.5);
  const A f = floor(u);
  const A t = u - f;
  const int64_t k = static_cast<int64_t>(f);
  Taps<A> r;
  r.i0 = clamp_index(k, cells);
  r.i1 = clamp_index(k + 1, cells);
  r.w0 = A(1) - t;
  r.w1 = t;
  r.dw0 = A(0);
  r.dw1 = A(0);
  return r;
}

// Depth axis from the guide value.
//  hdrnet: z = guide*GD - 0.5, taps clamped (equal to grid_sample with border padding);
//          where both taps clamp to one bin the two slope terms cancel exactly.
//  llt:    z = guide*GD, bins at 0..GD-1, a tap outside the grid contributes zero.
// A NaN guide gives NaN weights, so NaN propagates instead of reading a bogus bin.
template <typename A>
BS_HOST_DEVICE Taps<A> depth_taps(A guide, int64_t GD, bool llt) {
  Taps<A> r;
  const A gd = A(GD);
  A z = llt ? guide * gd : guide * gd - A(0.5);
  if (!(z == z)) {
    r.i0 = r.i1 = 0;
    r.w0 = r.w1 = r.dw0 = r.dw1 = z;
    return r;
  }
  if (llt) {
    // Outside [-1, GD] no tap is inside the grid: value and derivative are zero.
    if (z <= A(-1) || z >= gd) {
      r.i0 = r.i1 = 0;
      r.w0 = r.w1 = r.dw0 = r.dw1 = A(0);
      return r;
    }
    const A f = floor(z);
    const A t = z - f;
    const int64_t k = static_cast<int64_t>(f);
    const bool in0 = k >= 0, in1 = k + 1 < GD;
    r.i0 = in0 ? k : 0;
    r.i1 = in1 ? k + 1 : 0;
    r.w0 = in0 ? A(1) - t : A(0);
    r.w1 = in1 ? t : A(0);
    r.dw0 = in0 ? A(-1) : A(0);
    r.dw1 = in1 ? A(1) : A(0);
    return r;
  }
  // hdrnet: clamping z into [-1, GD] changes neither taps nor weights' effect.
  z = z < A(-1) ? A(-1) : (z > gd ? gd : z);
  const A f = floor(z);
  const A t = z - f;
  const int64_t k = static_cast<int64_t>(f);
  r.i0 = clamp_index(k, GD);
  r.i1 = clamp_index(k + 1, GD);
  r.w0 = A(1) - t;
  r.w1 = t;
  r.dw0 = A(-1);
  r.dw1 = A(1);
  return r;
}

// First pixel whose lower tap on this axis is at least `cell` (size when none is):
// the lower tap is nondecreasing in the pixel index, so the pixels whose lower tap is
// exactly `cell` are [first_pixel_from_cell(cell), first_pixel_from_cell(cell + 1)).
// A is the precision the caller computes taps in, so that both agree at the borders.
template <typename A>
BS_HOST_DEVICE int64_t first_pixel_from_cell(int64_t cell, int64_t size, int64_t cells) {
  if (cell <= 0) return 0;
  if (cell >= cells) return size;
  // Estimate from u = (x + 0.5) * cells / size - 0.5 >= cell, then settle exactly.
  int64_t x = static_cast<int64_t>(floor((double(cell) + 0.5) * double(size) / double(cells) - 0.5));
  x = x < 0 ? 0 : (x > size ? size : x);
  while (x > 0 && spatial_taps<A>(x - 1, size, cells).i0 >= cell) --x;
  while (x < size && spatial_taps<A>(x, size, cells).i0 < cell) ++x;
  return x;
}

}  // namespace bilateral_slice
