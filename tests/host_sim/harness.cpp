// Runs the CUDA kernels (forward, backward_pixels, backward_grid) on the host simulation
// in float64 or float32. Inputs and outputs are raw files of that dtype in the working
// directory: grid, guide, input, grad_out in; out, grad_input, grad_guide, grad_grid out.
// Arguments: B Cg GD GH GW H W Cin groups kin kout has_offset llt [f64|f32]
#include <cstdio>
#include <cstdlib>
#include <string>

#include "kernels_host.cpp"  // the kernel file, rewritten for the simulation by the test

using namespace bilateral_slice;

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

// The launch options (cuda::LaunchOptions) from the harness's environment, set by the
// test: HARNESS_ROW_BLEND, HARNESS_GRID_PREFETCH; unset: the defaults.
static cuda::LaunchOptions options() {
  cuda::LaunchOptions opt;
  if (const char* v = std::getenv("HARNESS_ROW_BLEND")) opt.row_blend = std::atoi(v);
  if (const char* v = std::getenv("HARNESS_GRID_PREFETCH")) opt.grid_prefetch = std::atoi(v) != 0;
  return opt;
}

template <typename T>
static int run(const SliceShape& s, const cuda::LaunchOptions& opt) {
  const size_t cells = s.B * s.Cg * s.GD * s.GH * s.GW, pixels = s.B * s.H * s.W;
  const auto grid = load<T>("grid", cells), guide = load<T>("guide", pixels);
  const auto input = load<T>("input", pixels * s.Cin), grad_out = load<T>("grad_out", pixels * s.Cout);
  const T nan = std::nan("");  // what an element left unwritten reads
  std::vector<T> grid_cl(cells, nan), out(pixels * s.Cout, nan), grad_input(pixels * s.Cin, nan),
      grad_guide(pixels, nan), grad_grid(cells, nan);
  std::vector<T> work(cuda::backward_grid_workspace<T>(s), nan);
  int err = cuda::channel_last_grid(s, grid.data(), grid_cl.data(), nullptr);
  err |= cuda::forward(s, grid_cl.data(), guide.data(), input.data(), out.data(), nullptr, opt);
  err |= cuda::backward_pixels(s, grid_cl.data(), guide.data(), input.data(), grad_out.data(),
                               grad_input.data(), grad_guide.data(), nullptr, opt);
  err |= cuda::backward_grid<T, T>(s, guide.data(), input.data(), grad_out.data(), work.data(),
                                   grad_grid.data(), nullptr, opt);
  save("out", out);
  save("grad_input", grad_input);
  save("grad_guide", grad_guide);
  save("grad_grid", grad_grid);
  return err;
}

int main(int argc, char** argv) {
  if (argc != 14 && argc != 15) return 2;
  const std::string dtype = argc == 15 ? argv[14] : "f64";
  if (dtype != "f64" && dtype != "f32") return 2;
  const cuda::LaunchOptions opt = options();
  SliceShape s;
  int64_t* fields[] = {&s.B, &s.Cg, &s.GD, &s.GH, &s.GW, &s.H, &s.W, &s.Cin, &s.groups, &s.kin, &s.kout};
  for (int i = 0; i < 11; ++i) *fields[i] = std::atoll(argv[1 + i]);
  s.has_offset = std::atoi(argv[12]) != 0;
  s.llt = std::atoi(argv[13]) != 0;
  s.K = s.kin + (s.has_offset ? 1 : 0);
  s.Cout = s.groups * s.kout;
  return dtype == "f32" ? run<float>(s, opt) : run<double>(s, opt);
}
