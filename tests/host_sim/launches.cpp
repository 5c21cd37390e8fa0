// Lists the CUDA launches (kernel, grid, block, dynamic shared memory) that the kernel
// file's host code makes for shapes read from stdin, without running them: the host
// evidence that a change to the launch logic keeps every launch of the default path
// (tests/test_cuda_launch_plan.py). One line in per case:
//   dtype B Cg GD GH GW H W Cin groups kin kout has_offset llt     (dtype: f32 f64 f16 bf16)
// and out, per launch, "kernel | grid | block | smem", then "end".
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <string>

#define SIM_RECORD_LAUNCHES
#include "kernels_host.cpp"  // the kernel file, rewritten for the simulation by the test

using namespace bilateral_slice;

template <typename T>
int launches(const SliceShape& s) {
  // The host code reads no data: one aligned dummy buffer stands in for every tensor.
  alignas(16) static unsigned char buffer[256];
  T* p = reinterpret_cast<T*>(buffer);
  using A = cuda::acc_t<T>;
  int err = cuda::channel_last_grid(s, p, p, nullptr);
  err |= cuda::forward(s, p, p, p, p, nullptr);
  err |= cuda::backward_pixels(s, p, p, p, p, p, p, nullptr);
  err |= cuda::backward_grid<T, A>(s, p, p, p, reinterpret_cast<A*>(buffer), p, nullptr);
  return err;
}

int main() {
  std::string dtype;
  SliceShape s;
  int has_offset, llt;
  while (std::cin >> dtype >> s.B >> s.Cg >> s.GD >> s.GH >> s.GW >> s.H >> s.W >> s.Cin >> s.groups >> s.kin >>
         s.kout >> has_offset >> llt) {
    s.has_offset = has_offset != 0;
    s.llt = llt != 0;
    s.K = s.kin + (s.has_offset ? 1 : 0);
    s.Cout = s.groups * s.kout;
    int err = dtype == "f32" ? launches<float>(s)
              : dtype == "f64" ? launches<double>(s)
              : dtype == "f16" ? launches<__half>(s)
              : dtype == "bf16" ? launches<__nv_bfloat16>(s)
                                : 2;
    if (err) return err;
    std::printf("end\n");
  }
  return 0;
}
