#!/usr/bin/env bash
# Compiles the torch-free CUDA kernel files to object files with nvcc, to catch build
# errors on machines without a GPU or a CUDA build of torch, checks that the build's
# flags put PTX in the fat binary, and checks the launchers' syntax against torch's
# headers. Sources and flags come from bilateral_slice/_build_config.py.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v nvcc >/dev/null 2>&1; then
  echo "compile_cuda_kernels: nvcc not found, skipping the CUDA kernel build check"
  exit 0
fi
flags=$(python bilateral_slice/_build_config.py --nvcc-check-flags)
build_flags=$(python bilateral_slice/_build_config.py --nvcc-flags)
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
for src in $(python bilateral_slice/_build_config.py --cuda-kernel-sources); do
  echo "nvcc -c $flags $src"
  nvcc -c $flags -I csrc "$src" -o "$out/$(basename "$src").o"
  # The build's flags must embed PTX (newer cards JIT it): nvcc's plan shows each fatbin image.
  images=$(nvcc -dryrun -c $build_flags -I csrc "$src" -o "$out/plan.o" 2>&1 | grep -o "kind=[a-z]*,sm=[0-9]*" | sort -u | tr '\n' ' ')
  echo "fatbin images with the build's flags: $images"
  case "$images" in *kind=ptx*) ;; *) echo "compile_cuda_kernels: the build's flags embed no PTX"; exit 1;; esac
done
# The torch-facing launchers: g++ -fsyntax-only against this torch's headers (a CPU wheel
# carries c10/cuda but not the CMake-generated macros header: an empty one stands in) and
# the toolkit's, as the CUDA build compiles them.
# nvcc names its own include directory (nvcc may be a wrapper script outside the toolkit)
cuda_include=$(nvcc -dryrun -c -x cu /dev/null -o /dev/null 2>&1 | sed -n 's/^#\$ INCLUDES="-I\([^"]*\)".*/\1/p' | head -1)
torch_includes=$(python -c "from torch.utils import cpp_extension as c; print(' '.join('-I' + p for p in c.include_paths()))")
python_include=$(python -c "import sysconfig; print(sysconfig.get_paths()['include'])")
mkdir -p "$out/shim/c10/cuda/impl"
echo "#pragma once" > "$out/shim/c10/cuda/impl/cuda_cmake_macros.h"
for src in $(python bilateral_slice/_build_config.py --cuda-launcher-sources); do
  echo "g++ -fsyntax-only $src"
  g++ -std=c++17 -fsyntax-only -w $torch_includes -I"$python_include" -I"$out/shim" -I"$cuda_include" \
    -DBILATERAL_SLICE_WITH_CUDA "$src"
done
echo "compile_cuda_kernels: OK"
