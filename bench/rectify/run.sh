#!/usr/bin/env bash
# Rectification accuracy and speed: simulates captures, rectifies each with `flyscan rectify
# --baselines`, scores method and baselines with `flyscan eval`, and prints one Markdown table
# (point error median/p95, ATE, per-stage seconds, peak memory) with the machine it ran on.
#
#   bench/rectify/run.sh [SCALE] [CASE...]      CASE = scene:motion:seed, e.g. temple:balloon:1
#
# Default: tiny, temple:balloon:1 temple:crane:2 hall:balloon:3 hall:crane:4.
set -euo pipefail
cd "$(dirname "$0")/../.."
scale=${1:-tiny}
shift || true
cases=("$@")
[ ${#cases[@]} -gt 0 ] || cases=(temple:balloon:1 temple:crane:2 hall:balloon:3 hall:crane:4)
cargo build --release -q -p flyscan
bin=target/release/flyscan
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
command -v /usr/bin/time >/dev/null || { echo "needs /usr/bin/time (apt-get install time)" >&2; exit 1; }

echo "### Rectification, scale $scale ($(date -u +%F))"
echo
bench/machine.sh
echo
echo "| capture | points | method median / p95 mm | smooth_c2 | constant_velocity | visual_odometry | raw | ATE mm | track s | motion s | total s | peak RSS MiB |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|"
for c in "${cases[@]}"; do
  IFS=: read -r scene motion seed <<<"$c"
  cap="$work/$scene-$motion-$seed"
  out="$cap-out"
  "$bin" sim --scene "$scene" --motion "$motion" --scale "$scale" --seed "$seed" --give-extrinsic -o "$cap" >/dev/null 2>&1
  /usr/bin/time -f "%e %M" -o "$work/time" "$bin" rectify "$cap" -o "$out" --baselines >/dev/null 2>&1
  read -r wall rss_kb <"$work/time"
  "$bin" eval "$out" --truth "$cap/truth" >/dev/null 2>&1
  python3 - "$out" "$c" "$wall" "$rss_kb" <<'PY'
import json, sys
out, name, wall, rss = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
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
      f"{t['motion_s']:.1f} | {wall:.1f} | {rss/1024:.0f} |")
PY
done
