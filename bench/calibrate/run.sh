#!/usr/bin/env bash
# Calibration accuracy on simulated static captures: for each scene and seed, simulate a
# static capture (no extrinsic given), run `flyscan calibrate` from scratch, and compare the
# estimate with truth/rig.json. Prints one row per capture (errors, 1σ, matches, seconds).
# Usage: bench/calibrate/run.sh [scale] [seeds...]   (defaults: small 1 2 3)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
scale="${1:-small}"
shift || true
seeds=("${@:-1 2 3}")
[ "$#" -eq 0 ] && seeds=(1 2 3)
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
# The dev profile builds the pipeline and simulator at opt-level 3 (root Cargo.toml).
cargo build -p flyscan --manifest-path "$repo/Cargo.toml" >&2
# A private copy: the shared target dir may be rebuilt by others while this runs.
cp "$repo/target/debug/flyscan" "$work/flyscan"
bin="$work/flyscan"
"$bin" calibrate --help >/dev/null
printf "%-7s %-5s %-5s %12s %12s %10s %10s %8s %8s %8s %8s\n" scene scale seed rot_err_deg trans_err_mm sigma_deg sigma_mm matches inliers patches seconds
for scene in temple hall; do
  for seed in "${seeds[@]}"; do
    cap="$work/$scene-$seed"
    "$bin" sim --scene "$scene" --motion static --scale "$scale" --seed "$seed" --max-frames 8 -o "$cap" >/dev/null 2>&1
    start=$(date +%s.%N)
    if "$bin" calibrate "$cap" -o "$cap/estimated.json" >/dev/null 2>"$cap/calibrate.log"; then
      end=$(date +%s.%N)
      python3 "$here/compare.py" "$cap/estimated.json" "$cap/truth/rig.json" "$cap/estimated.calibration/diagnostics.json" \
        "$scene" "$scale" "$seed" "$(echo "$end - $start" | bc)"
    else
      printf "%-7s %-5s %-5s FAILED: %s\n" "$scene" "$scale" "$seed" "$(grep -m1 "^Error" "$cap/calibrate.log" || tail -1 "$cap/calibrate.log")"
    fi
  done
done
