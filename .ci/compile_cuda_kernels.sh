#!/usr/bin/env bash
# Compiles the torch-free CUDA kernel files to object files with nvcc, to catch build
# errors on machines without a GPU or a CUDA build of torch, and checks that the build's
# flags put PTX in the fat binary. Sources and flags come
# from bilateral_slice/_build_config.py.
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
echo "compile_cuda_kernels: OK"
