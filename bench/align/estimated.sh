#!/usr/bin/env bash
# Alignment accuracy with ESTIMATED trajectories (issue 5's bar at scale small): per seed, two
# aerial captures of the temple 10 m and 90 degrees apart and a static ground scan are
# simulated; the aerial ones are rectified by `flyscan rectify` (motion estimated from the
# images and the scan), then `flyscan align` registers aerial to aerial and aerial to ground
# with no guess. Prints each transform's error against the simulator's truth, and against the
# truth moved by each rectified cloud's own offset (found by registering it onto the same
# capture rectified by its TRUE trajectory), which isolates the alignment's error from the
# rectification's; and each rectification's trajectory error.
# usage: [FLYSCAN=bin] bench/align/estimated.sh [WORKDIR] [SCALE] [SEED...]
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
WORK="${1:-/tmp/flyscan-bench-align-est}"
SCALE="${2:-small}"
shift $(( $# < 2 ? $# : 2 ))
if [ $# -gt 0 ]; then SEEDS=("$@"); else SEEDS=(11 21); fi
mkdir -p "$WORK"
if [ -z "${FLYSCAN:-}" ]; then
  (cd "$REPO" && cargo build --release -p flyscan >/dev/null)
fi
F="${FLYSCAN:-$REPO/target/release/flyscan}"
cd "$WORK"
for s in "${SEEDS[@]}"; do
  d="seed$s"; mkdir -p "$d"
  [ -d $d/c1 ] || "$F" sim --scene temple --motion balloon --scale "$SCALE" --seed "$s" --give-extrinsic -o $d/c1
  [ -d $d/c2 ] || "$F" sim --scene temple --motion balloon --scale "$SCALE" --seed $((s + 1)) --origin -26,-16,17 --heading 90 --give-extrinsic -o $d/c2
  [ -d $d/g ] || "$F" sim --scene temple --motion static --scale "$SCALE" --seed $((s + 2)) --origin -30,-10,1.6 --max-frames 4 --give-extrinsic -o $d/g
  for c in c1 c2; do
    [ -d $d/r$c ] || "$F" rectify $d/$c -o $d/r$c
    python3 "$HERE/true_trajectory.py" $d/$c $d/$c.true.tum
    [ -d $d/t$c ] || "$F" rectify $d/$c -o $d/t$c --trajectory $d/$c.true.tum --format ply
    "$F" align $d/t$c/rectified.ply $d/r$c -o $d/self-$c --overwrite >/dev/null
  done
  "$F" align $d/rc1 $d/rc2 -o $d/aa --overwrite >/dev/null
  "$F" align $d/rc1 $d/g -o $d/ag --overwrite >/dev/null
  echo "== seed $s"
  python3 "$HERE/estimated_errors.py" $d/aa/transforms.json $d/c1 $d/c2 $d/self-c1/transforms.json $d/self-c2/transforms.json
  python3 "$HERE/estimated_errors.py" $d/ag/transforms.json $d/c1 $d/g $d/self-c1/transforms.json
  for c in c1 c2; do
    python3 "$HERE/rectification_error.py" $d/$c $d/r$c
  done
  for a in aa ag; do
    python3 -c "import json,sys; r=json.load(open(sys.argv[1]))['scans'][1]['registration']; print(sys.argv[1], 'route', r['route'], '|', '; '.join(r['notes']))" $d/$a/diagnostics.json
  done
done
