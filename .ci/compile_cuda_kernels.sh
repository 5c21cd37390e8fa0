#!/usr/bin/env bash
# Compiles the torch-free CUDA kernel files to object files with nvcc, to catch build
# errors on machines without a GPU or a CUDA build of torch. Sources and flags come
# from bilateral_slice/_build_config.py.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v nvcc >/dev/null 2>&1; then
  echo "compile_cuda_kernels: nvcc not found, skipping the CUDA kernel build check"
  exit 0
fi
flags=$(python bilateral_slice/_build_config.py --nvcc-check-flags)
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
for src in $(python bilateral_slice/_build_config.py --cuda-kernel-sources); do
  echo "nvcc -c $flags $src"
  nvcc -c $flags -I csrc "$src" -o "$out/$(basename "$src").o"
done
echo "compile_cuda_kernels: OK"
