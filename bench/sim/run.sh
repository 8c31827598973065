#!/usr/bin/env bash
# Benchmark of `flyscan sim` (release build): wall and CPU time and peak memory per case,
# printed as a Markdown table for bench/RESULTS.md, after the machine description.
#
#   bench/sim/run.sh [CASE...]        CASE = scene:motion:scale[:max_frames]
#   default cases: temple:balloon:tiny hall:balloon:tiny temple:balloon:small
#
# With max_frames, only that many frames are rendered and the full capture's wall time is
# extrapolated (scan + frames × all/rendered + fixed costs). FLYSCAN_BIN picks a prebuilt
# binary (default: build target/release/flyscan); BENCH_OUT keeps the captures (default: a
# temporary folder, removed afterwards).
set -euo pipefail
cd "$(dirname "$0")/../.."
if [ -z "${FLYSCAN_BIN:-}" ]; then
  cargo build --release -p flyscan >&2
  FLYSCAN_BIN=target/release/flyscan
fi
TIME=/usr/bin/time
[ -x "$TIME" ] || { echo "needs GNU time: apt-get install -y time" >&2; exit 1; }
if [ -n "${BENCH_OUT:-}" ]; then OUT=$BENCH_OUT; mkdir -p "$OUT"; else
  OUT=$(mktemp -d); trap 'rm -rf "$OUT"' EXIT; fi
[ $# -gt 0 ] || set -- temple:balloon:tiny hall:balloon:tiny temple:balloon:small

bench/machine.sh
echo
echo "| case | frames | points | scan s | frames s | wall s | CPU s | peak RSS MiB | all frames, est. wall s |"
echo "|---|---|---|---|---|---|---|---|---|"
for c in "$@"; do
  IFS=: read -r scene motion scale max_frames <<<"$c"
  extra=()
  [ -n "${max_frames:-}" ] && extra=(--max-frames "$max_frames")
  dir="$OUT/$scene-$motion-$scale"
  "$TIME" -v -o "$OUT/time.txt" "$FLYSCAN_BIN" sim --scene "$scene" --motion "$motion" \
    --scale "$scale" --seed 1 "${extra[@]}" -o "$dir" >"$OUT/out.txt" 2>/dev/null
  wall=$(awk -F': ' '/Elapsed \(wall clock\)/ {n=split($2,a,":"); s=0; for(i=1;i<=n;i++) s=s*60+a[i]; print s}' "$OUT/time.txt")
  cpu=$(awk -F': ' '/User time/ {u=$2} /System time/ {s=$2} END {printf "%.1f", u+s}' "$OUT/time.txt")
  rss=$(awk -F': ' '/Maximum resident set size/ {printf "%.0f", $2/1024}' "$OUT/time.txt")
  read -r points frames scan_s frames_s total_s < <(sed -E \
    's/.*: ([0-9]+) points, ([0-9]+) frames, [0-9]+ triangles; scan ([0-9.]+) s, frames ([0-9.]+) s, total ([0-9.]+) s/\1 \2 \3 \4 \5/' "$OUT/out.txt")
  case "$scale" in tiny) all=80 ;; small) all=320 ;; *) all=800 ;; esac
  est=$(awk -v w="$wall" -v t="$total_s" -v s="$scan_s" -v f="$frames_s" -v n="$frames" -v a="$all" \
    'BEGIN {printf "%.0f", (w - t) + t + f * (a / n - 1)}')
  echo "| $scene $motion $scale | $frames | $points | $scan_s | $frames_s | $wall | $cpu | $rss | $est |"
done
