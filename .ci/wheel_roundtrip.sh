#!/usr/bin/env bash
# The package as a user gets it: build a wheel, install it with --no-deps into a fresh
# virtual environment beside the CPU torch, and run every backend from outside the source
# tree (.ci/wheel_smoke.py: also gave.register_pair with the checkpoint shipped in the wheel);
# then build an sdist and check that it builds a wheel too.
set -euo pipefail
cd "$(dirname "$0")/.."
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
pip_q="python -m pip -q --disable-pip-version-check"

$pip_q wheel --no-build-isolation --no-deps -w "$work/dist" .
wheel=$(ls "$work"/dist/*.whl)
echo "wheel_roundtrip: built $(basename "$wheel")"

python -m venv "$work/venv"
"$work/venv/bin/python" -m pip -q --disable-pip-version-check install torch==2.13.0 numpy warp-lang
# what gave.register imports besides torch (the [project] dependencies it needs; no OpenCV, no Open3D)
"$work/venv/bin/python" -m pip -q --disable-pip-version-check install scipy pillow tqdm filelock pyyaml
"$work/venv/bin/python" -m pip -q --disable-pip-version-check install --no-deps "$wheel"
(cd "$work" && "$work/venv/bin/python" "$OLDPWD/.ci/wheel_smoke.py")

$pip_q install build
python -m build --sdist --no-isolation -o "$work/sdist" . > "$work/sdist.log"
sdist=$(ls "$work"/sdist/*.tar.gz)
$pip_q wheel --no-build-isolation --no-deps -w "$work/from_sdist" "$sdist"
echo "wheel_roundtrip: $(basename "$sdist") builds $(basename "$(ls "$work"/from_sdist/*.whl)")"
