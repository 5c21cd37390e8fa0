// The per-pixel arithmetic of bilagrid_slice, shared by the CPU and CUDA kernels: one
// axis's taps, the eight corners, the gray guide, the 3x4 apply, and a pixel's forward and
// backward. Torch-free on purpose (the CUDA kernels include it and compile with plain nvcc).
// The contract is docs/semantics.md, "bilagrid_slice"; keep the two in step.
//
// Every sum and product goes through add/sub/mul: on the device they are the correctly
// rounded intrinsics (nvcc would otherwise contract a * b + c into one fused multiply-add),
// on the host plain operators (the CPU build has -ffp-contract=off). So a pixel's output and
// its rgb and xy gradients have the same bits on both backends (tests/test_bilagrid_cuda.py
// checks it on a card; the host simulation sees the order, not the device's rounding).
#pragma once

#include <cmath>
#include <cstdint>

#if defined(__CUDACC__)
#define BG_HOST_DEVICE __host__ __device__ __forceinline__
#define BG_UNROLL _Pragma("unroll")  // small arrays indexed by loop counters stay in registers
#else
#define BG_HOST_DEVICE inline
#define BG_UNROLL
#endif

namespace bilateral_slice {
namespace bilagrid {

constexpr int kCoefs = 12;  // a row-major 3x4 matrix per cell; column 3 is the offset

// Every size the kernels need, derived once from the tensors by the checks (checks.h).
struct Shape {
  int64_t N, L, GH, GW;  // grids (N, 12, L, GH, GW)
  int64_t B, P;          // rgb (B, P, 3)
  int64_t H, W;          // the image when xy is empty (pixel centres): P = H * W
  bool centres;
  BG_HOST_DEVICE int64_t cells() const { return L * GH * GW; }
};

#if defined(__CUDA_ARCH__)
BG_HOST_DEVICE float add(float a, float b) { return __fadd_rn(a, b); }
BG_HOST_DEVICE float sub(float a, float b) { return __fsub_rn(a, b); }
BG_HOST_DEVICE float mul(float a, float b) { return __fmul_rn(a, b); }
BG_HOST_DEVICE double add(double a, double b) { return __dadd_rn(a, b); }
BG_HOST_DEVICE double sub(double a, double b) { return __dsub_rn(a, b); }
BG_HOST_DEVICE double mul(double a, double b) { return __dmul_rn(a, b); }
#else
template <typename T>
BG_HOST_DEVICE T add(T a, T b) { return a + b; }
template <typename T>
BG_HOST_DEVICE T sub(T a, T b) { return a - b; }
template <typename T>
BG_HOST_DEVICE T mul(T a, T b) { return a * b; }
#endif

// One axis: position p = coordinate * (size - 1), clamped into [0, size - 1] (a NaN stays
// NaN and reads tap 0); taps floor(p) and floor(p) + 1 clamped, weights 1 - t and t. The
// position's gradient passes only strictly inside (0, size - 1), as grid_sample's border
// padding has it ("gate").
template <typename T>
struct Taps {
  int64_t i0, i1;
  T t;
  bool gate;
  Taps() = default;
  BG_HOST_DEVICE Taps(T coordinate, int64_t size) {
    const T lim = T(size - 1), p = mul(coordinate, lim);
    gate = p > T(0) && p < lim;
    if (p != p) {  // NaN
      i0 = i1 = 0;
      t = p;
      return;
    }
    const T pc = p < T(0) ? T(0) : (p > lim ? lim : p);
    const T f = floor(pc);
    const int64_t k = int64_t(f);
    i0 = k < size - 1 ? k : size - 1;
    i1 = i0 + 1 < size - 1 ? i0 + 1 : size - 1;
    t = sub(pc, f);
  }
};

// The pixel centre of column col (row) of an image `extent` pixels wide (high): (col + 0.5) / extent.
template <typename T>
BG_HOST_DEVICE T centre(int64_t col, int64_t extent) {
  return (T(col) + T(0.5)) / T(extent);
}

template <typename T>
BG_HOST_DEVICE T gray_of(const T* c) {
  return add(add(mul(T(0.299), c[0]), mul(T(0.587), c[1])), mul(T(0.114), c[2]));
}

// Tap k's weight (k's bits 0, 1, 2: the upper tap on x, y, z) and cell offset into a
// cell-major grid: the kernels' fixed tap order.
template <typename T>
BG_HOST_DEVICE T corner_weight(const Taps<T>& tx, const Taps<T>& ty, const Taps<T>& tz, int k) {
  const T wz = (k & 4) ? tz.t : sub(T(1), tz.t);
  const T wy = (k & 2) ? ty.t : sub(T(1), ty.t);
  const T wx = (k & 1) ? tx.t : sub(T(1), tx.t);
  return mul(mul(wz, wy), wx);
}

template <typename T>
BG_HOST_DEVICE int64_t corner_cell(const Shape& s, const Taps<T>& tx, const Taps<T>& ty, const Taps<T>& tz, int k) {
  return (((k & 4) ? tz.i1 : tz.i0) * s.GH + ((k & 2) ? ty.i1 : ty.i0)) * s.GW + ((k & 1) ? tx.i1 : tx.i0);
}

template <typename T>
BG_HOST_DEVICE void corners(const Shape& s, const Taps<T>& tx, const Taps<T>& ty, const Taps<T>& tz, int64_t cell[8],
                            T w[8]) {
  BG_UNROLL
  for (int k = 0; k < 8; ++k) {
    cell[k] = corner_cell(s, tx, ty, tz, k);
    w[k] = corner_weight(tx, ty, tz, k);
  }
}

template <typename T>
BG_HOST_DEVICE void apply(const T A[kCoefs], const T* c, T* out) {
  BG_UNROLL
  for (int k = 0; k < 3; ++k)
    out[k] = add(add(add(mul(A[4 * k], c[0]), mul(A[4 * k + 1], c[1])), mul(A[4 * k + 2], c[2])), A[4 * k + 3]);
}

// d loss / d coefficient j of a pixel with colour c and output gradient go.
template <typename T>
BG_HOST_DEVICE T coefficient_grad(const T* c, const T* go, int j) {
  // selects, not indexing: j may be a thread's lane, and c, go registers
  const int row = j >> 2, col = j & 3;
  const T g = row == 0 ? go[0] : (row == 1 ? go[1] : go[2]);
  return col == 3 ? g : mul(g, col == 0 ? c[0] : (col == 1 ? c[1] : c[2]));
}

// One pixel's output from its grid g (cell-major, kCoefs values a cell) and colour c.
template <typename T>
BG_HOST_DEVICE void forward_pixel(const Shape& s, const T* g, const T* c, const Taps<T>& tx, const Taps<T>& ty,
                                  T* out) {
  int64_t cell[8];
  T w[8], A[kCoefs] = {};
  corners(s, tx, ty, Taps<T>(gray_of(c), s.L), cell, w);
  BG_UNROLL
  for (int k = 0; k < 8; ++k)
    BG_UNROLL
    for (int j = 0; j < kCoefs; ++j) A[j] = add(A[j], mul(w[k], g[cell[k] * kCoefs + j]));
  apply(A, c, out);
}

// The backward of one pixel: its rgb and xy gradients (either may be null), and, where
// `acc` is not null, its taps' terms added to that grid gradient buffer (cell-major, one grid).
template <typename T>
BG_HOST_DEVICE void backward_pixel(const Shape& s, const T* g, const T* c, const Taps<T>& tx, const Taps<T>& ty,
                                   const T* go, T* grad_rgb, T* grad_xy, T* acc) {
  const Taps<T> taps[3] = {tx, ty, Taps<T>(gray_of(c), s.L)};
  int64_t cell[8];
  T w[8];
  corners(s, taps[0], taps[1], taps[2], cell, w);
  T gA[kCoefs];  // d loss / d coefficient
  BG_UNROLL
  for (int j = 0; j < kCoefs; ++j) gA[j] = coefficient_grad(c, go, j);
  if (acc != nullptr)
    BG_UNROLL
    for (int k = 0; k < 8; ++k)
      BG_UNROLL
      for (int j = 0; j < kCoefs; ++j) acc[cell[k] * kCoefs + j] = add(acc[cell[k] * kCoefs + j], mul(w[k], gA[j]));
  if (grad_rgb == nullptr && grad_xy == nullptr) return;
  // d loss / d position on each axis: per tap, its value's share sum_j gA[j] * v[j], times
  // the tap weight's slope in that axis (its factor there replaced by -1 or +1), summed
  // over the taps in order: autograd's order through the reference (docs/semantics.md).
  T A[kCoefs] = {}, dpos[3] = {};
  BG_UNROLL
  for (int k = 0; k < 8; ++k) {
    const T* v = g + cell[k] * kCoefs;
    T share = T(0);
    BG_UNROLL
    for (int j = 0; j < kCoefs; ++j) {
      A[j] = add(A[j], mul(w[k], v[j]));
      share = add(share, mul(gA[j], v[j]));
    }
    BG_UNROLL
    for (int a = 0; a < 3; ++a) {
      T f = T(1);
      BG_UNROLL
      for (int e = 2; e >= 0; --e) {  // z, y, x: the order of corner_weight's product
        const bool hi = k & (1 << e);
        f = mul(f, e == a ? (hi ? T(1) : T(-1)) : (hi ? taps[e].t : sub(T(1), taps[e].t)));
      }
      dpos[a] = add(dpos[a], mul(f, share));
    }
  }
  BG_UNROLL
  for (int a = 0; a < 3; ++a) {
    const int64_t size = a == 0 ? s.GW : (a == 1 ? s.GH : s.L);
    dpos[a] = taps[a].gate ? mul(dpos[a], T(size - 1)) : T(0);
  }
  if (grad_rgb != nullptr) {
    const T coef[3] = {T(0.299), T(0.587), T(0.114)};
    BG_UNROLL
    for (int j = 0; j < 3; ++j) {
      const T direct = add(add(mul(A[j], go[0]), mul(A[4 + j], go[1])), mul(A[8 + j], go[2]));
      grad_rgb[j] = add(direct, mul(dpos[2], coef[j]));
    }
  }
  if (grad_xy != nullptr) {
    grad_xy[0] = dpos[0];
    grad_xy[1] = dpos[1];
  }
}

}  // namespace bilagrid
}  // namespace bilateral_slice
