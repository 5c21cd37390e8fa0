// kernels_impl.inc for the build's baseline: x86-64 (SSE2), or aarch64's.
#include "kernel_table.h"

#define BS_CPU_ISA baseline
#define BS_CPU_AVX512 0
#define BS_CPU_AVX2 0
#include "kernels_impl.inc"
