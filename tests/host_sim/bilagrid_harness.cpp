// Runs bilagrid_slice's CUDA kernels (csrc/bilagrid/cuda/bilagrid_kernels.cu) on the host
// simulation, as the launcher (bilagrid_cuda.cpp) calls them. Inputs and outputs are raw
// files in the working directory, of the dtype named by the first argument: grids (N, 12,
// L, GH, GW), index (B,) int64, rgb (B, P, 3), xy (B, P, 2; absent for the centres),
// grad_out (B, P, 3) in; out, grad_rgb, grad_xy, grad_grids out. Prints the grid
// gradient's plan: "run R runs_per_image K runs M shared S". A grid_index out of range
// fails the device-side assert (here: abort, its message on stderr).
// Arguments: f32|f64 N L GH GW B P H W centres shared_limit
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>

#include "kernels_host.cpp"  // the kernel file, rewritten for the simulation by the test

using namespace bilateral_slice::bilagrid;

template <typename T>
static std::vector<T> load(const char* name, size_t count) {
  std::vector<T> v(count);
  FILE* f = std::fopen(name, "rb");
  if (!f || std::fread(v.data(), sizeof(T), count, f) != count) std::exit(2);
  std::fclose(f);
  return v;
}

template <typename T>
static void save(const char* name, const std::vector<T>& v) {
  FILE* f = std::fopen(name, "wb");
  std::fwrite(v.data(), sizeof(T), v.size(), f);
  std::fclose(f);
}

template <typename T>
static int run(const Shape& s, int64_t shared_limit) {
  const size_t cellsC = s.cells() * kCoefs, pixels = s.B * s.P;
  const auto grids = load<T>("grids", s.N * cellsC);
  const auto index = load<int64_t>("index", s.B);
  const auto rgb = load<T>("rgb", pixels * 3), grad_out = load<T>("grad_out", pixels * 3);
  const auto xy = s.centres ? std::vector<T>() : load<T>("xy", pixels * 2);
  const T nan = T(std::nan(""));
  std::vector<T> gridT(s.B * cellsC, nan), out(pixels * 3, nan), grad_rgb(pixels * 3, nan),
      grad_xy(pixels * 2, nan), grad_grids(s.N * cellsC, nan);
  const T* xy_p = s.centres ? nullptr : xy.data();
  int err = cuda::gather_grids(s, grids.data(), index.data(), gridT.data(), nullptr);
  err |= cuda::forward(s, gridT.data(), rgb.data(), xy_p, out.data(), nullptr);
  err |= cuda::backward_pixels(s, gridT.data(), rgb.data(), xy_p, grad_out.data(), grad_rgb.data(),
                               s.centres ? nullptr : grad_xy.data(), nullptr);
  const cuda::GridGradPlan plan = cuda::plan_grid_gradient(s, sizeof(T), shared_limit);
  std::vector<T> work(cuda::grid_gradient_workspace(s, plan), nan);
  err |= cuda::backward_grid(s, plan, index.data(), rgb.data(), xy_p, grad_out.data(), work.data(), grad_grids.data(),
                             nullptr);
  std::printf("run %lld runs_per_image %lld runs %lld shared %d\n", (long long)plan.run,
              (long long)plan.runs_per_image, (long long)plan.runs, int(plan.shared));
  save("out", out);
  save("grad_rgb", grad_rgb);
  save("grad_xy", grad_xy);
  save("grad_grids", grad_grids);
  return err;
}

int main(int argc, char** argv) {
  if (argc != 12) return 2;
  int64_t v[10];
  for (int i = 0; i < 10; ++i) v[i] = std::atoll(argv[2 + i]);
  const Shape s{v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8] != 0};
  const int64_t shared_limit = v[9];
  return std::strcmp(argv[1], "f32") == 0 ? run<float>(s, shared_limit) : run<double>(s, shared_limit);
}
