// The CPU kernels of bilagrid_slice: slice 3x4 affine colour grids (the bilateral grids of
// 3D Gaussian splatting, nerfstudio's lib_bilagrid) at per-pixel coordinates and apply them
// to channel-last RGB in one pass. The contract is docs/semantics.md, "bilagrid_slice"; the
// per-pixel coefficients are never stored.
//
// Layers: check_* (the public op's argument checks), Taps (one axis's two taps, as
// grid_sample(align_corners=True, padding_mode="border") takes them), the per-pixel
// forward and backward, and the work plan of the grid gradient.
//
// Determinism without atomics: the grid gradient is summed per work item, a run of
// consecutive pixels of the images that use one grid, into the item's own buffer; the
// items of a grid are then added in item order. The items depend on the shapes only
// (never on the thread count), so the bits do not either.
//
// Types: S is the tensors' storage type, T = opmath_type<S> the arithmetic's (float for
// float16 and bfloat16, whose pixels are loaded and stored in S; S itself otherwise).
#include <ATen/ATen.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <tuple>
#include <vector>

namespace bilateral_slice {
namespace bilagrid {
namespace {

constexpr int kCoefs = 12;  // a row-major 3x4 matrix per cell; column 3 is the offset
// A grid's pixels are split into at most kMaxItems work items of at least kMinItem pixels:
// enough items to fill a many-core CPU, few enough that their buffers stay small.
constexpr int64_t kMinItem = 16384;
constexpr int64_t kMaxItems = 64;

struct Shape {
  int64_t N, L, GH, GW;  // grids (N, 12, L, GH, GW)
  int64_t B, P;          // rgb (B, P, 3)
  int64_t H, W;          // the image when xy is empty (pixel centres): P = H * W
  bool centres;
  int64_t cells() const { return L * GH * GW; }
};

Shape check_args(const at::Tensor& grids, const at::Tensor& rgb, const at::Tensor& xy,
                 const at::Tensor& grid_index, int64_t height, int64_t width) {
  TORCH_CHECK_VALUE(grids.dim() == 5 && grids.size(1) == kCoefs,
                    "bilagrid_slice: grids must be (N, 12, L, H, W), got ", grids.sizes());
  TORCH_CHECK_VALUE(rgb.dim() == 3 && rgb.size(2) == 3, "bilagrid_slice: rgb must be (B, P, 3), got ",
                    rgb.sizes());
  TORCH_CHECK_TYPE(grids.scalar_type() == at::kFloat || grids.scalar_type() == at::kDouble ||
                       grids.scalar_type() == at::kHalf || grids.scalar_type() == at::kBFloat16,
                   "bilagrid_slice: the native CPU kernel supports float32, float64, float16 and bfloat16, got ",
                   grids.scalar_type(), " (backend='reference' takes others)");
  TORCH_CHECK_TYPE(rgb.scalar_type() == grids.scalar_type(), "bilagrid_slice: rgb is ", rgb.scalar_type(),
                   " but grids are ", grids.scalar_type(), "; they must share one dtype");
  TORCH_CHECK_VALUE(grids.device().is_cpu() && rgb.device().is_cpu() && xy.device().is_cpu() &&
                        grid_index.device().is_cpu(),
                    "bilagrid_slice: the CPU kernel takes CPU tensors");
  Shape s{grids.size(0), grids.size(2), grids.size(3), grids.size(4), rgb.size(0), rgb.size(1), height, width,
          xy.numel() == 0};
  TORCH_CHECK_VALUE(s.N > 0 && s.L > 0 && s.GH > 0 && s.GW > 0, "bilagrid_slice: grids has an empty dimension: ",
                    grids.sizes());
  if (s.centres) {
    TORCH_CHECK_VALUE(height >= 0 && width >= 0 && height * width == s.P, "bilagrid_slice: without xy, rgb's P = ",
                      s.P, " pixels must be height * width = ", height, " * ", width);
  } else {
    TORCH_CHECK_VALUE(xy.dim() == 3 && xy.size(0) == s.B && xy.size(1) == s.P && xy.size(2) == 2,
                      "bilagrid_slice: xy must be (B, P, 2) = (", s.B, ", ", s.P, ", 2) or empty, got ", xy.sizes());
    TORCH_CHECK_TYPE(xy.scalar_type() == grids.scalar_type(), "bilagrid_slice: xy is ", xy.scalar_type(),
                     " but grids are ", grids.scalar_type());
  }
  TORCH_CHECK_TYPE(grid_index.scalar_type() == at::kLong, "bilagrid_slice: grid_index must be int64, got ",
                   grid_index.scalar_type());
  TORCH_CHECK_VALUE(grid_index.dim() == 1 && grid_index.size(0) == s.B,
                    "bilagrid_slice: grid_index must be (B,) = (", s.B, ",), got ", grid_index.sizes());
  if (s.B > 0) {
    const auto lo = grid_index.min().item<int64_t>(), hi = grid_index.max().item<int64_t>();
    TORCH_CHECK_INDEX(lo >= 0 && hi < s.N, "bilagrid_slice: grid_index must lie in [0, ", s.N, "), got values in [",
                      lo, ", ", hi, "]");
  }
  return s;
}

// One axis: position p = coordinate * (size - 1), clamped into [0, size - 1] (a NaN stays
// NaN and reads tap 0); taps floor(p) and floor(p) + 1 clamped, weights 1 - t and t. The
// position's gradient passes only strictly inside (0, size - 1), as grid_sample's border
// padding has it ("gate").
template <typename T>
struct Taps {
  int64_t i0, i1;
  T t;
  bool gate;
  Taps(T coordinate, int64_t size) {
    const T lim = T(size - 1), p = coordinate * lim;
    gate = p > T(0) && p < lim;
    if (std::isnan(p)) {
      i0 = i1 = 0;
      t = p;
      return;
    }
    const T pc = p < T(0) ? T(0) : (p > lim ? lim : p);
    const T f = std::floor(pc);
    i0 = std::min<int64_t>(int64_t(f), size - 1);
    i1 = std::min<int64_t>(i0 + 1, size - 1);
    t = pc - f;
  }
};

template <typename T>
T gray_of(const T* c) {
  return T(0.299) * c[0] + T(0.587) * c[1] + T(0.114) * c[2];
}

// The pixel centres' taps, ((col + 0.5) / W, (row + 0.5) / H), per column and per row.
template <typename T>
struct Centres {
  std::vector<Taps<T>> x, y;
  explicit Centres(const Shape& s) {
    if (!s.centres) return;
    for (int64_t col = 0; col < s.W; ++col) x.emplace_back((T(col) + T(0.5)) / T(s.W), s.GW);
    for (int64_t row = 0; row < s.H; ++row) y.emplace_back((T(row) + T(0.5)) / T(s.H), s.GH);
  }
};

// fn(p, x taps, y taps) for the pixels [p0, p1) of image b in order, from its xy or the
// pixel centres (rows and columns counted, not divided out, per pixel).
template <typename T, typename S, typename Fn>
void walk(const Shape& s, const Centres<T>& centres, const S* xy, int64_t b, int64_t p0, int64_t p1, Fn&& fn) {
  if (s.centres) {
    int64_t row = p0 / s.W, col = p0 % s.W;
    for (int64_t p = p0; p < p1; ++p) {
      fn(p, centres.x[col], centres.y[row]);
      if (++col == s.W) {
        col = 0;
        ++row;
      }
    }
    return;
  }
  const S* v = xy + 2 * b * s.P;
  for (int64_t p = p0; p < p1; ++p) fn(p, Taps<T>(T(v[2 * p]), s.GW), Taps<T>(T(v[2 * p + 1]), s.GH));
}

// parallel_for over every pixel, in blocks of consecutive pixels of one image.
template <typename T, typename S, typename Fn>
void for_all_pixels(const Shape& s, const Centres<T>& centres, const S* xy, Fn&& fn) {
  constexpr int64_t kBlock = 4096;
  const int64_t blocks = (s.P + kBlock - 1) / kBlock;
  at::parallel_for(0, s.B * blocks, 1, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const int64_t b = i / blocks, p0 = (i % blocks) * kBlock;
      walk(s, centres, xy, b, p0, std::min(s.P, p0 + kBlock),
           [&](int64_t p, const Taps<T>& tx, const Taps<T>& ty) { fn(b, p, tx, ty); });
    }
  });
}

// The eight taps in a fixed order: cell offsets (into a cell-major grid) and weights.
template <typename T>
void corners(const Shape& s, const std::array<Taps<T>, 3>& a, int64_t cell[8], T w[8]) {
  const auto& [tx, ty, tz] = a;
  for (int k = 0; k < 8; ++k) {
    const bool bx = k & 1, by = k & 2, bz = k & 4;
    cell[k] = ((bz ? tz.i1 : tz.i0) * s.GH + (by ? ty.i1 : ty.i0)) * s.GW + (bx ? tx.i1 : tx.i0);
    w[k] = ((bz ? tz.t : T(1) - tz.t) * (by ? ty.t : T(1) - ty.t)) * (bx ? tx.t : T(1) - tx.t);
  }
}

template <typename T>
void apply(const T A[kCoefs], const T* c, T* out) {
  for (int k = 0; k < 3; ++k) out[k] = ((A[4 * k] * c[0] + A[4 * k + 1] * c[1]) + A[4 * k + 2] * c[2]) + A[4 * k + 3];
}

// n values of S loaded into T, and stored back.
template <typename T, int n, typename S>
std::array<T, n> load(const S* p) {
  std::array<T, n> v;
  for (int k = 0; k < n; ++k) v[k] = T(p[k]);
  return v;
}

template <typename S, typename T, size_t n>
void store(const std::array<T, n>& v, S* p) {
  for (size_t k = 0; k < n; ++k) p[k] = S(v[k]);
}

template <typename T, typename S>
void forward_kernel(const Shape& s, const T* gridT, const int64_t* slot, const S* rgb, const S* xy, S* out) {
  const Centres<T> centres(s);
  for_all_pixels(s, centres, xy, [&](int64_t b, int64_t p, const Taps<T>& tx, const Taps<T>& ty) {
    const int64_t q = b * s.P + p;
    const auto c = load<T, 3>(rgb + 3 * q);
    const T* g = gridT + slot[b] * s.cells() * kCoefs;
    int64_t cell[8];
    T w[8], A[kCoefs] = {};
    corners(s, {tx, ty, Taps<T>(gray_of(c.data()), s.L)}, cell, w);
    for (int k = 0; k < 8; ++k)
      for (int j = 0; j < kCoefs; ++j) A[j] += w[k] * g[cell[k] * kCoefs + j];
    std::array<T, 3> o;
    apply(A, c.data(), o.data());
    store(o, out + 3 * q);
  });
}

// The backward of one pixel: its rgb and xy gradients, and its taps' terms added to the
// grid gradient buffer `acc` (cell-major, one grid).
template <typename T>
void backward_pixel(const Shape& s, const T* g, const T* c, const Taps<T>& tx, const Taps<T>& ty, const T* go,
                    T* grad_rgb, T* grad_xy, T* acc) {
  const std::array<Taps<T>, 3> taps{tx, ty, Taps<T>(gray_of(c), s.L)};
  int64_t cell[8];
  T w[8];
  corners(s, taps, cell, w);
  T gA[kCoefs];  // d loss / d coefficient
  for (int k = 0; k < 3; ++k) {
    for (int j = 0; j < 3; ++j) gA[4 * k + j] = go[k] * c[j];
    gA[4 * k + 3] = go[k];
  }
  if (acc != nullptr)
    for (int k = 0; k < 8; ++k)
      for (int j = 0; j < kCoefs; ++j) acc[cell[k] * kCoefs + j] += w[k] * gA[j];
  if (grad_rgb == nullptr && grad_xy == nullptr) return;
  // d loss / d position on each axis: per tap, its value's share sum_j gA[j] * v[j], times
  // the tap weight's slope in that axis (its factor there replaced by -1 or +1), summed
  // over the taps in order: autograd's order through the reference (docs/semantics.md).
  T A[kCoefs] = {}, dpos[3] = {};
  for (int k = 0; k < 8; ++k) {
    const T* v = g + cell[k] * kCoefs;
    T share = T(0);
    for (int j = 0; j < kCoefs; ++j) {
      A[j] += w[k] * v[j];
      share += gA[j] * v[j];
    }
    for (int a = 0; a < 3; ++a) {
      T f = T(1);
      for (int e = 2; e >= 0; --e) {  // z, y, x: the order of corners()'s product
        const bool hi = k & (1 << e);
        f *= e == a ? (hi ? T(1) : T(-1)) : (hi ? taps[e].t : T(1) - taps[e].t);
      }
      dpos[a] += f * share;
    }
  }
  for (int a = 0; a < 3; ++a) {
    const int64_t size = a == 0 ? s.GW : (a == 1 ? s.GH : s.L);
    dpos[a] = taps[a].gate ? dpos[a] * T(size - 1) : T(0);
  }
  if (grad_rgb != nullptr) {
    const T coef[3] = {T(0.299), T(0.587), T(0.114)};
    for (int j = 0; j < 3; ++j) {
      const T direct = (A[j] * go[0] + A[4 + j] * go[1]) + A[8 + j] * go[2];
      grad_rgb[j] = direct + dpos[2] * coef[j];
    }
  }
  if (grad_xy != nullptr) {
    grad_xy[0] = dpos[0];
    grad_xy[1] = dpos[1];
  }
}

// The grid gradient's work items: per used grid (slot), its images in order, their pixels
// cut into runs of one length for the whole call (at least kMinItem, at most about
// kMaxItems runs in all); a slot with several items gives each a buffer, the only item of
// a slot writes the slot's gradient directly. So at most about 2 * kMaxItems buffers.
struct Item {
  int64_t slot, begin, end;  // pixels [begin, end) of the slot's concatenated images
  int64_t buffer;            // -1: write into the slot's gradient
};

struct Plan {
  std::vector<std::vector<int64_t>> images;  // per slot, its batch elements in order
  std::vector<Item> items;                   // grouped by slot, in slot order
  std::vector<int64_t> first;                // per slot, its first item; first[slots] = items.size()
  int64_t buffers = 0;
};

Plan plan_for(const Shape& s, const int64_t* slot, int64_t slots) {
  Plan plan;
  plan.images.resize(slots);
  for (int64_t b = 0; b < s.B; ++b) plan.images[slot[b]].push_back(b);
  const int64_t run = std::max(kMinItem, (s.B * s.P + kMaxItems - 1) / kMaxItems);
  for (int64_t k = 0; k < slots; ++k) {
    plan.first.push_back(int64_t(plan.items.size()));
    const int64_t total = int64_t(plan.images[k].size()) * s.P;
    const int64_t n = std::max<int64_t>(1, (total + run - 1) / run);
    for (int64_t i = 0; i < n; ++i)
      plan.items.push_back({k, i * run, std::min(total, (i + 1) * run), n == 1 ? -1 : plan.buffers++});
  }
  plan.first.push_back(int64_t(plan.items.size()));
  return plan;
}

template <typename T, typename S>
void backward_kernel(const Shape& s, const T* gridT, const int64_t* slot, int64_t slots, const S* rgb, const S* xy,
                     const S* gout, S* grad_rgb, S* grad_xy, T* grad_gridT) {
  const int64_t cellsC = s.cells() * kCoefs;
  const Centres<T> centres(s);
  auto pixel = [&](const T* g, int64_t b, int64_t p, const Taps<T>& tx, const Taps<T>& ty, T* acc) {
    const int64_t q = b * s.P + p;
    const auto c = load<T, 3>(rgb + 3 * q), go = load<T, 3>(gout + 3 * q);
    std::array<T, 3> g_rgb;
    std::array<T, 2> g_xy;
    backward_pixel(s, g, c.data(), tx, ty, go.data(), grad_rgb ? g_rgb.data() : nullptr,
                   grad_xy ? g_xy.data() : nullptr, acc);
    if (grad_rgb) store(g_rgb, grad_rgb + 3 * q);
    if (grad_xy) store(g_xy, grad_xy + 2 * q);
  };
  if (grad_gridT == nullptr) {  // the pixels' gradients only: any split
    for_all_pixels(s, centres, xy, [&](int64_t b, int64_t p, const Taps<T>& tx, const Taps<T>& ty) {
      pixel(gridT + slot[b] * cellsC, b, p, tx, ty, static_cast<T*>(nullptr));
    });
    return;
  }
  const Plan plan = plan_for(s, slot, slots);
  std::vector<T> buffers(plan.buffers * cellsC, T(0));
  at::parallel_for(0, int64_t(plan.items.size()), 1, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const Item& it = plan.items[i];
      T* acc = it.buffer < 0 ? grad_gridT + it.slot * cellsC : buffers.data() + it.buffer * cellsC;
      const auto& images = plan.images[it.slot];
      const T* g = gridT + it.slot * cellsC;
      for (int64_t m = it.begin / s.P; m * s.P < it.end; ++m) {  // the item's part of each image
        const int64_t b = images[m];
        walk(s, centres, xy, b, std::max<int64_t>(0, it.begin - m * s.P), std::min(s.P, it.end - m * s.P),
             [&](int64_t p, const Taps<T>& tx, const Taps<T>& ty) { pixel(g, b, p, tx, ty, acc); });
      }
    }
  });
  // The buffers of each slot, added in item order.
  at::parallel_for(0, slots * cellsC, 4096, [&](int64_t begin, int64_t end) {
    for (int64_t e = begin; e < end; ++e) {
      const int64_t k = e / cellsC, offset = e % cellsC;
      for (int64_t i = plan.first[k]; i < plan.first[k + 1]; ++i) {
        const int64_t buffer = plan.items[i].buffer;
        if (buffer >= 0) grad_gridT[e] += buffers[buffer * cellsC + offset];
      }
    }
  });
}

// The used grids, cell-major ((slots, L, GH, GW, 12)), in the arithmetic's type T.
template <typename T>
at::Tensor compute_grids(const at::Tensor& grids, const at::Tensor& used) {
  return grids.index_select(0, used).permute({0, 2, 3, 4, 1}).to(c10::CppTypeToScalarType<T>::value).contiguous();
}

// The grids that grid_index uses, in increasing order, and each image's slot among them.
std::tuple<at::Tensor, at::Tensor> used_grids(const at::Tensor& grid_index) {
  auto [used, inverse] = at::_unique(grid_index, /*sorted=*/true, /*return_inverse=*/true);
  return {used, inverse.contiguous()};
}

at::Tensor forward_cpu(const at::Tensor& grids, const at::Tensor& rgb, const at::Tensor& xy,
                       const at::Tensor& grid_index, int64_t height, int64_t width) {
  const Shape s = check_args(grids, rgb, xy, grid_index, height, width);
  auto out = at::empty({s.B, s.P, 3}, rgb.options());
  if (s.B * s.P == 0) return out;
  auto [used, slot] = used_grids(grid_index);
  const auto rgb_c = rgb.contiguous(), xy_c = xy.contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, rgb.scalar_type(), "bilagrid_forward_cpu", [&] {
    using T = at::opmath_type<scalar_t>;
    const auto gridT = compute_grids<T>(grids, used);
    forward_kernel<T, scalar_t>(s, gridT.template data_ptr<T>(), slot.data_ptr<int64_t>(),
                                rgb_c.data_ptr<scalar_t>(), s.centres ? nullptr : xy_c.data_ptr<scalar_t>(),
                                out.data_ptr<scalar_t>());
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> backward_cpu(const at::Tensor& grad_output, const at::Tensor& grids,
                                                            const at::Tensor& rgb, const at::Tensor& xy,
                                                            const at::Tensor& grid_index, int64_t height,
                                                            int64_t width, std::array<bool, 3> output_mask) {
  const Shape s = check_args(grids, rgb, xy, grid_index, height, width);
  TORCH_CHECK_VALUE(grad_output.sizes() == rgb.sizes(), "bilagrid_slice: grad_output must be ", rgb.sizes(),
                    ", got ", grad_output.sizes());
  TORCH_CHECK_VALUE(!output_mask[2] || !s.centres, "bilagrid_slice: no xy was given, so it has no gradient");
  auto grad_grids = output_mask[0] ? at::zeros_like(grids, at::MemoryFormat::Contiguous) : grids.new_empty(0);
  auto grad_rgb = output_mask[1] ? at::empty({s.B, s.P, 3}, rgb.options()) : rgb.new_empty(0);
  auto grad_xy = output_mask[2] ? at::empty({s.B, s.P, 2}, rgb.options()) : rgb.new_empty(0);
  if (s.B * s.P == 0) return {grad_grids, grad_rgb, grad_xy};
  auto [used, slot] = used_grids(grid_index);
  const int64_t slots = used.size(0);
  const auto rgb_c = rgb.contiguous(), xy_c = xy.contiguous();
  const auto gout_c = grad_output.to(rgb.scalar_type()).contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, rgb.scalar_type(), "bilagrid_backward_cpu", [&] {
    using T = at::opmath_type<scalar_t>;
    const auto gridT = compute_grids<T>(grids, used);
    // Summed in T; stored in the grids' type once, at the end.
    auto grad_gridT = output_mask[0] ? at::zeros_like(gridT) : gridT.new_empty(0);
    backward_kernel<T, scalar_t>(s, gridT.template data_ptr<T>(), slot.data_ptr<int64_t>(), slots,
                                 rgb_c.data_ptr<scalar_t>(), s.centres ? nullptr : xy_c.data_ptr<scalar_t>(),
                                 gout_c.data_ptr<scalar_t>(),
                                 output_mask[1] ? grad_rgb.data_ptr<scalar_t>() : nullptr,
                                 output_mask[2] ? grad_xy.data_ptr<scalar_t>() : nullptr,
                                 output_mask[0] ? grad_gridT.template data_ptr<T>() : nullptr);
    if (output_mask[0])
      grad_grids.index_copy_(0, used, grad_gridT.permute({0, 4, 1, 2, 3}).to(grids.scalar_type()));
  });
  return {grad_grids, grad_rgb, grad_xy};
}

}  // namespace

TORCH_LIBRARY_IMPL(bilateral_slice, CPU, m) {
  m.impl("bilagrid_forward", &forward_cpu);
  m.impl("bilagrid_backward", &backward_cpu);
}

}  // namespace bilagrid
}  // namespace bilateral_slice
