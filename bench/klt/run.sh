#!/usr/bin/env bash
# KLT benchmark: flyscan vs OpenCV calcOpticalFlowPyrLK vs optical-flow-lk on the same frames.
# Needs: python3 with opencv-python-headless and numpy (pip install opencv-python-headless numpy).
# usage: bench/klt/run.sh [WIDTH...]   (default: 2048 5400)
set -euo pipefail
cd "$(dirname "$0")/../.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target}"
cargo build --release --manifest-path bench/klt/Cargo.toml
BIN="$CARGO_TARGET_DIR/release/flyscan-bench-klt"
OUT="${OUT:-$(mktemp -d)}"
WIDTHS=("$@")
[ ${#WIDTHS[@]} -eq 0 ] && WIDTHS=(2048 5400)
echo "## machine"
if [ -x bench/machine.sh ]; then bench/machine.sh; else
  uname -srm; echo "cores: $(nproc)"; free -g | head -2
  grep -m1 "model name" /proc/cpuinfo || true
fi
for W in "${WIDTHS[@]}"; do
  "$BIN" prepare --width "$W" --out "$OUT/w$W" --features 2000 --lat-limit 85
  "$BIN" run "$OUT/w$W" --repeat 5
  python3 bench/klt/compare.py "$OUT/w$W" --repeat 5
done
echo "(frames and points in $OUT)"
