#!/usr/bin/env bash
# Alignment benchmark: flyscan vs Open3D on the same clouds in the same run.
# Two aerial captures of the temple (scale small by default) 10 m and 90 degrees apart,
# rectified by their TRUE trajectories (so the clouds are exact up to scanner noise and the
# errors are the registration's alone), written as PLY for both tools.
#   ICP:    point-to-plane, Geman-McClure kernel, one pairing distance of 0.5 m, 5 cm voxels,
#           from the truth perturbed by 0.5 m and 3 degrees.
#   global: FPFH on 0.5 m voxels (normals 1 m, features 2.5 m), mutual matches, RANSAC with
#           the edge-length check (0.75 m inliers, 100k iterations, 0.999), then ICP.
# usage: [FLYSCAN=bin] bench/align/run.sh [WORKDIR] [SCALE]   (needs: pip install open3d numpy)
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
WORK="${1:-/tmp/flyscan-bench-align}"
SCALE="${2:-small}"
mkdir -p "$WORK"
# FLYSCAN=path uses a binary already built (its profile is recorded in the results).
if [ -z "${FLYSCAN:-}" ]; then
  (cd "$REPO" && cargo build --release -p flyscan >/dev/null)
fi
F="${FLYSCAN:-$REPO/target/release/flyscan}"
cd "$WORK"
[ -d c1 ] || "$F" sim --scene temple --motion balloon --scale "$SCALE" --seed 11 --give-extrinsic -o c1
[ -d c2 ] || "$F" sim --scene temple --motion balloon --scale "$SCALE" --seed 12 --origin -26,-16,17 --heading 90 --give-extrinsic -o c2
for c in c1 c2; do
  python3 "$HERE/true_trajectory.py" $c $c.true.tum
  [ -d r$c ] || "$F" rectify $c -o r$c --trajectory $c.true.tum --format ply
done
python3 - "$HERE" <<'PY'
import json, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from truth import world_of
from true_trajectory import rot_to_quat
T = np.linalg.inv(world_of("c1")) @ world_of("c2")
a = np.radians(3.0)
P = np.eye(4); P[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
P[:3, 3] = [0.3, -0.3, 0.2828]
init = T @ P
json.dump({"t_target_source": T.tolist(), "icp_init": init.tolist()}, open("truth.json", "w"))
x, y, z, w = rot_to_quat(init[:3, :3])
json.dump({"scans": [{"name": "c1", "rotation_wxyz": [1, 0, 0, 0], "translation_m": [0, 0, 0]},
                     {"name": "c2", "rotation_wxyz": [w, x, y, z], "translation_m": init[:3, 3].tolist()}]},
          open("guess.json", "w"))
json.dump({"align": {"icp": {"max_correspondence_m": 0.5, "min_correspondence_m": 0.5,
                             "kernel_fraction": 0.5, "max_iterations_per_stage": 30},
                     "normal_radius_m": 1.0, "normal_spacings": 0.0, "icp_voxel_m": 0.05}},
          open("icp_config.json", "w"))
json.dump({"align": {"icp_voxel_m": 0.05, "hypotheses": 1}}, open("global_config.json", "w"))
PY
T="/usr/bin/time -v"
$T -o icp.time "$F" align rc1/rectified.ply rc2/rectified.ply -o icp --guess guess.json --config icp_config.json --overwrite
$T -o global.time "$F" align rc1/rectified.ply rc2/rectified.ply -o global --route geometric --config global_config.json --overwrite
python3 "$HERE/truth.py" icp/transforms.json c1 c2
python3 "$HERE/truth.py" global/transforms.json c1 c2
$T -o open3d.time python3 "$HERE/open3d_peer.py" rc1/rectified.ply rc2/rectified.ply truth.json open3d.json >/dev/null
python3 - <<'PY'
import json, re
def cpu(f):
    t = open(f).read()
    g = lambda k: float(re.search(k + r".*: ([0-9.]+)", t).group(1))
    w = re.search(r"Elapsed.*: (?:(\d+):)?(\d+):([0-9.]+)", t).groups()
    wall = float(w[0] or 0) * 3600 + float(w[1]) * 60 + float(w[2])
    return f"{wall:.1f} s wall, {g('User time') + g('System time'):.1f} s CPU"
o = json.load(open("open3d.json"))
f = {}
for run in ("icp", "global"):
    d = json.load(open(f"{run}/diagnostics.json"))["scans"]
    r = d[1]["registration"]
    e = json.load(open(f"{run}/truth_errors.json"))[1]
    f[run] = (d[0]["prepare_s"], r, e)
def wc(wall, cpu):
    return f"{wall:.3f} s / {cpu:.2f} s" if cpu is not None else f"{wall:.3f} s / ?"
def add(*xs):
    return None if any(x is None for x in xs) else sum(xs)
p, r, e = f["icp"]
pc = json.load(open("icp/diagnostics.json"))["scans"][0].get("prepare_cpu_s")
oi = o["icp"]
print(f"clouds: {o['points'][0]:,} and {o['points'][1]:,} points; thinned for ICP (Open3D): "
      f"{oi['points'][0]:,} / {oi['points'][1]:,}; flyscan pairs at the end: {r['icp']['pairs']:,}")
print("| step (wall / CPU seconds) | flyscan | Open3D " + o["open3d"] + " |")
print("|---|---|---|")
print(f"| ICP: prepare (thin both, target normals and index) | {wc(p + r['thin_s'], add(pc, r.get('thin_cpu_s')))} | {wc(oi['prepare_s'], oi.get('prepare_cpu_s'))} |")
print(f"| ICP: iterations (flyscan: {r['icp']['iterations']}, and its agreement score) | {wc(r['icp_s'], r.get('icp_cpu_s'))} | {wc(oi['icp_s'], oi.get('icp_cpu_s'))} |")
print(f"| ICP: total | {wc(p + r['thin_s'] + r['icp_s'], add(pc, r.get('thin_cpu_s'), r.get('icp_cpu_s')))} | "
      f"{wc(oi['prepare_s'] + oi['icp_s'], add(oi.get('prepare_cpu_s'), oi.get('icp_cpu_s')))} |")
print(f"| ICP: error | {e['translation_error_m']*1e3:.2f} mm, {e['rotation_error_deg']:.4f} deg | "
      f"{oi['translation_error_m']*1e3:.2f} mm, {oi['rotation_error_deg']:.4f} deg |")
p, r, e = f["global"]
pc = json.load(open("global/diagnostics.json"))["scans"][0].get("prepare_cpu_s")
og = o["global"]
print(f"| global: features + RANSAC | {wc(r['global_s'], r.get('global_cpu_s'))} | {wc(og['global_s'], og.get('global_cpu_s'))} |")
print(f"| global: then ICP (flyscan incl. its target preparation) | {wc(p + r['thin_s'] + r['icp_s'], add(pc, r.get('thin_cpu_s'), r.get('icp_cpu_s')))} | {wc(og['icp_s'], og.get('icp_cpu_s'))} |")
print(f"| global: error after RANSAC | — | {og['global_translation_error_m']*1e3:.1f} mm, {og['global_rotation_error_deg']:.3f} deg |")
print(f"| global: error after ICP | {e['translation_error_m']*1e3:.2f} mm, {e['rotation_error_deg']:.4f} deg | "
      f"{og['translation_error_m']*1e3:.2f} mm, {og['rotation_error_deg']:.4f} deg |")
print(f"| whole process (flyscan ICP run / global run; Open3D both, incl. Python start and PLY reads) | {cpu('icp.time')} / {cpu('global.time')} | {cpu('open3d.time')} |")
PY
