// What the CPU kernels' translation units share: the table of one instruction set's
// kernels, the instruction sets this build compiles (kernels_avx512.cpp, kernels_avx2.cpp,
// kernels_baseline.cpp, one translation unit each), and every header kernels_impl.inc uses.
// Those headers are included here, before any #pragma GCC target region, so that none of
// their inline code is compiled for an instruction set the CPU may lack.
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "../geometry.h"

#if defined(__GNUC__) && defined(__x86_64__)
#include <immintrin.h>
#define BS_CPU_X86_CLONES 1
#else
#define BS_CPU_X86_CLONES 0
#endif

namespace bilateral_slice {
namespace cpu {

// One instruction set's kernels for element type T.
template <typename T>
struct Kernels {
  void (*forward)(const SliceShape&, const T*, const T*, const T*, T*);
  void (*backward_pixels)(const SliceShape&, const T*, const T*, const T*, const T*, T*, T*);
  void (*backward_grid)(const SliceShape&, const T*, const T*, const T*, T*);
};

// Each defined, for float and double, at the end of kernels_impl.inc in its ISA's unit.
#if BS_CPU_X86_CLONES
namespace avx512 {
template <typename T>
Kernels<T> kernels();
}
namespace avx2 {
template <typename T>
Kernels<T> kernels();
}
#endif
namespace baseline {
template <typename T>
Kernels<T> kernels();
}

}  // namespace cpu
}  // namespace bilateral_slice
