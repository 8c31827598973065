#!/usr/bin/env bash
# Accuracy without ground truth (the paper's Fig. 8), checked where the truth exists: for each
# case, an aerial capture and a static ground capture of the same scene are simulated, the
# aerial one rectified by `flyscan rectify` and scored by `flyscan eval --truth --reference`.
# One Markdown table: per method and baseline, the per-point error against the truth beside
# the distance to the ground scan's local surface (median / p95, the share compared, the
# signed median), M3C2 and the plain closest-point distance, with the registration's figures
# and the eval's wall time, and the machine it ran on.
#
#   bench/compare/run.sh [SCALE] [CASE...]   CASE = scene:seed:X,Y,Z (the ground scanner in S)
#
# Default: small, temple:1:-30,-10,1.6 hall:3:default. CAPTURES=DIR keeps the simulated
# captures in DIR and reuses them; OUTPUTS=DIR keeps the rectifications and their
# evaluations (evaluation.html, the histograms and distance pictures).
set -euo pipefail
cd "$(dirname "$0")/../.."
scale=${1:-small}
shift || true
cases=("$@")
[ ${#cases[@]} -gt 0 ] || cases=(temple:1:-30,-10,1.6 hall:3:default)
cargo build --release -q -p flyscan
bin=${CARGO_TARGET_DIR:-target}/release/flyscan
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
caps=${CAPTURES:-$work}
mkdir -p "$caps"

echo "### Reference comparison, scale $scale ($(date -u +%F))"
echo
bench/machine.sh
echo
echo "| case | series | truth median / p95 mm | 3D estimate mm (on the method's points) | surface median / p95 mm | compared | signed median mm | M3C2 median mm | closest point median / p95 mm |"
echo "|---|---|---|---|---|---|---|---|---|"
for c in "${cases[@]}"; do
  IFS=: read -r scene seed origin <<<"$c"
  aerial="$caps/$scale-$scene-balloon-$seed"
  ground="$caps/$scale-$scene-ground-$seed-${origin//,/_}"
  out="${OUTPUTS:-$work}/$scale-$scene-$seed-out"
  if [ ! -f "$aerial/frames.csv" ]; then
    rm -rf "$aerial"
    "$bin" sim --scene "$scene" --motion balloon --scale "$scale" --seed "$seed" --give-extrinsic -o "$aerial" >/dev/null 2>&1
  fi
  if [ ! -f "$ground/frames.csv" ]; then
    rm -rf "$ground"
    origin_args=()
    [ "$origin" = default ] || origin_args=(--origin "$origin")
    "$bin" sim --scene "$scene" --motion static --scale "$scale" --seed "$seed" "${origin_args[@]}" --max-frames 4 --give-extrinsic -o "$ground" >/dev/null 2>&1
  fi
  "$bin" rectify "$aerial" -o "$out" --baselines --overwrite >/dev/null 2>&1
  start=$(date +%s.%N)
  "$bin" eval "$out" --truth "$aerial/truth" --reference "$ground" >/dev/null 2>&1
  eval_s=$(python3 -c "print($(date +%s.%N) - $start)")
  python3 - "$out" "$c" "$eval_s" <<'PY'
import json, sys
out, name, eval_s = sys.argv[1], sys.argv[2], float(sys.argv[3])
m = json.load(open(f"{out}/metrics.json"))
r = m["reference"]
g = r["registration"]
order = ["method"] + sorted(k for k in r["series"] if k != "method")
for k in order:
    s = r["series"][k]
    t = m["method"] if k == "method" else m.get(k)
    truth = f"{t['point_error_m']['median']*1e3:.1f} / {t['point_error_m']['p95']*1e3:.1f}" if t else "-"
    d = s["distance_m"]
    n = s["nearest_point_m"]
    p = s.get("paired") or {}
    e3 = p.get("error_3d_median_m")
    e3 = f"{e3*1e3:.1f}" if e3 is not None else "beyond reach"
    print(f"| {name} | {k} | {truth} | {e3} | {d['median']*1e3:.1f} / {d['p95']*1e3:.1f} | "
          f"{s['share_compared']*100:.1f} % | {s['signed_median_m']*1e3:.1f} | "
          f"{s['m3c2']['distance_m']['median']*1e3:.1f} | {n['median']*1e3:.1f} / {n['p95']*1e3:.1f} |")
print(f"| {name} | registration: {g['verdict']}, {g['direction']}, {g['inliers']} inliers, "
      f"overlap {g['overlap_cloud']*100:.0f} % / {g['overlap_reference']*100:.0f} %, "
      f"rmse {g['rmse_m']*1e3:.1f} mm; eval {eval_s:.0f} s wall | | | | | | | |")
PY
done
