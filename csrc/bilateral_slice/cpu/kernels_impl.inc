// Not a header: the body of the CPU kernels, included once per instruction set, with no
// include guard, after kernel_table.h and with BS_CPU_ISA (its namespace), BS_CPU_AVX512
// and BS_CPU_AVX2 defined (kernels_<isa>.cpp does both).
//
// The CPU kernels of bilateral_slice (forward, backward_pixels, backward_grid), included
// by one translation unit per instruction set (kernels_<isa>.cpp): each compiles them for
// its ISA (its #pragma GCC target region) into namespace BS_CPU_ISA, with the table
// kernels<T>() at the end, and bilateral_slice_cpu.cpp picks one at run time; the unit's
// BS_CPU_AVX512 or BS_CPU_AVX2 adds its register transposes. Everything this file uses
// from the standard library and ATen comes from kernel_table.h, included before the region.
//
// Slicing a segment: the grid is read in a channel-last copy (B, GD, GH, GW, Cg); the
// segment's row first interpolates the few grid columns it touches along y (R below),
// then each pixel blends four channel vectors of R (two x taps, two depth taps). The
// sliced coefficients exist only for a kTile-pixel row segment at a time, never for the
// image. The grid gradient is summed per band of rows in a fixed order and combined in a
// fixed order, so results are bitwise reproducible whatever the thread count.

namespace bilateral_slice {
namespace cpu {
namespace BS_CPU_ISA {
namespace {

template <typename T>
std::vector<Taps<T>> axis_table(int64_t size, int64_t cells) {
  std::vector<Taps<T>> table(size);
  for (int64_t x = 0; x < size; ++x) table[x] = spatial_taps<T>(x, size, cells);
  return table;
}

// a * b + c rounded once: a fused multiply-add on the AVX2 and AVX-512 paths, the C
// library's exact fma on the baseline path (slower there), so that every path gives the
// same bits (the build forbids the compiler any fusing of its own: -ffp-contract=off).
template <typename T>
inline T madd(T a, T b, T c) {
  return std::fma(a, b, c);
}

// out[c] = sum_k w[k] * p[k][c], k < 4, over n channels (blend4x2: also the slope dout in
// the depth position from the weights' slopes dw).
template <typename T>
void blend4(const T* const* p, const T* w, int64_t n, T* __restrict__ out) {
  const T *p0 = p[0], *p1 = p[1], *p2 = p[2], *p3 = p[3];
  const T w0 = w[0], w1 = w[1], w2 = w[2], w3 = w[3];
  for (int64_t c = 0; c < n; ++c) out[c] = madd(w3, p3[c], madd(w2, p2[c], madd(w1, p1[c], w0 * p0[c])));
}
// The slope in the depth position of the four taps p = {(z0, x0), (z0, x1), (z1, x0), (z1, x1)}:
// each spatial tap's two depth terms first, as separate products (the weights multiplied
// before the difference, as the reference's interpolated values are). Where both depth
// bins hold one value (hdrnet's clamp onto one bin, or a grid constant in depth) the pair
// then cancels exactly, as on the reference (docs/semantics.md); a fused d2 * e +
// round(d0 * a) would keep the rounding of d0 * a, of the order of the values' last digit.
template <typename T>
inline T depth_slope(T d0, T a, T d1, T b, T d2, T e, T d3, T f) {
  return (d0 * a + d2 * e) + (d1 * b + d3 * f);
}
template <typename T>
void dblend4(const T* const* p, const T* dw, int64_t n, T* __restrict__ dout) {
  const T *p0 = p[0], *p1 = p[1], *p2 = p[2], *p3 = p[3];
  const T d0 = dw[0], d1 = dw[1], d2 = dw[2], d3 = dw[3];
  for (int64_t c = 0; c < n; ++c) dout[c] = depth_slope(d0, p0[c], d1, p1[c], d2, p2[c], d3, p3[c]);
}
template <typename T>
void blend4x2(const T* const* p, const T* w, const T* dw, int64_t n, T* __restrict__ out, T* __restrict__ dout) {
  const T *p0 = p[0], *p1 = p[1], *p2 = p[2], *p3 = p[3];
  const T w0 = w[0], w1 = w[1], w2 = w[2], w3 = w[3];
  const T d0 = dw[0], d1 = dw[1], d2 = dw[2], d3 = dw[3];
  for (int64_t c = 0; c < n; ++c) {
    const T a = p0[c], b = p1[c], e = p2[c], f = p3[c];
    out[c] = madd(w3, f, madd(w2, e, madd(w1, b, w0 * a)));
    dout[c] = depth_slope(d0, a, d1, b, d2, e, d3, f);
  }
}
// out[c] = wa * a[c] + wb * b[c].
template <typename T>
void lerp2(const T* __restrict__ a, T wa, const T* __restrict__ b, T wb, int64_t n, T* __restrict__ out) {
  for (int64_t c = 0; c < n; ++c) out[c] = madd(wb, b[c], wa * a[c]);
}

// y[c] += a * x[c] over n channels.
template <typename T>
void axpy(int64_t n, T a, const T* __restrict__ x, T* __restrict__ y) {
  for (int64_t c = 0; c < n; ++c) y[c] = madd(a, x[c], y[c]);
}

// Pixels are processed in row segments of kTile. A segment's channel rows are copied
// into small plane-major tiles [channel][pixel], so that the per-pixel products of
// apply and backward vectorise over the pixels of the segment; only the blend of the
// eight taps runs per pixel, over channels.
constexpr int64_t kTile = 16;

// tile[c*kTile + j] = planes[c*HW + offset + j] for j < n, zero for n <= j < kTile:
// the tile loops below always run over kTile pixels, a constant trip count that the
// compiler turns into whole vector operations without remainder or alias checks.
template <typename T>
void load_rows(const T* planes, int64_t C, int64_t HW, int64_t offset, int64_t n, T* tile) {
  // Plain loops, not std::copy: a memmove call per short row costs more than the copy.
  for (int64_t c = 0; c < C; ++c) {
    const T* src = planes + c * HW + offset;
    T* dst = tile + c * kTile;
    for (int64_t j = 0; j < n; ++j) dst[j] = src[j];
    for (int64_t j = n; j < kTile; ++j) dst[j] = T(0);
  }
}

// Row operations on tiles, kTile pixels each.
template <typename T>
inline void row_set(T* __restrict__ o, const T* __restrict__ a) {
  for (int64_t j = 0; j < kTile; ++j) o[j] = a[j];
}
template <typename T>
inline void row_zero(T* __restrict__ o) {
  for (int64_t j = 0; j < kTile; ++j) o[j] = T(0);
}
template <typename T>
inline void row_mul(T* __restrict__ o, const T* __restrict__ a, const T* __restrict__ b) {
  for (int64_t j = 0; j < kTile; ++j) o[j] = a[j] * b[j];
}
template <typename T>
inline void row_fma(T* __restrict__ o, const T* __restrict__ a, const T* __restrict__ b) {
  for (int64_t j = 0; j < kTile; ++j) o[j] = madd(a[j], b[j], o[j]);
}

// planes[c*HW + offset + j] = tile[c*kTile + j] for j < n.
template <typename T>
void store_rows(const T* tile, int64_t C, int64_t HW, int64_t offset, int64_t n, T* planes) {
  for (int64_t c = 0; c < C; ++c) {
    const T* src = tile + c * kTile;
    T* dst = planes + c * HW + offset;
    for (int64_t j = 0; j < n; ++j) dst[j] = src[j];
  }
}

// Between the pixel-major vectors that the blends produce or consume, pix[j*C + c],
// and the tiles' channel rows, rows[c*kTile + j] (j < kTile, c < C).
template <typename T>
void rows_from_pixels(const T* pix, int64_t C, T* rows) {
  for (int64_t c = 0; c < C; ++c)
    for (int64_t j = 0; j < kTile; ++j) rows[c * kTile + j] = pix[j * C + c];
}
template <typename T>
void pixels_from_rows(const T* rows, int64_t C, T* pix) {
  for (int64_t j = 0; j < kTile; ++j)
    for (int64_t c = 0; c < C; ++c) pix[j * C + c] = rows[c * kTile + j];
}

#if BS_CPU_AVX512 || BS_CPU_AVX2
// dst[i*ds + k] = src[k*ss + i] for a kBlock x kBlock float block, through registers.
#if BS_CPU_AVX512
constexpr int64_t kBlock = 16;
[[gnu::always_inline]] inline void transpose_block(const float* src, int64_t ss, float* dst, int64_t ds) {
  __m512 r[16], t[16];
  for (int i = 0; i < 16; ++i) r[i] = _mm512_loadu_ps(src + i * ss);
  for (int i = 0; i < 16; i += 2) {
    t[i] = _mm512_unpacklo_ps(r[i], r[i + 1]);
    t[i + 1] = _mm512_unpackhi_ps(r[i], r[i + 1]);
  }
  for (int i = 0; i < 16; i += 4) {
    r[i] = _mm512_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(1, 0, 1, 0));
    r[i + 1] = _mm512_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(3, 2, 3, 2));
    r[i + 2] = _mm512_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(1, 0, 1, 0));
    r[i + 3] = _mm512_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(3, 2, 3, 2));
  }
  for (int i = 0; i < 4; ++i) {
    t[i] = _mm512_shuffle_f32x4(r[i], r[i + 4], 0x88);
    t[i + 4] = _mm512_shuffle_f32x4(r[i], r[i + 4], 0xdd);
    t[i + 8] = _mm512_shuffle_f32x4(r[i + 8], r[i + 12], 0x88);
    t[i + 12] = _mm512_shuffle_f32x4(r[i + 8], r[i + 12], 0xdd);
  }
  for (int i = 0; i < 8; ++i) {
    r[i] = _mm512_shuffle_f32x4(t[i], t[i + 8], 0x88);
    r[i + 8] = _mm512_shuffle_f32x4(t[i], t[i + 8], 0xdd);
  }
  for (int i = 0; i < 16; ++i) _mm512_storeu_ps(dst + i * ds, r[i]);
}
#else
constexpr int64_t kBlock = 8;
[[gnu::always_inline]] inline void transpose_block(const float* src, int64_t ss, float* dst, int64_t ds) {
  __m256 r[8], t[8];
  for (int i = 0; i < 8; ++i) r[i] = _mm256_loadu_ps(src + i * ss);
  for (int i = 0; i < 8; i += 2) {
    t[i] = _mm256_unpacklo_ps(r[i], r[i + 1]);
    t[i + 1] = _mm256_unpackhi_ps(r[i], r[i + 1]);
  }
  for (int i = 0; i < 8; i += 4) {
    r[i] = _mm256_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(1, 0, 1, 0));
    r[i + 1] = _mm256_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(3, 2, 3, 2));
    r[i + 2] = _mm256_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(1, 0, 1, 0));
    r[i + 3] = _mm256_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(3, 2, 3, 2));
  }
  for (int i = 0; i < 4; ++i) {
    t[i] = _mm256_permute2f128_ps(r[i], r[i + 4], 0x20);
    t[i + 4] = _mm256_permute2f128_ps(r[i], r[i + 4], 0x31);
  }
  for (int i = 0; i < 8; ++i) _mm256_storeu_ps(dst + i * ds, t[i]);
}
#endif

// The float layouts' conversions by blocks of registers: a fraction of an instruction per
// element instead of a scalar load and store each (the scalar loops were 40% of the grid
// gradient's time on an AVX2 CPU); the channels past the last whole block as above.
template <>
void rows_from_pixels<float>(const float* pix, int64_t C, float* rows) {
  static_assert(kTile % kBlock == 0, "a tile is a whole number of blocks");
  int64_t c = 0;
  for (; c + kBlock <= C; c += kBlock)
    for (int64_t j = 0; j < kTile; j += kBlock) transpose_block(pix + j * C + c, C, rows + c * kTile + j, kTile);
  for (; c < C; ++c)
    for (int64_t j = 0; j < kTile; ++j) rows[c * kTile + j] = pix[j * C + c];
}
template <>
void pixels_from_rows<float>(const float* rows, int64_t C, float* pix) {
  int64_t c = 0;
  for (; c + kBlock <= C; c += kBlock)
    for (int64_t j = 0; j < kTile; j += kBlock) transpose_block(rows + c * kTile + j, kTile, pix + j * C + c, C);
  for (; c < C; ++c)
    for (int64_t j = 0; j < kTile; ++j) pix[j * C + c] = rows[c * kTile + j];
}
#endif

// Calls fn(b, y, x0, n) for every row segment, in parallel over segments.
template <typename Fn>
void for_each_segment(const SliceShape& s, Fn fn) {
  const int64_t per_row = (s.W + kTile - 1) / kTile;
  at::parallel_for(0, s.B * s.H * per_row, 1, [&](int64_t begin, int64_t end) {
    for (int64_t seg = begin; seg < end; ++seg) {
      const int64_t row = seg / per_row, x0 = (seg % per_row) * kTile;
      fn(row / s.H, row % s.H, x0, std::min(kTile, s.W - x0));
    }
  });
}

// Per-thread buffers, grown on demand and reused across segments and calls.
template <typename T>
T* scratch(std::vector<T>& v, int64_t n) {
  if (static_cast<int64_t>(v.size()) < n) v.resize(n);
  return v.data();
}

// Sliced coefficients of a segment of n pixels starting at tx[0] on row ty, as tiles
// coef[c*kTile + j] and, for the guide gradient, their slopes dcoef in the depth position
// (either may be null). grid_cl_b is this image's channel-last grid, guide the segment's
// guide values.
template <typename T>
void slice_segment(const SliceShape& s, const T* grid_cl_b, const Taps<T>& ty, const Taps<T>* tx,
                   const T* guide, int64_t n, T* coef, T* dcoef) {
  thread_local std::vector<T> buf;
  const int64_t xa = tx[0].i0, ncell = tx[n - 1].i1 - xa + 1, Cg = s.Cg;
  T* rows = scratch(buf, (s.GD * ncell + 2 * kTile) * Cg);  // R[z][k][c], then two pixel-major tiles
  T* pix = rows + s.GD * ncell * Cg;
  T* dpix = pix + kTile * Cg;
  // R: the grid columns xa..xa+ncell-1 interpolated along y, for every depth bin.
  for (int64_t z = 0; z < s.GD; ++z)
    for (int64_t k = 0; k < ncell; ++k) {
      const T* g0 = grid_cl_b + ((z * s.GH + ty.i0) * s.GW + xa + k) * Cg;
      const T* g1 = grid_cl_b + ((z * s.GH + ty.i1) * s.GW + xa + k) * Cg;
      lerp2(g0, ty.w0, g1, ty.w1, Cg, rows + (z * ncell + k) * Cg);
    }
  for (int64_t j = 0; j < n; ++j) {
    const Taps<T> tz = depth_taps<T>(guide[j], s.GD, s.llt);
    const Taps<T>& t = tx[j];
    const T* p[4] = {rows + (tz.i0 * ncell + t.i0 - xa) * Cg, rows + (tz.i0 * ncell + t.i1 - xa) * Cg,
                     rows + (tz.i1 * ncell + t.i0 - xa) * Cg, rows + (tz.i1 * ncell + t.i1 - xa) * Cg};
    const T w[4] = {tz.w0 * t.w0, tz.w0 * t.w1, tz.w1 * t.w0, tz.w1 * t.w1};
    const T dw[4] = {tz.dw0 * t.w0, tz.dw0 * t.w1, tz.dw1 * t.w0, tz.dw1 * t.w1};
    if (coef && dcoef)
      blend4x2(p, w, dw, Cg, pix + j * Cg, dpix + j * Cg);
    else if (coef)
      blend4(p, w, Cg, pix + j * Cg);
    else
      dblend4(p, dw, Cg, dpix + j * Cg);
  }
  for (int64_t j = n; j < kTile; ++j)  // padding pixels of a short last segment
    for (int64_t c = 0; c < Cg; ++c) pix[j * Cg + c] = dpix[j * Cg + c] = T(0);
  if (coef) rows_from_pixels(pix, Cg, coef);
  if (dcoef) rows_from_pixels(dpix, Cg, dcoef);
}

template <typename T>
void forward_kernel(const SliceShape& s, const T* grid_cl, const T* guide, const T* input,
                    T* out) {
  const auto tx = axis_table<T>(s.W, s.GW), ty = axis_table<T>(s.H, s.GH);
  const int64_t HW = s.H * s.W, grid_b = s.GD * s.GH * s.GW * s.Cg;
  for_each_segment(s, [&](int64_t b, int64_t y, int64_t x0, int64_t n) {
    thread_local std::vector<T> buf;
    T* coef = scratch(buf, kTile * (s.Cg + s.Cin + s.Cout));
    T* in = coef + kTile * s.Cg;
    T* out_tile = in + kTile * s.Cin;
    const int64_t p0 = y * s.W + x0;
    load_rows(input + b * s.Cin * HW, s.Cin, HW, p0, n, in);
    slice_segment(s, grid_cl + b * grid_b, ty[y], tx.data() + x0, guide + b * HW + p0, n, coef,
                  static_cast<T*>(nullptr));
    const T* a = coef;
    T* o = out_tile;
    for (int64_t g = 0; g < s.groups; ++g) {
      const T* v = in + g * s.kin * kTile;
      for (int64_t k = 0; k < s.kout; ++k, a += s.K * kTile, o += kTile) {
        if (s.has_offset)
          row_set(o, a + s.kin * kTile);
        else
          row_zero(o);
        for (int64_t i = 0; i < s.kin; ++i) row_fma(o, a + i * kTile, v + i * kTile);
      }
    }
    store_rows(out_tile, s.Cout, HW, p0, n, out + b * s.Cout * HW);
  });
}

// Gradients of input and guide: per pixel, from that pixel's coefficients and their
// slopes in the depth position.
template <typename T>
void backward_pixels_kernel(const SliceShape& s, const T* grid_cl, const T* guide,
                            const T* input, const T* grad_out, T* grad_input,
                            T* grad_guide) {
  const auto tx = axis_table<T>(s.W, s.GW), ty = axis_table<T>(s.H, s.GH);
  const int64_t HW = s.H * s.W, grid_b = s.GD * s.GH * s.GW * s.Cg;
  for_each_segment(s, [&](int64_t b, int64_t y, int64_t x0, int64_t n) {
    thread_local std::vector<T> buf;
    T* coef = scratch(buf, kTile * (2 * s.Cg + 2 * s.Cin + s.Cout + 2));
    T* dcoef = coef + kTile * s.Cg;
    T* in = dcoef + kTile * s.Cg;
    T* gout = in + kTile * s.Cin;
    T* gin = gout + kTile * s.Cout;
    T* gguide = gin + kTile * s.Cin;
    T* d = gguide + kTile;  // a coefficient's gradient (a local array was scalarised)
    const int64_t p0 = y * s.W + x0;
    load_rows(input + b * s.Cin * HW, s.Cin, HW, p0, n, in);
    load_rows(grad_out + b * s.Cout * HW, s.Cout, HW, p0, n, gout);
    slice_segment(s, grid_cl + b * grid_b, ty[y], tx.data() + x0, guide + b * HW + p0, n,
                  grad_input ? coef : nullptr, grad_guide ? dcoef : nullptr);
    if (grad_input) {
      std::fill(gin, gin + kTile * s.Cin, T(0));
      const T* a = coef;
      const T* go = gout;
      for (int64_t g = 0; g < s.groups; ++g) {
        T* gv = gin + g * s.kin * kTile;
        for (int64_t k = 0; k < s.kout; ++k, a += s.K * kTile, go += kTile)
          for (int64_t i = 0; i < s.kin; ++i) row_fma(gv + i * kTile, a + i * kTile, go);
      }
      store_rows(gin, s.Cin, HW, p0, n, grad_input + b * s.Cin * HW);
    }
    if (grad_guide) {
      // The semantics' sum has one term per coefficient, its slope times its gradient
      // (output gradient x input), in the reference's order, then z's slope GD once
      // (docs/semantics.md): infinities and NaNs meet in the same sums, and no partial
      // result is larger than the reference's, so none overflows where its does not.
      std::fill(gguide, gguide + kTile, T(0));
      const T* da = dcoef;
      const T* go = gout;
      for (int64_t g = 0; g < s.groups; ++g) {
        const T* v = in + g * s.kin * kTile;
        for (int64_t k = 0; k < s.kout; ++k, da += s.K * kTile, go += kTile) {
          for (int64_t i = 0; i < s.kin; ++i) {
            row_mul(d, go, v + i * kTile);
            row_fma(gguide, da + i * kTile, d);
          }
          if (s.has_offset) row_fma(gguide, da + s.kin * kTile, go);
        }
      }
      for (int64_t j = 0; j < kTile; ++j) gguide[j] *= T(s.GD);
      std::copy(gguide, gguide + n, grad_guide + b * HW + p0);
    }
  });
}

// Gradient of the grid, without races and in a fixed order. Rows are banded by their
// lower y tap: band gy holds the rows whose taps are (gy, gy+1). One task per (b, band)
// sums the band's pixels into two partial cell rows (gy and gy+1), first along x into a
// row buffer, then weighted by each row's y taps. A final pass adds, for each cell row,
// its own band's first partial and the band above's second. Each pixel is visited once.
template <typename T>
void backward_grid_kernel(const SliceShape& s, const T* guide, const T* input,
                          const T* grad_out, T* grad_grid) {
  const auto tx = axis_table<T>(s.W, s.GW), ty = axis_table<T>(s.H, s.GH);
  const int64_t HW = s.H * s.W, cells = s.GH * s.GW;
  const int64_t row_size = s.GD * s.GW * s.Cg;  // one cell row, layout [z][gx][c]
  std::vector<std::vector<int64_t>> band_rows(s.GH);
  for (int64_t y = 0; y < s.H; ++y) band_rows[ty[y].i0].push_back(y);
  // partial[(b*GH + band)*2 + k]: band's contribution to cell row band + k.
  std::vector<T> partial(s.B * s.GH * 2 * row_size, T(0));
  at::parallel_for(0, s.B * s.GH, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> row(row_size), drows(kTile * s.Cg), dpix(kTile * s.Cg), in_t(kTile * s.Cin),
        gout_t(kTile * s.Cout);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / s.GH, band = task % s.GH;
      const T* in_b = input + b * s.Cin * HW;
      const T* gout_b = grad_out + b * s.Cout * HW;
      T* part = partial.data() + task * 2 * row_size;
      for (int64_t y : band_rows[band]) {
        std::fill(row.begin(), row.end(), T(0));
        for (int64_t x0 = 0; x0 < s.W; x0 += kTile) {
          const int64_t n = std::min(kTile, s.W - x0), p0 = y * s.W + x0;
          load_rows(in_b, s.Cin, HW, p0, n, in_t.data());
          load_rows(gout_b, s.Cout, HW, p0, n, gout_t.data());
          // dL/dcoef of these pixels: grad_out times the input (or 1 for the offset),
          // built as channel rows, then turned pixel-major for the accumulation.
          T* d = drows.data();
          for (int64_t g = 0; g < s.groups; ++g)
            for (int64_t k = 0; k < s.kout; ++k) {
              const T* go = gout_t.data() + (g * s.kout + k) * kTile;
              for (int64_t i = 0; i < s.kin; ++i, d += kTile) {
                row_zero(d);
                row_fma(d, go, in_t.data() + (g * s.kin + i) * kTile);
              }
              if (s.has_offset) {
                row_set(d, go);
                d += kTile;
              }
            }
          pixels_from_rows(drows.data(), s.Cg, dpix.data());
          for (int64_t j = 0; j < n; ++j) {
            // Every tap adds, also with weight zero (llt's bin 0 outside the bins): 0 * Inf
            // and 0 * NaN are NaN there, as in the forward's reads (docs/semantics.md).
            const Taps<T> tz = depth_taps<T>(guide[b * HW + p0 + j], s.GD, s.llt);
            const T* dcoef = dpix.data() + j * s.Cg;
            const Taps<T>& t = tx[x0 + j];
            axpy(s.Cg, tz.w0 * t.w0, dcoef, row.data() + (tz.i0 * s.GW + t.i0) * s.Cg);
            axpy(s.Cg, tz.w0 * t.w1, dcoef, row.data() + (tz.i0 * s.GW + t.i1) * s.Cg);
            axpy(s.Cg, tz.w1 * t.w0, dcoef, row.data() + (tz.i1 * s.GW + t.i0) * s.Cg);
            axpy(s.Cg, tz.w1 * t.w1, dcoef, row.data() + (tz.i1 * s.GW + t.i1) * s.Cg);
          }
        }
        const Taps<T>& t = ty[y];
        axpy(row_size, t.w0, row.data(), part);
        // Clamped at the top or bottom, both taps are this band's row: each adds on its
        // own (a zero weight times an infinite sum is NaN, as in the reference).
        axpy(row_size, t.w1, row.data(), t.i1 == t.i0 ? part : part + row_size);
      }
    }
  });
  at::parallel_for(0, s.B * cells, 1, [&](int64_t begin, int64_t end) {
    for (int64_t cell = begin; cell < end; ++cell) {
      const int64_t b = cell / cells, gy = (cell % cells) / s.GW, gx = cell % s.GW;
      const T* own = partial.data() + ((b * s.GH + gy) * 2) * row_size;
      const T* above = gy > 0 ? partial.data() + ((b * s.GH + gy - 1) * 2 + 1) * row_size : nullptr;
      T* g_b = grad_grid + b * s.Cg * s.GD * cells + gy * s.GW + gx;
      for (int64_t c = 0; c < s.Cg; ++c)
        for (int64_t z = 0; z < s.GD; ++z) {
          const int64_t k = (z * s.GW + gx) * s.Cg + c;
          g_b[(c * s.GD + z) * cells] = above ? own[k] + above[k] : own[k];
        }
    }
  });
}

}  // namespace

template <typename T>
Kernels<T> kernels() {
  return {forward_kernel<T>, backward_pixels_kernel<T>, backward_grid_kernel<T>};
}
template Kernels<float> kernels<float>();
template Kernels<double> kernels<double>();

}  // namespace BS_CPU_ISA
}  // namespace cpu
}  // namespace bilateral_slice
