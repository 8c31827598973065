#!/usr/bin/env bash
# Every benchmark in one run: builds the release `flyscan` once, runs each area's own script
# (bench/AREA/run.sh, which stays the way to run one area alone) at the sizes bench/RESULTS.md
# records, and writes one Markdown file with the machine, then each area's table under its
# heading, then a line per area saying whether it ran, failed or was skipped and why (a peer
# or service it needs is missing). Not part of scripts/test.
#
#   bench/run.sh [--quick] [AREA...]
#
# AREA is one of: sim rectify calibrate compare align multiway klt service queue load viewer
# uploads (default: all). --quick runs each at its smallest size (tiny captures, small
# uploads), to check that the harness and the scripts work; its figures are not the ones to
# record.
# OUT=FILE picks the output (default bench/out/<UTC date and time>.md; bench/out is ignored by
# git). WORK=DIR keeps the captures and outputs the areas make (default: a temporary folder).
# Peers: align and multiway need `pip install open3d numpy scipy`, klt `pip install
# opencv-python-headless numpy`, viewer Debian's chromium and chromium-driver; queue and load
# start PostgreSQL through scripts/services.sh, uploads moto (S3=0 leaves S3 out).
set -uo pipefail
cd "$(dirname "$0")/.."
repo=$PWD

quick=0
if [ "${1:-}" = "--quick" ]; then quick=1; shift; fi
all=(sim rectify calibrate compare align multiway klt service queue load viewer uploads)
[ $# -gt 0 ] || set -- "${all[@]}"
for area in "$@"; do
  [ -x "bench/$area/run.sh" ] || { echo "bench/run.sh: no area '$area' (one of: ${all[*]})" >&2; exit 2; }
done

stamp=$(date -u +%Y-%m-%dT%H%M)
out=${OUT:-bench/out/$stamp.md}
mkdir -p "$(dirname "$out")"
if [ -n "${WORK:-}" ]; then work=$WORK; mkdir -p "$work"; else
  work=$(mktemp -d); trap 'rm -rf "$work"' EXIT; fi

echo "bench/run.sh: building the release flyscan" >&2
cargo build --release --locked -p flyscan >&2 || { echo "bench/run.sh: the release build failed" >&2; exit 1; }
target="${CARGO_TARGET_DIR:-$repo/target}"
export FLYSCAN="$target/release/flyscan" FLYSCAN_BIN="$target/release/flyscan"

# What an area needs that this machine may lack: empty when it can run, else the reason.
missing() {
  case "$1" in
    align | multiway) python3 -c 'import open3d, numpy' 2>/dev/null || echo "needs open3d (pip install open3d numpy scipy)" ;;
    klt) python3 -c 'import cv2, numpy' 2>/dev/null || echo "needs OpenCV (pip install opencv-python-headless numpy)" ;;
    viewer) { command -v chromium && command -v chromedriver; } >/dev/null || echo "needs chromium and chromedriver (apt)" ;;
    sim | rectify | compare) [ -x /usr/bin/time ] || echo "needs GNU time (apt-get install time)" ;;
    uploads) command -v curl >/dev/null || echo "needs curl" ;;
  esac
}

# The arguments each area runs with: the sizes bench/RESULTS.md records, or the smallest.
args() {
  local full quick_args
  case "$1" in
    sim) full="temple:balloon:tiny hall:balloon:tiny temple:balloon:small hall:balloon:standard:80"; quick_args="temple:balloon:tiny" ;;
    rectify) full="small temple:balloon:1 temple:crane:2 hall:balloon:1 hall:crane:2"; quick_args="tiny temple:balloon:1" ;;
    calibrate) full="small 1 2 3 4 5"; quick_args="tiny 1" ;;
    compare) full="small"; quick_args="tiny" ;;
    align) full="$work/align small"; quick_args="$work/align tiny" ;;
    multiway) full="$work/multiway small"; quick_args="$work/multiway tiny" ;;
    klt) full="2048 5400"; quick_args="2048" ;;
    service) full="1024 2048"; quick_args="64" ;;
    uploads) full=""; quick_args="--mib 64 --s3-mib 16" ;;
    queue | load | viewer) full=""; quick_args="" ;;
  esac
  if [ "$quick" = 1 ]; then echo "$quick_args"; else echo "$full"; fi
}

{
  echo "# flyscan benchmarks, $stamp UTC$([ "$quick" = 1 ] && echo ' (--quick: sizes to check the harness, not to record)')"
  echo
  bench/machine.sh
} >"$out"

summary=()
for area in "$@"; do
  why=$(missing "$area")
  if [ -n "$why" ]; then
    summary+=("$area: skipped, $why")
    printf '\n## %s\n\nskipped: %s\n' "$area" "$why" >>"$out"
    continue
  fi
  read -r -a area_args <<<"$(args "$area")"
  echo "bench/run.sh: $area ${area_args[*]}" >&2
  printf '\n## %s\n\n`bench/%s/run.sh %s`\n\n' "$area" "$area" "${area_args[*]}" >>"$out"
  started=$(date +%s)
  # Each area's table goes to the file; its progress to the terminal.
  CAPTURES="$work/captures-$area" OUTPUTS="$work/outputs-$area" BENCH_OUT="$work/sim" \
    "bench/$area/run.sh" "${area_args[@]}" >>"$out"
  rc=$?
  took=$(($(date +%s) - started))
  if [ "$rc" = 0 ]; then summary+=("$area: ran in $took s"); else
    summary+=("$area: FAILED (exit $rc after $took s)")
    printf '\n**failed: exit %s**\n' "$rc" >>"$out"
  fi
done

{
  echo
  echo "## Summary"
  echo
  for line in "${summary[@]}"; do echo "- $line"; done
} >>"$out"
printf '%s\n' "${summary[@]}" >&2
echo "bench/run.sh: wrote $out" >&2
case " ${summary[*]} " in *FAILED*) exit 1 ;; esac
