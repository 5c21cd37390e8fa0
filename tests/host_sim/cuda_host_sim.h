// Host simulation of the CUDA subset that csrc/bilateral_slice/cuda/*.cu uses, so that the
// kernels' logic (indexing, barriers, shared-memory reuse) is tested on machines without a
// GPU: one std::thread per CUDA thread, blocks one after another, __syncthreads as a
// std::barrier, __syncwarp as a barrier per warp, asynchronous copies that land when waited
// for, shared memory filled with garbage before each block. Timing, lockstep execution and
// memory coherence are not simulated; the GPU suite on the device covers those.
#pragma once
#include <algorithm>
#include <barrier>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <thread>
#include <vector>

#define __global__
#define __device__
#define __host__
#define __forceinline__ inline
#define __launch_bounds__(...)
#define __restrict__ __restrict
#define __align__(n) alignas(n)

struct dim3 {
  unsigned x, y, z;
  dim3(unsigned a = 1, unsigned b = 1, unsigned c = 1) : x(a), y(b), z(c) {}
};
inline thread_local dim3 threadIdx, blockIdx;
inline dim3 blockDim, gridDim;
inline std::barrier<>* sim_block_barrier = nullptr;
inline void __syncthreads() { sim_block_barrier->arrive_and_wait(); }
// A barrier per warp of the block, for __syncwarp.
inline std::unique_ptr<std::barrier<>>* sim_warp_barriers = nullptr;
inline unsigned sim_thread_in_block() { return threadIdx.x + blockDim.x * (threadIdx.y + blockDim.y * threadIdx.z); }
inline void __syncwarp(unsigned = 0xffffffffu) { sim_warp_barriers[sim_thread_in_block() / 32]->arrive_and_wait(); }
// Asynchronous copies (cuda_pipeline.h): a thread's copies wait in committed groups and land
// only when __pipeline_wait_prior(n) leaves n groups pending, so that reading a copy's
// destination before waiting for it reads what was there before.
struct SimCopy {
  void* dst;
  const void* src;
  size_t bytes;
};
inline thread_local std::vector<SimCopy> sim_copies_open;
inline thread_local std::vector<std::vector<SimCopy>> sim_copies_committed;
inline void __pipeline_memcpy_async(void* dst, const void* src, size_t bytes, size_t = 0) {
  // (the GPU faults on a copy not aligned to its size)
  if ((reinterpret_cast<uintptr_t>(dst) | reinterpret_cast<uintptr_t>(src)) % bytes != 0) {
    std::fprintf(stderr, "__pipeline_memcpy_async: %zu-byte copy from %p to %p not aligned\n", bytes, src, dst);
    std::abort();
  }
  sim_copies_open.push_back({dst, src, bytes});
}
inline void __pipeline_commit() {
  sim_copies_committed.push_back(std::move(sim_copies_open));
  sim_copies_open.clear();
}
inline void __pipeline_wait_prior(size_t n) {
  while (sim_copies_committed.size() > n) {
    for (const SimCopy& c : sim_copies_committed.front()) std::memcpy(c.dst, c.src, c.bytes);
    sim_copies_committed.erase(sim_copies_committed.begin());
  }
}
alignas(16) inline unsigned char sim_shared_memory[228 * 1024];  // Hopper's per-SM limit

using cudaError_t = int;
using cudaStream_t = void*;
constexpr cudaError_t cudaSuccess = 0;
enum { cudaFuncAttributeMaxDynamicSharedMemorySize };
inline cudaError_t cudaGetLastError() { return cudaSuccess; }
template <typename F>
cudaError_t cudaFuncSetAttribute(F, int, int) { return cudaSuccess; }

struct float4 { float x, y, z, w; };
struct float2 { float x, y; };
struct __half { float v; };
struct __nv_bfloat16 { float v; };
inline float __half2float(__half h) { return h.v; }
inline float __bfloat162float(__nv_bfloat16 h) { return h.v; }
inline __half __float2half(float f) { return {f}; }
inline __nv_bfloat16 __float2bfloat16(float f) { return {f}; }
template <typename T>
T __ldg(const T* p) { return *p; }
// Arithmetic rounded once per operation, as every product and sum of the simulation is
// (the test builds it with -ffp-contract=off: no fused multiply-adds).
inline float __fmul_rn(float a, float b) { return a * b; }
inline float __fadd_rn(float a, float b) { return a + b; }
inline double __dmul_rn(double a, double b) { return a * b; }
inline double __dadd_rn(double a, double b) { return a + b; }
using std::isfinite;
inline int64_t min(int64_t a, int64_t b) { return a < b ? a : b; }
inline int min(int a, int b) { return a < b ? a : b; }

// kernel<<<grid, block, smem, stream>>>(args...) becomes sim_launch(kernel, grid, block,
// smem, stream, args...).
#ifdef SIM_RECORD_LAUNCHES
#include <cxxabi.h>
#include <dlfcn.h>
// Record mode (host_sim/launches.cpp): print the launch, named by the kernel's symbol
// (the harness is linked with -rdynamic, the kernel file's anonymous namespace made a
// named one), and do not run it.
template <typename F>
void sim_print_launch(F kernel, dim3 grid, dim3 block, size_t smem) {
  Dl_info info{};
  const char* name = "?";
  char* demangled = nullptr;
  if (dladdr(reinterpret_cast<void*>(kernel), &info) && info.dli_sname) {
    int status = 0;
    demangled = abi::__cxa_demangle(info.dli_sname, nullptr, nullptr, &status);
    name = status == 0 && demangled ? demangled : info.dli_sname;
  }
  std::printf("%s | %u %u %u | %u %u %u | %zu\n", name, grid.x, grid.y, grid.z, block.x, block.y, block.z, smem);
  std::free(demangled);
}
#endif

template <typename F, typename... Args>
void sim_launch(F kernel, dim3 grid, dim3 block, size_t smem, cudaStream_t, Args... args) {
#ifdef SIM_RECORD_LAUNCHES
  sim_print_launch(kernel, grid, block, smem);
  return;
#endif
  if (smem > sizeof(sim_shared_memory)) {
    std::fprintf(stderr, "sim_launch: %zu bytes of shared memory asked, more than a GPU has\n", smem);
    std::abort();
  }
  gridDim = grid;
  blockDim = block;
  const unsigned n = block.x * block.y * block.z;
  for (unsigned bz = 0; bz < grid.z; ++bz)
    for (unsigned by = 0; by < grid.y; ++by)
      for (unsigned bx = 0; bx < grid.x; ++bx) {
        std::memset(sim_shared_memory, 0xFF, sizeof(sim_shared_memory));  // NaN as doubles
        std::barrier<> barrier(n);
        sim_block_barrier = &barrier;
        std::vector<std::unique_ptr<std::barrier<>>> warp_barriers;
        for (unsigned w = 0; w < n; w += 32) warp_barriers.push_back(std::make_unique<std::barrier<>>(std::min(32u, n - w)));
        sim_warp_barriers = warp_barriers.data();
        std::vector<std::thread> threads;
        for (unsigned t = 0; t < n; ++t)
          threads.emplace_back([&, t] {
            blockIdx = dim3(bx, by, bz);
            threadIdx = dim3(t % block.x, (t / block.x) % block.y, t / (block.x * block.y));
            kernel(args...);
            barrier.arrive_and_drop();  // a thread that returns leaves the block's barriers
            warp_barriers[t / 32]->arrive_and_drop();
          });
        for (auto& th : threads) th.join();
      }
}
