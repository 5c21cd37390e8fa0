#!/usr/bin/env bash
# Everything that waits for a card, in one run on a CUDA machine, most valuable first. Each
# step writes its results under --out as soon as they exist, so a run cut short keeps what it
# had; a step that fails is noted in gpu_run.md and the next one runs.
#   bash bench/gpu.sh [--out DIR] [--steps build,tests,identity,floors,op,bilagrid,evaluate,register,train,real] [--carry DIR]
#        [--archive FILE.tar.gz] [--resume] [--dry-run]
# --archive: after every step, the whole --out folder as one archive (where only a few files
#   may come back from the machine).
# --resume: --out holds an earlier call's results (its archive unpacked, carried with the tree):
#   the steps that call finished on the same tree are skipped, the rest run (build always runs:
#   every call gets a fresh machine). Two calls of under 9 minutes cover all the steps.
# --dry-run (any machine): lists the commands each step would run, in gpu_run.md, running none.
# The carry folder is what bench/gpu_prepare.sh made on a CPU machine (the baselines, the
# frames, fused-bilagrid's source); its manifest names the commits.
#   build     this tree for the card in use (pip -e), the op baseline's build beside it and
#             fused-bilagrid, in parallel
#   tests     the CUDA tests with BILATERAL_SLICE_REQUIRE=native: tests_cuda.md
#   identity  the native op's bits, baseline build against this one: identity_cuda.md
#   floors    bench floors --device cuda (fp32 GEMM, copy, fma): floors_cuda.md, which the op
#             and bilagrid tables below divide by (their x floor column)
#   op        bench op --compile-reference with the baseline's rows and fused-bilagrid's: op_cuda.md
#   bilagrid  bench bilagrid --device cuda (native CUDA, Warp, lib_bilagrid's formula and
#             fused-bilagrid): bilagrid_cuda.md
#   evaluate  bench evaluate against the evaluate baseline's gave: evaluate_cuda.md
#   register  bench register --methods gave on the carried frames (pairs/s): register_cuda.md
#   train     bench train (--curve-steps 300, --profile) against the train baseline's gave:
#             train_cuda.md, train_cuda_loss.png, train_cuda_profile.md
#   real      gave.train --config configs/gave_real.toml at 128x128 on the scenes that
#             gpu_prepare.sh --scenes carried (REAL_STEPS steps, default 3000, within
#             REAL_SECONDS, default 300): the run folder (checkpoints, curve.png) in gave_real/
set -uo pipefail
cd "$(dirname "$0")/.."
clone=$(pwd)
out="" carry=.device_carry steps=build,tests,identity,floors,op,bilagrid,evaluate,register,train,real dry=0 archive="" resume=0
usage="usage: bash bench/gpu.sh [--out DIR] [--steps build,tests,identity,floors,op,bilagrid,evaluate,register,train,real] [--carry DIR] [--archive FILE] [--resume] [--dry-run]"
while [ $# -gt 0 ]; do
  [ "$1" = --dry-run ] && { dry=1; shift; continue; }
  [ "$1" = --resume ] && { resume=1; shift; continue; }
  [ $# -ge 2 ] || { echo "$usage" >&2; exit 2; }
  case "$1" in
    --out) out="$2" ;;
    --steps) steps="$2" ;;
    --carry) carry="$2" ;;
    --archive) archive="$2" ;;
    *) echo "$usage" >&2; exit 2 ;;
  esac
  shift 2
done
for s in ${steps//,/ }; do
  case "$s" in build|tests|identity|floors|op|bilagrid|evaluate|register|train|real) ;; *) echo "gpu.sh: --steps: unknown step $s" >&2; exit 2 ;; esac
done
[ -f "$carry/manifest.sh" ] || { echo "gpu.sh: no $carry/manifest.sh: run bash bench/gpu_prepare.sh first" >&2; exit 2; }
source "$carry/manifest.sh"
carry=$(cd "$carry" && pwd)
if [ $dry = 1 ]; then
  arch=90 card="(dry run)"
  out=${out:-$(mktemp -d)}
else
  arch=$(python -c "import torch; m, n = torch.cuda.get_device_capability(); print(f'{m}{n}')") ||
    { echo "gpu.sh: torch sees no CUDA device" >&2; exit 1; }
  card=$(python -c "import torch; print(torch.cuda.get_device_name())")
  out=${out:-bench/results/$(echo "$card" | sed -E 's/[^A-Za-z0-9._-]+/-/g; s/^-+|-+$//g')}
fi
export BILATERAL_SLICE_CUDA_ARCHS=$arch MAX_JOBS=${MAX_JOBS:-16} PYTHONUNBUFFERED=1
mkdir -p "$out" && out=$(cd "$out" && pwd)
frames="$carry/$FRAMES"
fused_path=${FUSED_BILAGRID:+$carry/fused-bilagrid}
export out carry fused_path  # read by build_all in its own bash (run_step)
# A step is done once it ran to its end (whatever its tests or rows said); --resume skips those
# that an earlier call finished on this same tree, and the build, which every machine needs.
done_before() { [ $resume = 1 ] && [ "$1" != build ] && grep -q "^| $1 | done on $COMMIT |" "$out/gpu_run.md" 2>/dev/null; }
wants() { [[ ",$steps," == *",$1,"* ]] && ! done_before "$1"; }
finished() { [ $dry = 1 ] || log "$1" "done on $COMMIT" "-"; }
log() {
  echo "| $1 | $2 | $3 |" >> "$out/gpu_run.md"; echo "[gpu.sh] $1: $2 ($3)" >&2
  if [ -n "$archive" ]; then  # written whole, then renamed: a run cut short leaves the last one
    tar -czf "$archive.tmp" -C "$(dirname "$out")" "$(basename "$out")" && mv "$archive.tmp" "$archive"
  fi
}
run_step() {  # run_step NAME SECONDS COMMAND...: timed, limited, logged
  local name=$1 limit=$2 t0=$SECONDS rc
  shift 2
  if [ $dry = 1 ]; then log "$name" "would run: (in $(pwd)) $*" "limit $limit s"; return 0; fi
  if [ "$(type -t "$1")" = function ]; then  # timeout runs programs: a function goes in a child bash
    timeout "$limit" bash -c "$(declare -f "$1"); $(printf '%q ' "$@")" > "$out/$name.log" 2>&1
  else
    timeout "$limit" "$@" > "$out/$name.log" 2>&1
  fi
  rc=$?
  log "$name" "$([ $rc = 0 ] && echo ok || ([ $rc = 124 ] && echo "cut at ${limit} s" || echo "failed, exit $rc"))" "$((SECONDS - t0)) s"
  return $rc
}
if [ $resume = 1 ] && [ -f "$out/gpu_run.md" ]; then
  echo "| resume | $(date -u +%Y-%m-%dT%H:%MZ) on $card, tree $COMMIT | - |" >> "$out/gpu_run.md"
else
  { echo "# bench/gpu.sh on $card, $(date -u +%Y-%m-%dT%H:%MZ)"; echo
    echo "Tree $COMMIT; op baseline $OP_BASELINE, evaluate baseline $EVALUATE_BASELINE, train baseline $TRAIN_BASELINE, fused-bilagrid ${FUSED_BILAGRID:-absent}."; echo
    echo "| step | outcome | wall |"; echo "|---|---|---|"; } > "$out/gpu_run.md"
fi
[ $dry = 1 ] || nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv > "$out/nvidia-smi.txt" 2>&1

build_all() {
  python -m pip install -q --no-build-isolation --no-deps -e . > "$out/build_this.log" 2>&1 &
  local this=$!
  (cd "$carry/op-baseline" && python setup.py -q build_ext --inplace) > "$out/build_baseline.log" 2>&1 &
  local base=$!
  if [ -n "$fused_path" ]; then
    (cd "$fused_path" && python setup.py -q build_ext --inplace) > "$out/build_fused_bilagrid.log" 2>&1 || echo "fused-bilagrid did not build (its rows are left out)" >&2 &
  fi
  wait $base || echo "the baseline build failed" >&2
  wait $this
  local rc=$?
  wait
  python -c "import bilateral_slice._extension as e; assert e.HAS_CUDA, e.UNAVAILABLE_REASON" || return 1
  return $rc
}

wants build && { run_step build 300 build_all || { echo "gpu.sh: this tree did not build (see $out/build_this.log)" >&2; exit 1; }; }

if wants tests; then
  BENCH_COMMIT=$COMMIT BILATERAL_SLICE_REQUIRE=native run_step tests 240 \
    python -m pytest -q -p no:cacheprovider tests -k "(cuda or nonfinite) and not on_host" --junitxml "$out/tests_cuda.xml"
  [ $dry = 1 ] || python -m bench.junit "$out/tests_cuda.xml" --out "$out/tests_cuda.md" --commit "$COMMIT" > /dev/null
  finished tests
fi

if wants identity; then
  BENCH_COMMIT=$COMMIT run_step identity_this 270 python -m bench identity --device cuda --out "$out/identity_this.json"
  (cd "$carry/op-baseline" && BENCH_COMMIT=$OP_BASELINE PYTHONPATH="$clone" run_step identity_baseline 270 \
    python -m bench identity --device cuda --out "$out/identity_baseline.json")
  if [ $dry = 0 ]; then
    python -m bench identity --compare "$out/identity_baseline.json" "$out/identity_this.json" \
      --labels "$OP_BASELINE,$COMMIT" --markdown "$out/identity_cuda.md" > /dev/null
    log identity "$(sed -n 5p "$out/identity_cuda.md")" "-"
  fi
  finished identity
fi

if wants floors; then
  BENCH_COMMIT=$COMMIT run_step floors 120 python -m bench floors --device cuda --out "$out"
  finished floors
fi

if wants op; then
  (cd "$carry/op-baseline" && BENCH_COMMIT=$OP_BASELINE PYTHONPATH="$clone" run_step op_baseline 150 \
    python -m bench op --device cuda --backends native --out "$out/op-baseline")
  baseline_args=()
  [ $dry = 1 ] || [ -f "$out/op-baseline/op_cuda.json" ] && baseline_args=(--baseline "$out/op-baseline/op_cuda.json" --baseline-label "$OP_BASELINE")
  BENCH_COMMIT=$COMMIT PYTHONPATH="${fused_path:+$fused_path:}${PYTHONPATH:-}" run_step op 240 \
    python -m bench op --device cuda --compile-reference "${baseline_args[@]}" --out "$out"
  finished op
fi

if wants bilagrid; then
  BENCH_COMMIT=$COMMIT PYTHONPATH="${fused_path:+$fused_path:}${PYTHONPATH:-}" run_step bilagrid 240 \
    python -m bench bilagrid --device cuda --out "$out"
  finished bilagrid
fi

if wants evaluate; then
  (cd "$carry/evaluate-baseline" && BENCH_COMMIT=$EVALUATE_BASELINE PYTHONPATH="$clone" run_step evaluate_baseline 150 \
    python -m bench evaluate --device cuda --root "$frames" --checkpoint "$clone/results/comparison-gpu-128px/gave_7scenes_seed0_fp16.pt" --out "$out/evaluate-baseline")
  baseline_args=()
  [ $dry = 1 ] || [ -f "$out/evaluate-baseline/evaluate_cuda.json" ] &&
    baseline_args=(--baseline "$out/evaluate-baseline/evaluate_cuda.json" --baseline-label "$EVALUATE_BASELINE")
  BENCH_COMMIT=$COMMIT run_step evaluate 150 python -m bench evaluate --device cuda --root "$frames" \
    "${baseline_args[@]}" --out "$out"
  finished evaluate
fi

if wants register; then
  BENCH_COMMIT=$COMMIT run_step register 150 python -m bench register --device cuda --root "$frames" --methods gave --repeat 30 \
    --out "$out"
  finished register
fi

if wants train; then
  (cd "$carry/train-baseline" && BENCH_COMMIT=$TRAIN_BASELINE PYTHONPATH="$clone" run_step train_baseline 240 \
    python -m bench train --device cuda --root "$frames" --curve-steps 300 --out "$out/train-baseline")
  baseline_args=()
  [ $dry = 1 ] || [ -f "$out/train-baseline/train_cuda.json" ] &&
    baseline_args=(--baseline "$out/train-baseline/train_cuda.json" --baseline-label "$TRAIN_BASELINE")
  BENCH_COMMIT=$COMMIT run_step train 300 python -m bench train --device cuda --root "$frames" --curve-steps 300 \
    --profile "${baseline_args[@]}" --out "$out"
  finished train
fi
if wants real; then
  if [ -z "${SCENES:-}" ]; then
    log real "skipped: no scenes carried (bash bench/gpu_prepare.sh --scenes)" "-"
  else
    # the config's roots are ../shared/data/<scene> beside the clone: the carried copies there
    data=$(dirname "$clone")/shared/data
    [ -e "$data" ] || [ $dry = 1 ] || { mkdir -p "$(dirname "$data")" && ln -s "$carry/$SCENES" "$data"; }
    BENCH_COMMIT=$COMMIT run_step real "${REAL_SECONDS:-300}" python -m gave.train --config configs/gave_real.toml \
      --size 128 --device cuda --workers 8 --curve-every 250 --steps "${REAL_STEPS:-3000}" --out "$out/gave_real"
  fi
  finished real
fi
log all "done" "${SECONDS} s"
cat "$out/gpu_run.md"
