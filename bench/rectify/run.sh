#!/usr/bin/env bash
# Rectification accuracy and speed: simulates captures, rectifies each with `flyscan rectify
# --baselines`, scores method and baselines with `flyscan eval`, and prints one Markdown table
# (point error median/p95, ATE, per-stage seconds, wall and CPU time, peak memory) with the
# machine it ran on.
#
#   bench/rectify/run.sh [SCALE] [CASE...]      CASE = scene:motion:seed, e.g. temple:balloon:1
#
# Default: tiny, temple:balloon:1 temple:crane:2 hall:balloon:3 hall:crane:4.
# CAPTURES=DIR keeps the simulated captures in DIR/SCALE-scene-motion-seed and reuses them on
# later runs (a standard capture takes about 10 CPU minutes to simulate); otherwise they live
# in a temporary folder. CONFIG=FILE passes `--config FILE` to `flyscan rectify`.
# The "total s" column is the rectification alone (wall, and CPU in brackets); the baselines'
# fits are timed separately.
set -euo pipefail
cd "$(dirname "$0")/../.."
scale=${1:-tiny}
shift || true
cases=("$@")
[ ${#cases[@]} -gt 0 ] || cases=(temple:balloon:1 temple:crane:2 hall:balloon:3 hall:crane:4)
cargo build --release -q -p flyscan
bin=${CARGO_TARGET_DIR:-target}/release/flyscan
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
caps=${CAPTURES:-$work}
mkdir -p "$caps"
config_args=()
[ -z "${CONFIG:-}" ] || config_args=(--config "$CONFIG")
command -v /usr/bin/time >/dev/null || { echo "needs /usr/bin/time (apt-get install time)" >&2; exit 1; }

echo "### Rectification, scale $scale ($(date -u +%F))"
echo
bench/machine.sh
echo
echo "| capture | points | method median / p95 mm | smooth_c2 | constant_velocity | visual_odometry | raw | ATE mm | track s | associate s | motion s | rectify+colour s | total s (CPU) | peak RSS MiB | baselines s |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
for c in "${cases[@]}"; do
  IFS=: read -r scene motion seed <<<"$c"
  cap="$caps/$scale-$scene-$motion-$seed"
  out="$work/$scale-$scene-$motion-$seed-out"
  if [ ! -f "$cap/frames.csv" ]; then
    rm -rf "$cap"
    "$bin" sim --scene "$scene" --motion "$motion" --scale "$scale" --seed "$seed" --give-extrinsic -o "$cap" >/dev/null 2>&1
  fi
  # Rectification alone, timed; then the baselines on the same inputs for the scores.
  /usr/bin/time -f "%e %U %S %M" -o "$work/time" "$bin" rectify "$cap" -o "$out" "${config_args[@]}" >/dev/null 2>&1
  read -r wall user sys rss_kb <"$work/time"
  base_s=$("$bin" rectify "$cap" -o "$out" --overwrite --baselines "${config_args[@]}" 2>/dev/null | sed -n 's/^baselines \([0-9.]*\) s$/\1/p')
  "$bin" eval "$out" --truth "$cap/truth" >/dev/null 2>&1
  python3 - "$out" "$c" "$wall" "$user" "$sys" "$rss_kb" "$base_s" <<'PY'
import json, sys
out, name, wall, user, sys_s, rss, base = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]), int(sys.argv[6]), sys.argv[7]
m = json.load(open(f"{out}/metrics.json"))
d = json.load(open(f"{out}/diagnostics.json"))
def pe(k):
    if k not in m:
        return "no solution"
    e = m[k]["point_error_m"]
    return f"{e['median']*1e3:.1f} / {e['p95']*1e3:.1f}"
t = d["timings_s"]
print(f"| {name} | {m['method']['points']} | {pe('method')} | {pe('smooth_c2')} | {pe('constant_velocity')} | "
      f"{pe('visual_odometry')} | {pe('raw')} | {m['method']['ate_m']*1e3:.1f} | {t['track_s']:.1f} | "
      f"{t['associate_s']:.1f} | {t['motion_s']:.1f} | {t['rectify_s'] + t['colour_s']:.1f} | "
      f"{wall:.1f} ({user + sys_s:.0f}) | {rss/1024:.0f} | {base} |")
PY
done
