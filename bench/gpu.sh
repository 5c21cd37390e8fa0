#!/usr/bin/env bash
# The GPU side of the project on a CUDA machine: build the extension for the card in use,
# run the CUDA tests, then the op benchmark (and, with --train, a short training run whose
# throughput lands beside it). Results go to bench/results/<card>/ unless --out says where.
#   bash bench/gpu.sh [--no-tests] [--no-bench] [--train] [--out DIR]
set -uo pipefail
cd "$(dirname "$0")/.."
run_tests=1 run_bench=1 run_train=0 out=""
while [ $# -gt 0 ]; do
  case "$1" in
    --no-tests) run_tests=0 ;;
    --no-bench) run_bench=0 ;;
    --train) run_train=1 ;;
    --out) out="$2"; shift ;;
    *) echo "usage: bash bench/gpu.sh [--no-tests] [--no-bench] [--train] [--out DIR]" >&2; exit 2 ;;
  esac
  shift
done
arch=$(python -c "import torch; m, n = torch.cuda.get_device_capability(); print(f'{m}{n}')") || exit 1
export BILATERAL_SLICE_CUDA_ARCHS=${BILATERAL_SLICE_CUDA_ARCHS:-$arch}
python -m pip install -q --no-build-isolation --no-deps -e . || exit 1
out=${out:-$(python -c "from bench import system; import torch; print('bench/results/' + system.machine_slug(system.describe(torch.device('cuda'))))")}
mkdir -p "$out"
if [ $run_tests = 1 ]; then
  BILATERAL_SLICE_REQUIRE=native python -m pytest -q tests -k "cuda or nonfinite" 2>&1 | tee "$out/tests_summary.txt" | tail -5
fi
if [ $run_bench = 1 ]; then
  python -m bench op --device cuda --compile-reference --out "$out"
fi
if [ $run_train = 1 ]; then
  run=$(mktemp -d)
  python -m gave.train --device cuda --steps 100 --out "$run/train" 2>&1 | tee "$out/train_smoke.log" | tail -3
  rm -rf "$run"
fi
