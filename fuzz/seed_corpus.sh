#!/usr/bin/env bash
# Fills fuzz/corpus/<target>/ (gitignored) with seed inputs: small real files from
# tests/data (the repository's copy of the real sample files) and a few tiny inputs written
# here.
# Usage: fuzz/seed_corpus.sh [path/to/data]
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
data="${1:-$here/../tests/data}"
corpus="$here/corpus"
max_bytes=262144   # larger seeds slow every libFuzzer iteration down

copy() { # target, find arguments...
    local target="$1"; shift
    mkdir -p "$corpus/$target"
    find "$data" -type f -size -"${max_bytes}"c "$@" -print0 |
        while IFS= read -r -d '' f; do
            cp "$f" "$corpus/$target/$(basename "$f" | tr ' ' '_')"
        done
}

copy e57 -iname '*.e57'
copy las \( -iname '*.las' -o -iname '*.laz' \)
copy ply -iname '*.ply'
copy ptx \( -iname '*.ptx' -o -iname '*.pts' \)

# PCD: the real sample is 2.7 MB; seed its header with the first 50 points.
mkdir -p "$corpus/pcd"
pcd="$data/calib/pjlab/lidar2camera/manual_calib/data/0.pcd"
if [[ -f "$pcd" ]]; then
    head -n 61 "$pcd" | sed -e 's/^WIDTH .*/WIDTH 50/' -e 's/^POINTS .*/POINTS 50/' \
        > "$corpus/pcd/street_50.pcd"
fi
printf 'VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA binary\n' \
    > "$corpus/pcd/binary_2.pcd"
head -c 32 /dev/zero >> "$corpus/pcd/binary_2.pcd"

mkdir -p "$corpus/rig_json" "$corpus/frames_csv" "$corpus/tum"
cat > "$corpus/rig_json/rig.json" <<'JSON'
{"format": "flyscan-rig/1",
 "camera": {"model": "equirectangular", "width": 5400, "height": 2700},
 "scanner": {"points_per_profile": 1000, "profiles": 360, "profile_period_s": 0.05},
 "extrinsic": {"rotation_wxyz": [1, 0, 0, 0], "translation_m": [0.1, 0, -0.2]},
 "camera_time_offset_s": 0.0, "exposure_s": 0.002}
JSON
cat > "$corpus/rig_json/pinhole.json" <<'JSON'
{"camera": {"model": "pinhole", "width": 1920, "height": 1200, "fx": 1000, "fy": 1000,
 "cx": 960, "cy": 600, "distortion": [0.1, 0, 0, 0, 0]},
 "scanner": {"points_per_profile": 10, "profiles": 2, "profile_period_s": 0.1,
 "start_time_s": 1700000000.0}, "exposure_s": 0.01}
JSON
cp "$data"/calib/pjlab/lidar2camera/manual_calib/data/*.json "$corpus/rig_json/" 2>/dev/null || true
printf 'index,file,t_start,exposure_s\n0,frames/000000.jpg,1700000000.0,0.002\n1,frames/000001.jpg,1700000000.1,\n' \
    > "$corpus/frames_csv/frames.csv"
printf '# timestamp tx ty tz qx qy qz qw\n1700000000.0 0 0 0 0 0 0 1\n1700000000.1 0.1 0 0 0 0 0.0499792 0.9987503\n' \
    > "$corpus/tum/trajectory.tum"

for t in "$corpus"/*/; do
    printf '%-12s %4d seeds\n' "$(basename "$t")" "$(find "$t" -type f | wc -l)"
done
