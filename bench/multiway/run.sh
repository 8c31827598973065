#!/usr/bin/env bash
# Multiway alignment benchmark: flyscan vs Open3D's multiway registration on the same clouds
# in the same run. A survey of five captures of the temple (scale small by default): three
# aerial (balloon) and two static ground scans, up to 30 m apart, headings 0-288 degrees, all
# "rectified" by their TRUE trajectories (static: the identity) and written as PLY, so the
# errors are the alignment's alone. Both tools get the five clouds with no guess.
# Frames are not used (no landmarks: the clouds carry none), so only two are rendered; W is
# the first one's exposure midpoint as always. SEED_OFFSET shifts every capture's seed (the
# same geometry, other noise and motion: a second seed).
# usage: [FLYSCAN=bin] [SEED_OFFSET=0] bench/multiway/run.sh [WORKDIR] [SCALE]
#   needs: pip install open3d numpy (Open3D's wheel also wants libusb-1.0: apt-get install libusb-1.0-0)
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
WORK="${1:-/tmp/flyscan-bench-multiway}"
SCALE="${2:-small}"
SEED_OFFSET="${SEED_OFFSET:-0}"
mkdir -p "$WORK"
if [ -z "${FLYSCAN:-}" ]; then
  (cd "$REPO" && cargo build --release -p flyscan >/dev/null)
fi
F="${FLYSCAN:-$REPO/target/release/flyscan}"
cd "$WORK"
# name motion origin heading seed (the same survey as pipeline/tests/align_multiway_sim.rs)
SURVEY="a0 balloon -36,-16,17 0 31
g1 static -30,-6,1.6 72 32
a2 balloon -24,-14,17 144 33
g3 static -18,-24,1.6 216 34
a4 balloon -8,-10,17 288 35"
CAPS=(); CLOUDS=()
while read -r name motion origin heading seed; do
  [ -d "$name" ] || "$F" sim --scene temple --motion "$motion" --scale "$SCALE" \
      --seed "$((seed + SEED_OFFSET))" --origin="$origin" --heading "$heading" --give-extrinsic \
      --max-frames 2 -o "$name" >/dev/null
  python3 "$REPO/bench/align/true_trajectory.py" "$name" "$name.true.tum"
  [ -d "r$name" ] || "$F" rectify "$name" -o "r$name" --trajectory "$name.true.tum" --format ply >/dev/null
  # One file name per capture: the tools' reports name scans by their file.
  ln -sf "r$name/rectified.ply" "$name.ply"
  CAPS+=("$name"); CLOUDS+=("$name.ply")
done <<< "$SURVEY"
echo "machine: $(bash "$REPO/bench/machine.sh" 2>/dev/null | tr '\n' ' ')"
echo "flyscan: $("$F" --version 2>/dev/null || echo "$F")"
T="/usr/bin/time -v"
$T -o flyscan.time "$F" align "${CLOUDS[@]}" -o mw --overwrite >/dev/null
$T -o open3d.time python3 "$HERE/open3d_multiway.py" open3d.json "${CLOUDS[@]}"
python3 "$HERE/errors.py" mw open3d.json "${CAPS[@]}"
for t in flyscan open3d; do
  python3 - "$t.time" "$t" <<'PY'
import re, sys
t = open(sys.argv[1]).read()
g = lambda k: float(re.search(k + r".*: ([0-9.]+)", t).group(1))
w = re.search(r"Elapsed.*: (?:(\d+):)?(\d+):([0-9.]+)", t).groups()
wall = float(w[0] or 0) * 3600 + float(w[1]) * 60 + float(w[2])
print(f"{sys.argv[2]} whole process: {wall:.1f} s wall, {g('User time') + g('System time'):.1f} s CPU, "
      f"max RSS {g('Maximum resident set size') / 1024:.0f} MiB")
PY
done
