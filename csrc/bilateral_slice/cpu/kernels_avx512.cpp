// kernels_impl.inc for AVX-512 F/BW/DQ/VL/CD with AVX2 and FMA (Skylake-SP and later), 256-bit
// vectors preferred (as GCC tunes for those CPUs) with the 512-bit block transposes.
#include "kernel_table.h"

#if BS_CPU_X86_CLONES
#pragma GCC push_options
// (GCC 12's AVX-512 intrinsics warn of their own placeholder operands.)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#pragma GCC target("avx512f,avx512bw,avx512dq,avx512vl,avx512cd,avx2,fma,bmi,bmi2,lzcnt,popcnt,prefer-vector-width=256")
#define BS_CPU_ISA avx512
#define BS_CPU_AVX512 1
#define BS_CPU_AVX2 0
#include "kernels_impl.inc"
#pragma GCC diagnostic pop
#pragma GCC pop_options
#endif
