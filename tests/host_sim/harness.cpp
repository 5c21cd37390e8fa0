// Runs the CUDA kernels (forward, backward_pixels, backward_grid) on the host simulation
// in float64. Inputs and outputs are raw float64 files in the working directory:
// grid, guide, input, grad_out in; out, grad_input, grad_guide, grad_grid out.
// Arguments: B Cg GD GH GW H W Cin groups kin kout has_offset llt
#include <cstdio>
#include <cstdlib>
#include <string>

#include "kernels_host.cpp"  // the kernel file, rewritten for the simulation by the test

using namespace bilateral_slice;

static std::vector<double> load(const char* name, size_t count) {
  std::vector<double> v(count);
  FILE* f = std::fopen(name, "rb");
  if (!f || std::fread(v.data(), sizeof(double), count, f) != count) std::exit(2);
  std::fclose(f);
  return v;
}

static void save(const char* name, const std::vector<double>& v) {
  FILE* f = std::fopen(name, "wb");
  std::fwrite(v.data(), sizeof(double), v.size(), f);
  std::fclose(f);
}

// The launch options (cuda::LaunchOptions) from the harness's environment, set by the
// test: HARNESS_ROW_BLEND, HARNESS_GRID_PREFETCH; unset: the defaults.
static cuda::LaunchOptions options() {
  cuda::LaunchOptions opt;
  if (const char* v = std::getenv("HARNESS_ROW_BLEND")) opt.row_blend = std::atoi(v);
  if (const char* v = std::getenv("HARNESS_GRID_PREFETCH")) opt.grid_prefetch = std::atoi(v) != 0;
  return opt;
}

int main(int argc, char** argv) {
  if (argc != 14) return 2;
  const cuda::LaunchOptions opt = options();
  SliceShape s;
  int64_t* fields[] = {&s.B, &s.Cg, &s.GD, &s.GH, &s.GW, &s.H, &s.W, &s.Cin, &s.groups, &s.kin, &s.kout};
  for (int i = 0; i < 11; ++i) *fields[i] = std::atoll(argv[1 + i]);
  s.has_offset = std::atoi(argv[12]) != 0;
  s.llt = std::atoi(argv[13]) != 0;
  s.K = s.kin + (s.has_offset ? 1 : 0);
  s.Cout = s.groups * s.kout;
  const size_t cells = s.B * s.Cg * s.GD * s.GH * s.GW, pixels = s.B * s.H * s.W;
  const auto grid = load("grid", cells), guide = load("guide", pixels);
  const auto input = load("input", pixels * s.Cin), grad_out = load("grad_out", pixels * s.Cout);
  const double nan = std::nan("");
  std::vector<double> grid_cl(cells, nan), out(pixels * s.Cout, nan), grad_input(pixels * s.Cin, nan),
      grad_guide(pixels, nan), grad_grid(cells, nan);
  std::vector<double> work(cuda::backward_grid_workspace<double>(s), nan);
  int err = cuda::channel_last_grid(s, grid.data(), grid_cl.data(), nullptr);
  err |= cuda::forward(s, grid_cl.data(), guide.data(), input.data(), out.data(), nullptr, opt);
  err |= cuda::backward_pixels(s, grid_cl.data(), guide.data(), input.data(), grad_out.data(),
                               grad_input.data(), grad_guide.data(), nullptr, opt);
  err |= cuda::backward_grid<double, double>(s, guide.data(), input.data(), grad_out.data(), work.data(),
                                             grad_grid.data(), nullptr, opt);
  save("out", out);
  save("grad_input", grad_input);
  save("grad_guide", grad_guide);
  save("grad_grid", grad_grid);
  return err;
}
