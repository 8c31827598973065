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
json.dump({"icp": {"max_correspondence_m": 0.5, "min_correspondence_m": 0.5, "kernel_fraction": 0.5,
                   "max_iterations_per_stage": 30}, "normal_radius_m": 1.0, "normal_spacings": 0.0,
           "icp_voxel_m": 0.05}, open("icp_config.json", "w"))
json.dump({"icp_voxel_m": 0.05, "hypotheses": 1}, open("global_config.json", "w"))
PY
"$F" align rc1/rectified.ply rc2/rectified.ply -o icp --guess guess.json --config icp_config.json --overwrite
"$F" align rc1/rectified.ply rc2/rectified.ply -o global --route geometric --config global_config.json --overwrite
python3 "$HERE/truth.py" icp/transforms.json c1 c2
python3 "$HERE/truth.py" global/transforms.json c1 c2
python3 "$HERE/open3d_peer.py" rc1/rectified.ply rc2/rectified.ply truth.json open3d.json
python3 - <<'PY'
import json
for run in ("icp", "global"):
    d = json.load(open(f"{run}/diagnostics.json"))["scans"]
    r = d[1]["registration"]
    e = json.load(open(f"{run}/truth_errors.json"))[1]
    print(f"flyscan {run}: prepare {d[0]['prepare_s']:.3f} s, global {r['global_s']:.3f} s, icp {r['icp_s']:.3f} s, "
          f"iterations {r['icp']['iterations']}, error {e['translation_error_m']*1e3:.2f} mm {e['rotation_error_deg']:.4f} deg")
PY
