// The CPU implementation of bilateral_slice's operators: the kernels of kernels_impl.inc, compiled
// for several x86-64 instruction sets, one translation unit each (kernels_<isa>.cpp: in
// one file GCC inlined less in each copy; docs/design.md), and chosen at run time for the
// CPU that loads the library, so that one build (a wheel) runs everywhere and fast where
// it can:
//   avx512    AVX-512 F/BW/DQ/VL/CD with AVX2 and FMA (Skylake-SP and later; 256-bit vectors
//             preferred, as GCC tunes for those CPUs, with the 512-bit block transposes);
//   avx2      AVX2 and FMA (Haswell and later), with 8x8 block transposes;
//   baseline  x86-64 (SSE2), or an aarch64 build's baseline.
// Every path rounds alike: the kernels' multiply-adds are explicit fused ones (std::fma: an
// instruction with FMA, the C library's exact one on the baseline path) and the build sets
// -ffp-contract=off (the compiler fuses nothing else), so all give the same bits
// (tests/test_cpu_dispatch.py checks it through the private ops _forward_cpu_isa /
// _backward_cpu_isa).
#include <torch/library.h>

#include <algorithm>
#include <string>
#include <vector>

#include "../bilateral_slice.h"
#include "kernel_table.h"

namespace bilateral_slice {
namespace {

template <typename T>
cpu::Kernels<T> kernels_for(const std::string& isa) {
#if BS_CPU_X86_CLONES
  if (isa == "avx512") return cpu::avx512::kernels<T>();
  if (isa == "avx2") return cpu::avx2::kernels<T>();
#endif
  TORCH_CHECK_VALUE(isa == "baseline", "bilateral_slice: no CPU kernels for instruction set '", isa, "'");
  return cpu::baseline::kernels<T>();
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
    const cpu::Kernels<scalar_t> k = kernels_for<scalar_t>(isa);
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
