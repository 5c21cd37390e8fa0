// The CPU kernels of bilagrid_slice: slice 3x4 affine colour grids (the bilateral grids of
// 3D Gaussian splatting, nerfstudio's lib_bilagrid) at per-pixel coordinates and apply them
// to channel-last RGB in one pass. The contract is docs/semantics.md, "bilagrid_slice"; the
// per-pixel coefficients are never stored.
//
// Layers: the argument checks (../checks.h, shared with the CUDA kernels), the per-pixel
// forward and backward (../geometry.h, shared with the CUDA kernels), the walk over the
// pixels and the work plan of the grid gradient.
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

#include "../checks.h"
#include "../geometry.h"

namespace bilateral_slice {
namespace bilagrid {
namespace {

// A grid's pixels are split into at most kMaxItems work items of at least kMinItem pixels:
// enough items to fill a many-core CPU, few enough that their buffers stay small.
constexpr int64_t kMinItem = 16384;
constexpr int64_t kMaxItems = 64;

// The pixel centres' taps, ((col + 0.5) / W, (row + 0.5) / H), per column and per row.
template <typename T>
struct Centres {
  std::vector<Taps<T>> x, y;
  explicit Centres(const Shape& s) {
    if (!s.centres) return;
    for (int64_t col = 0; col < s.W; ++col) x.emplace_back(centre<T>(col, s.W), s.GW);
    for (int64_t row = 0; row < s.H; ++row) y.emplace_back(centre<T>(row, s.H), s.GH);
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

// n values of S loaded into T, and stored back (copies only where S is T).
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
    std::array<T, 3> o;
    forward_pixel(s, gridT + slot[b] * s.cells() * kCoefs, c.data(), tx, ty, o.data());
    store(o, out + 3 * q);
  });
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

at::Tensor forward_cpu(const at::Tensor& grids, const at::Tensor& rgb, const at::Tensor& xy,
                       const at::Tensor& grid_index, int64_t height, int64_t width) {
  const Shape s = check_args(grids, rgb, xy, grid_index, height, width, c10::DeviceType::CPU);
  auto out = at::empty({s.B, s.P, 3}, rgb.options());
  if (s.B * s.P == 0) return out;
  auto [used, slot] = used_grids(grid_index);
  const auto rgb_c = rgb.contiguous(), xy_c = xy.contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, rgb.scalar_type(), "bilagrid_forward_cpu", [&] {
    using T = at::opmath_type<scalar_t>;
    const auto gridT = channel_last(grids, used, c10::CppTypeToScalarType<T>::value);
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
  const Shape s = check_args(grids, rgb, xy, grid_index, height, width, c10::DeviceType::CPU);
  check_grad_output(grad_output, rgb, s, output_mask[2]);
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
    const auto gridT = channel_last(grids, used, c10::CppTypeToScalarType<T>::value);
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
