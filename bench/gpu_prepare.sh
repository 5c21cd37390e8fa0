#!/usr/bin/env bash
# On a CPU machine, before a GPU run: gathers what bench/gpu.sh needs into one folder that
# travels with the tree to the card (git ignores it): the baselines' trees, fused-bilagrid's
# source and the shared 7-Scenes frames. Nothing here needs a GPU.
#   bash bench/gpu_prepare.sh [--carry DIR] [--op-baseline COMMIT] [--evaluate-baseline COMMIT]
#        [--train-baseline COMMIT] [--frames DIR] [--fused-bilagrid GIT_DIR] [--scenes DIR,DIR,...]
# --op-baseline: the build the op's bit identity and table compare with (default: HEAD, the
#   previous main when the tree holds kernel changes); --evaluate-baseline and
#   --train-baseline: the gave of bench evaluate's and bench train's baseline rows (defaults:
#   18f6a5b and af89881, the issues' references); --frames: a 3DMatch-layout sequence
#   (default: ../shared/data/7scenes-redkitchen beside the clone); --fused-bilagrid: a git
#   directory of github.com/harry7557558/fused-bilagrid (optional: its rows are left out
#   without it); --scenes: RGB-D scene folders for gpu.sh's real step (configs/gave_real.toml's
#   ../shared/data/<scene>), carried beside the frames (optional: the step is skipped without them).
set -euo pipefail
cd "$(dirname "$0")/.."
carry=.device_carry op_base=HEAD eval_base=18f6a5b train_base=af89881
frames=../shared/data/7scenes-redkitchen fused="" scenes=""
usage="usage: bash bench/gpu_prepare.sh [--carry DIR] [--op-baseline C] [--evaluate-baseline C] [--train-baseline C] [--frames DIR] [--fused-bilagrid GIT_DIR] [--scenes DIR,...]"
while [ $# -gt 0 ]; do
  [ $# -ge 2 ] || { echo "$usage" >&2; exit 2; }
  case "$1" in
    --carry) carry="$2" ;;
    --op-baseline) op_base="$2" ;;
    --evaluate-baseline) eval_base="$2" ;;
    --train-baseline) train_base="$2" ;;
    --frames) frames="$2" ;;
    --fused-bilagrid) fused="$2" ;;
    --scenes) scenes="$2" ;;
    *) echo "$usage" >&2; exit 2 ;;
  esac
  shift 2
done
for c in "$op_base" "$eval_base" "$train_base"; do
  git rev-parse --verify -q "$c^{commit}" >/dev/null || { echo "gpu_prepare: no commit $c here" >&2; exit 2; }
done
[ -d "$frames" ] || { echo "gpu_prepare: --frames: no folder $frames" >&2; exit 2; }
for d in ${scenes//,/ }; do [ -d "$d" ] || { echo "gpu_prepare: --scenes: no folder $d" >&2; exit 2; }; done
[ -z "$fused" ] || git --git-dir "$fused" rev-parse -q --verify HEAD >/dev/null ||
  { echo "gpu_prepare: --fused-bilagrid: $fused is not a git directory" >&2; exit 2; }
case "$(realpath -m "$carry")/" in  # inside the clone it must be ignored (it is never committed)
  "$(pwd)"/*) git check-ignore -q "$carry/x" ||
    { echo "gpu_prepare: --carry: git does not ignore $carry (it must never be committed)" >&2; exit 2; } ;;
esac

tmp="$carry.tmp-$$"
rm -rf "$tmp"
mkdir -p "$tmp/op-baseline" "$tmp/evaluate-baseline" "$tmp/train-baseline" "$tmp/frames"
trap 'rm -rf "$tmp"' EXIT
# The op's baseline: the extension's sources and package, built there in the GPU run.
parts=$(git ls-tree --name-only "$op_base" csrc bilateral_slice setup.py pyproject.toml MANIFEST.in)
git archive "$op_base" $parts | tar -x -C "$tmp/op-baseline"
# The other baselines: their gave only (bench and bilateral_slice come from this clone).
git archive "$eval_base" gave | tar -x -C "$tmp/evaluate-baseline"
git archive "$train_base" gave | tar -x -C "$tmp/train-baseline"
# This clone's bench parses its options with the baseline's gave.config: what it reads of that
# module and an older one lacks is added to the baseline's copy (the copy only, never committed).
for d in evaluate-baseline train-baseline; do
  config="$tmp/$d/gave/config.py"
  # check_frames was _check_frames before 87c8674
  grep -q "^def check_frames" "$config" || echo "check_frames = _check_frames" >> "$config"
  # check_device came with 291ec3a (the same rule as today's)
  grep -q "^def check_device" "$config" || cat >> "$config" <<'PY'


def check_device(name):
    import re
    return None if re.fullmatch(r"auto|cpu|cuda(:[0-9]+)?", name) else f"expected auto, cpu, cuda or cuda:N, got {name!r}"
PY
  # MAX_SIZE and whole_number's upper bound came with #56
  grep -q "^MAX_SIZE" "$config" || echo "MAX_SIZE = 4096" >> "$config"
  grep -q "^def whole_number(low, high=None)" "$config" || cat >> "$config" <<'PY'
_whole_number_from = whole_number


def whole_number(low, high=None):
    parse_low = _whole_number_from(low)

    def parse(text):
        value = parse_low(text)
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"expected a whole number from {low} to {high}, got {text!r}")
        return value
    return parse
PY
done
cp -r "$frames" "$tmp/frames/$(basename "$frames")"
for d in ${scenes//,/ }; do  # beside the frames (a scene that is the frames is carried once)
  [ -e "$tmp/frames/$(basename "$d")" ] || cp -r "$d" "$tmp/frames/$(basename "$d")"
done
if [ -n "$fused" ]; then
  mkdir -p "$tmp/fused-bilagrid"
  git --git-dir "$fused" archive HEAD | tar -x -C "$tmp/fused-bilagrid"
  fused_commit=$(git --git-dir "$fused" rev-parse --short HEAD)
fi
dirty=$(git status --porcelain --untracked-files=no | head -1)
cat > "$tmp/manifest.sh" <<EOF
# Written by bench/gpu_prepare.sh on $(date -u +%Y-%m-%dT%H:%MZ); read by bench/gpu.sh.
COMMIT=$(git rev-parse --short HEAD)${dirty:++changes}
OP_BASELINE=$(git rev-parse --short "$op_base")
EVALUATE_BASELINE=$(git rev-parse --short "$eval_base")
TRAIN_BASELINE=$(git rev-parse --short "$train_base")
FRAMES=frames/$(basename "$frames")
FUSED_BILAGRID=${fused_commit:-}
SCENES=${scenes:+frames}
EOF
rm -rf "$carry"
mv "$tmp" "$carry"
trap - EXIT
size=$(du -sm "$carry" | cut -f1)
# What travels: tracked files that exist (a deleted one does not) and untracked, unignored ones.
tree=$(git ls-files -z --cached --others --exclude-standard |
  while IFS= read -r -d '' f; do [ -e "$f" ] && printf '%s\0' "$f"; done | du -cm --files0-from=- | tail -1 | cut -f1)
echo "gpu_prepare: $carry holds ${size} MiB; with the tree (${tree} MiB) $((size + tree)) MiB of the 64 MiB a call may carry"
cat "$carry/manifest.sh"
[ $((size + tree)) -lt 64 ] || { echo "gpu_prepare: too large to carry" >&2; exit 1; }
