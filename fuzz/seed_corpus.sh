#!/usr/bin/env bash
# Fills fuzz/corpus/<target>/ (gitignored) with seed inputs: small real files from
# tests/data (the repository's copy of the real sample files) and a few tiny inputs written
# here (archives with Python's zipfile and tarfile, tus and Range header values).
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

# Archives as the server receives them: a capture, `..`/absolute/link entries, a small bomb
# of zeros, a truncated one (written by Python's zipfile and tarfile: no test data needed).
mkdir -p "$corpus/archive"
python3 - "$corpus/archive" <<'PY'
import io, sys, tarfile, zipfile
out = sys.argv[1]
capture = {"rig.json": b"{}", "frames.csv": b"index,file,t_start\n", "scan.ply": b"ply\nformat ascii 1.0\nend_header\n"}
with zipfile.ZipFile(f"{out}/capture.zip", "w", zipfile.ZIP_DEFLATED) as z:
    for name, data in capture.items():
        z.writestr(name, data)
with zipfile.ZipFile(f"{out}/escape.zip", "w") as z:
    z.writestr("../outside.txt", b"x")
    z.writestr("/etc/absolute.txt", b"x")
with zipfile.ZipFile(f"{out}/zeros.zip", "w", zipfile.ZIP_DEFLATED) as z:
    z.writestr("zeros.bin", bytes(1 << 20))
with open(f"{out}/capture.zip", "rb") as f:
    whole = f.read()
with open(f"{out}/truncated.zip", "wb") as f:
    f.write(whole[: len(whole) // 2])
def tar(path, entries):
    with tarfile.open(path, "w") as t:
        for info, data in entries:
            t.addfile(info, io.BytesIO(data) if data is not None else None)
def regular(name, data):
    info = tarfile.TarInfo(name)
    info.size = len(data)
    return info, data
link = tarfile.TarInfo("scan.e57")
link.type = tarfile.SYMTYPE
link.linkname = "/etc/passwd"
tar(f"{out}/capture.tar", [regular(n, d) for n, d in capture.items()])
tar(f"{out}/link.tar", [regular("rig.json", b"{}"), (link, None)])
tar(f"{out}/escape.tar", [regular("../../outside.txt", b"x")])
PY

# tus headers, one value a line: metadata, lengths and offsets, checksums.
mkdir -p "$corpus/tus_headers"
printf 'filename c2Nhbi5lNTc=,sha256 %s\nis_confidential\nfilename d29ybGQ=,filename eA==\nkey bm90IGJhc2U2NA@@\n' \
    "$(printf '%s' 0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef | base64 -w0)" \
    > "$corpus/tus_headers/metadata.txt"
printf '0\n68719476736\n18446744073709551615\n18446744073709551616\n+5\n-1\n 42 \n' \
    > "$corpus/tus_headers/lengths.txt"
printf 'sha256 47DEQpj8HBSa+/TImW+5JCeuQeRkm5NMpJWZG3hSuFU=\nsha1 2jmj7l5rSw0yVb/vlWAYkK/YBwk=\nmd5 1B2M2Y8AsgTpgAmY7PhCfg==\nsha256\n' \
    > "$corpus/tus_headers/checksums.txt"

# Range headers: 8 bytes of resource size (little-endian), then the header.
mkdir -p "$corpus/range"
seed_range() { # name, size, header
    python3 -c 'import struct, sys; sys.stdout.buffer.write(struct.pack("<Q", int(sys.argv[1])) + sys.argv[2].encode())' \
        "$2" "$3" > "$corpus/range/$1"
}
seed_range first_500 10000 'bytes=0-499'
seed_range suffix 10000 'bytes=-500'
seed_range open_end 10000 'bytes=9500-'
seed_range past_end 100 'bytes=100-'
seed_range empty_suffix 0 'bytes=-5'
seed_range multiple 10000 'bytes=0-1,5-6'
seed_range huge 18446744073709551615 'bytes=18446744073709551614-18446744073709551615'

for t in "$corpus"/*/; do
    printf '%-12s %4d seeds\n' "$(basename "$t")" "$(find "$t" -type f | wc -l)"
done
