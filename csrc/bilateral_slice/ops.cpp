// The operator schemas of bilateral_slice (one home for them) and the Python module
// that carries the build's facts. Implementations: cpu/ and cuda/.
#include <Python.h>
#include <torch/library.h>

#ifndef BILATERAL_SLICE_TORCH_VERSION
#define BILATERAL_SLICE_TORCH_VERSION "unknown"
#endif

TORCH_LIBRARY(bilateral_slice, m) {
  m.def(
      "forward(Tensor grid, Tensor guide, Tensor input, int groups, bool has_offset, "
      "str mode) -> Tensor");
  m.def(
      "backward(Tensor grad_output, Tensor grid, Tensor guide, Tensor input, int groups, "
      "bool has_offset, str mode, bool[3] output_mask) -> (Tensor, Tensor, Tensor)");
  // bilagrid_slice (docs/semantics.md, "bilagrid_slice"): grids (N, 12, L, GH, GW), rgb
  // (B, P, 3), xy (B, P, 2) or empty for the pixel centres of a height x width image,
  // grid_index (B,) int64; its kernels are in csrc/bilagrid/.
  m.def(
      "bilagrid_forward(Tensor grids, Tensor rgb, Tensor xy, Tensor grid_index, int height, "
      "int width) -> Tensor");
  m.def(
      "bilagrid_backward(Tensor grad_output, Tensor grids, Tensor rgb, Tensor xy, Tensor grid_index, "
      "int height, int width, bool[3] output_mask) -> (Tensor, Tensor, Tensor)");
  // Private: the CUDA kernels with the launch plan's tuning choices (cuda::LaunchOptions in
  // cuda/bilateral_slice_kernels.cuh; the defaults 64, 1, True, 2 are the production path),
  // for benchmarks (bench/README.md).
  m.def(
      "_forward_cuda_tuned(Tensor grid, Tensor guide, Tensor input, int groups, bool has_offset, "
      "str mode, int stage_kb, int row_blend, bool grid_prefetch, int grid_blocks_per_sm) -> Tensor");
  m.def(
      "_backward_cuda_tuned(Tensor grad_output, Tensor grid, Tensor guide, Tensor input, int groups, "
      "bool has_offset, str mode, bool[3] output_mask, int stage_kb, int row_blend, bool grid_prefetch, "
      "int grid_blocks_per_sm) -> (Tensor, Tensor, Tensor)");
  // Private: the CPU kernels of one instruction set (cpu/bilateral_slice_cpu.cpp), and
  // those this CPU runs with this build, best first; for tests and benchmarks.
  m.def("_cpu_isas() -> str[]");
  m.def(
      "_forward_cpu_isa(Tensor grid, Tensor guide, Tensor input, int groups, bool has_offset, "
      "str mode, str isa) -> Tensor");
  m.def(
      "_backward_cpu_isa(Tensor grad_output, Tensor grid, Tensor guide, Tensor input, int groups, "
      "bool has_offset, str mode, bool[3] output_mask, str isa) -> (Tensor, Tensor, Tensor)");
}

namespace {

PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C",
                          "Compiled kernels of bilateral_slice; operators live under "
                          "torch.ops.bilateral_slice.",
                          -1, nullptr};

}  // namespace

// Importing bilateral_slice._C loads the library, which registers the operators.
PyMODINIT_FUNC PyInit__C(void) {
  PyObject* module = PyModule_Create(&module_def);
  if (module == nullptr) return nullptr;
  PyModule_AddStringConstant(module, "torch_version", BILATERAL_SLICE_TORCH_VERSION);
#ifdef BILATERAL_SLICE_WITH_CUDA
  PyModule_AddIntConstant(module, "with_cuda", 1);
#else
  PyModule_AddIntConstant(module, "with_cuda", 0);
#endif
  return module;
}
