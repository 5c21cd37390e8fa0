// The CPU implementation of bilateral_slice's operators: the kernels of kernels.h, compiled
// for several x86-64 instruction sets in this one file and chosen at run time for the CPU
// that loads the library, so that one build (a wheel) runs everywhere and fast where it can:
//   avx512    AVX-512 F/BW/DQ/VL/CD with AVX2 and FMA (Skylake-SP and later; 256-bit vectors
//             preferred, as GCC tunes for those CPUs, with the 512-bit block transposes);
//   avx2      AVX2 and FMA (Haswell and later);
//   baseline  x86-64 (SSE2), or an aarch64 build's baseline.
// Every path rounds alike: the kernels' multiply-adds are explicit fused ones (std::fma: an
// instruction with FMA, the C library's exact one on the baseline path) and the build sets
// -ffp-contract=off (the compiler fuses nothing else), so all give the same bits
// (tests/test_cpu_dispatch.py checks it through the private ops _forward_cpu_isa /
// _backward_cpu_isa).
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <string>
#include <vector>
#if defined(__GNUC__) && defined(__x86_64__)
#include <immintrin.h>
#define BS_CPU_X86_CLONES 1
#else
#define BS_CPU_X86_CLONES 0
#endif

#include "../bilateral_slice.h"

#if BS_CPU_X86_CLONES
#pragma GCC push_options
// (GCC 12's AVX-512 intrinsics warn of their own placeholder operands.)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#pragma GCC target("avx512f,avx512bw,avx512dq,avx512vl,avx512cd,avx2,fma,bmi,bmi2,lzcnt,popcnt,prefer-vector-width=256")
#define BS_CPU_ISA avx512
#define BS_CPU_AVX512 1
#include "kernels.h"
#undef BS_CPU_AVX512
#undef BS_CPU_ISA
#pragma GCC diagnostic pop
#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx2,fma,bmi,bmi2,lzcnt,popcnt")
#define BS_CPU_ISA avx2
#define BS_CPU_AVX512 0
#include "kernels.h"
#undef BS_CPU_AVX512
#undef BS_CPU_ISA
#pragma GCC pop_options
#endif

#define BS_CPU_ISA baseline
#define BS_CPU_AVX512 0
#include "kernels.h"
#undef BS_CPU_AVX512
#undef BS_CPU_ISA

namespace bilateral_slice {
namespace {

// One instruction set's kernels for element type T.
template <typename T>
struct CpuKernels {
  void (*forward)(const SliceShape&, const T*, const T*, const T*, T*);
  void (*backward_pixels)(const SliceShape&, const T*, const T*, const T*, const T*, T*, T*);
  void (*backward_grid)(const SliceShape&, const T*, const T*, const T*, T*);
};

#define BS_CPU_KERNELS(ISA) \
  CpuKernels<T> { cpu::ISA::forward_kernel<T>, cpu::ISA::backward_pixels_kernel<T>, cpu::ISA::backward_grid_kernel<T> }

template <typename T>
CpuKernels<T> kernels_for(const std::string& isa) {
#if BS_CPU_X86_CLONES
  if (isa == "avx512") return BS_CPU_KERNELS(avx512);
  if (isa == "avx2") return BS_CPU_KERNELS(avx2);
#endif
  TORCH_CHECK_VALUE(isa == "baseline", "bilateral_slice: no CPU kernels for instruction set '", isa, "'");
  return BS_CPU_KERNELS(baseline);
}

// The instruction sets compiled in that this CPU runs, best first.
std::vector<std::string> supported_isas() {
  std::vector<std::string> isas;
#if BS_CPU_X86_CLONES
  __builtin_cpu_init();
  const bool avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
                    __builtin_cpu_supports("bmi") && __builtin_cpu_supports("bmi2") &&
                    __builtin_cpu_supports("popcnt");
  if (avx2 && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
      __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512vl") &&
      __builtin_cpu_supports("avx512cd"))
    isas.push_back("avx512");
  if (avx2) isas.push_back("avx2");
#endif
  isas.push_back("baseline");
  return isas;
}

// The production choice, made once: the best instruction set this CPU runs.
const std::string& best_isa() {
  static const std::string isa = supported_isas().front();
  return isa;
}

void check_cpu_dtype(const at::Tensor& t) {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble,
                   "bilateral_slice: the native CPU kernel supports float32 and float64, got ",
                   dtype_str(t.scalar_type()), " (use backend='reference' or cast)");
}

void check_isa(const std::string& isa) {
  const auto isas = supported_isas();
  TORCH_CHECK_VALUE(std::find(isas.begin(), isas.end(), isa) != isas.end(), "bilateral_slice: instruction set '",
                    isa, "' is not one this CPU runs with this build (", c10::Join(", ", isas), ")");
}

at::Tensor forward_with(const at::Tensor& grid, const at::Tensor& guide, const at::Tensor& input, int64_t groups,
                        bool has_offset, const std::string& mode, const std::string& isa) {
  const SliceShape s = make_shape(grid, guide, input, groups, has_offset, mode);
  check_cpu_dtype(input);
  auto out = at::empty({s.B, s.Cout, s.H, s.W}, input.options());
  if (s.B == 0) return out;
  const auto grid_cl = channel_last_grid(grid);
  const auto guide_c = guide.contiguous(), input_c = input.contiguous();
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "bilateral_slice_forward_cpu", [&] {
    kernels_for<scalar_t>(isa).forward(s, grid_cl.data_ptr<scalar_t>(), guide_c.data_ptr<scalar_t>(),
                                       input_c.data_ptr<scalar_t>(), out.data_ptr<scalar_t>());
  });
  return out;
}

Grads backward_with(const at::Tensor& grad_output, const at::Tensor& grid, const at::Tensor& guide,
                    const at::Tensor& input, int64_t groups, bool has_offset, const std::string& mode,
                    std::array<bool, 3> output_mask, const std::string& isa) {
  const SliceShape s = make_shape(grid, guide, input, groups, has_offset, mode);
  check_cpu_dtype(input);
  check_grad_output(grad_output, input, s);
  auto [grad_grid, grad_guide, grad_input] = empty_grads(grid, guide, input, output_mask);
  if (s.B == 0) return {grad_grid, grad_guide, grad_input};
  const auto guide_c = guide.contiguous(), input_c = input.contiguous();
  const auto gout_c = grad_output.to(input.scalar_type()).contiguous();
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "bilateral_slice_backward_cpu", [&] {
    const CpuKernels<scalar_t> k = kernels_for<scalar_t>(isa);
    if (output_mask[1] || output_mask[2]) {
      const auto grid_cl = channel_last_grid(grid);
      k.backward_pixels(s, grid_cl.data_ptr<scalar_t>(), guide_c.data_ptr<scalar_t>(), input_c.data_ptr<scalar_t>(),
                        gout_c.data_ptr<scalar_t>(), output_mask[2] ? grad_input.data_ptr<scalar_t>() : nullptr,
                        output_mask[1] ? grad_guide.data_ptr<scalar_t>() : nullptr);
    }
    if (output_mask[0])
      k.backward_grid(s, guide_c.data_ptr<scalar_t>(), input_c.data_ptr<scalar_t>(), gout_c.data_ptr<scalar_t>(),
                      grad_grid.data_ptr<scalar_t>());
  });
  return {grad_grid, grad_guide, grad_input};
}

at::Tensor forward_isa(const at::Tensor& grid, const at::Tensor& guide, const at::Tensor& input, int64_t groups,
                       bool has_offset, const std::string& mode, const std::string& isa) {
  check_isa(isa);
  return forward_with(grid, guide, input, groups, has_offset, mode, isa);
}

Grads backward_isa(const at::Tensor& grad_output, const at::Tensor& grid, const at::Tensor& guide,
                   const at::Tensor& input, int64_t groups, bool has_offset, const std::string& mode,
                   std::array<bool, 3> output_mask, const std::string& isa) {
  check_isa(isa);
  return backward_with(grad_output, grid, guide, input, groups, has_offset, mode, output_mask, isa);
}

}  // namespace

at::Tensor forward_cpu(const at::Tensor& grid, const at::Tensor& guide, const at::Tensor& input,
                       int64_t groups, bool has_offset, const std::string& mode) {
  return forward_with(grid, guide, input, groups, has_offset, mode, best_isa());
}

Grads backward_cpu(const at::Tensor& grad_output, const at::Tensor& grid, const at::Tensor& guide,
                   const at::Tensor& input, int64_t groups, bool has_offset,
                   const std::string& mode, std::array<bool, 3> output_mask) {
  return backward_with(grad_output, grid, guide, input, groups, has_offset, mode, output_mask, best_isa());
}

TORCH_LIBRARY_IMPL(bilateral_slice, CPU, m) {
  m.impl("forward", &forward_cpu);
  m.impl("backward", &backward_cpu);
  m.impl("_forward_cpu_isa", &forward_isa);
  m.impl("_backward_cpu_isa", &backward_isa);
}

TORCH_LIBRARY_IMPL(bilateral_slice, CompositeImplicitAutograd, m) {
  m.impl("_cpu_isas", &supported_isas);
}

}  // namespace bilateral_slice
