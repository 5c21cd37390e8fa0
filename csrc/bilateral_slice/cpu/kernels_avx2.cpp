// kernels_impl.inc for AVX2 and FMA (Haswell, Zen and later).
#include "kernel_table.h"

#if BS_CPU_X86_CLONES
#pragma GCC push_options
#pragma GCC target("avx2,fma,bmi,bmi2,lzcnt,popcnt")
#define BS_CPU_ISA avx2
#define BS_CPU_AVX512 0
#define BS_CPU_AVX2 1
#include "kernels_impl.inc"
#pragma GCC pop_options
#endif
