#!/usr/bin/env bash
# Multiway alignment benchmark: flyscan vs Open3D's multiway registration on the same clouds
# in the same run. A survey of five captures of the temple (scale small by default): three
# aerial (balloon) and two static ground scans, up to 30 m apart, headings 0-288 degrees, all
# "rectified" by their TRUE trajectories (static: the identity) and written as PLY, so the
# errors are the alignment's alone. Both tools get the five clouds with no guess.
# Frames are not used (no landmarks: the clouds carry none), so only two are rendered; W is
# the first one's exposure midpoint as always. SEED_OFFSET shifts every capture's seed (the
# same geometry, other noise and motion: a second seed).
# The same five captures also go through the service, in the same run: `flyscan serve` (SQLite
# and a local object store under WORKDIR/service, no in-process worker) and one `flyscan worker`,
# driven by the CLI client (`flyscan submit --kind survey`) as one `survey` job, each aerial
# capture carrying its true trajectory (trajectory.tum, as an INS would give it) so that the
# job's errors, like the other two tools', are the alignment's alone. SURVEY=0 skips it.
# usage: [FLYSCAN=bin] [SEED_OFFSET=0] [SURVEY=1] bench/multiway/run.sh [WORKDIR] [SCALE]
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
# name motion origin heading seed (flyscan_sim::survey::TEMPLE_SURVEY, which the tests simulate)
SURVEY="a0 balloon -36,-16,17 0 31
g1 static -30,-6,1.6 72 32
a2 balloon -24,-14,17 144 33
g3 static -18,-24,1.6 216 34
a4 balloon -8,-10,17 288 35"
CAPS=(); CLOUDS=(); STATICS=()
while read -r name motion origin heading seed; do
  [ -d "$name" ] || "$F" sim --scene temple --motion "$motion" --scale "$SCALE" \
      --seed "$((seed + SEED_OFFSET))" --origin="$origin" --heading "$heading" --give-extrinsic \
      --max-frames 2 -o "$name" >/dev/null
  python3 "$REPO/bench/align/true_trajectory.py" "$name" "$name.true.tum"
  # The survey job's aerial captures carry their trajectory inside, as a user uploads it.
  [ "$motion" = static ] || cp "$name.true.tum" "$name/trajectory.tum"
  [ "$motion" = static ] && STATICS+=(--static-capture "$name")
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
SURVEY_ARGS=()
if [ "${SURVEY:-1}" != 0 ]; then
  # The service: its own database and objects, started and stopped by their PIDs.
  SVC="$WORK/service"; rm -rf "$SVC" survey-out; mkdir -p "$SVC"
  PORT=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  export DATABASE_URL="sqlite://$SVC/flyscan.db?mode=rwc" FLYSCAN_STORE_URL="$SVC/objects" RUST_LOG=warn
  "$F" migrate 2>"$SVC/migrate.log"
  TOKEN=$("$F" token create --project multiway --role admin --data "$SVC/server")
  "$F" serve --workers 0 --listen "127.0.0.1:$PORT" --data "$SVC/server" >"$SVC/server.log" 2>&1 &
  SERVER_PID=$!
  "$F" worker --data "$SVC/worker" --concurrency 2 >"$SVC/worker.log" 2>&1 &
  WORKER_PID=$!
  trap 'kill "$SERVER_PID" "$WORKER_PID" 2>/dev/null || true' EXIT
  for _ in $(seq 300); do
    python3 -c "import socket; socket.create_connection(('127.0.0.1', $PORT), timeout=1)" 2>/dev/null && break
    sleep 0.2
  done
  # The captures in the survey's order (the first is the frame), the static ones marked.
  $T -o survey.time "$F" submit --server "http://127.0.0.1:$PORT" --token "$TOKEN" --kind survey \
      --trajectory trajectory.tum "${STATICS[@]}" -o survey-out "${CAPS[@]}" >survey.log 2>&1 \
    || { cat survey.log; exit 1; }
  # The worker did the job's work: its CPU time and peak memory, read before it stops.
  WORKER_CPU=$(awk -v hz="$(getconf CLK_TCK)" '{print ($14 + $15) / hz}' "/proc/$WORKER_PID/stat")
  WORKER_RSS=$(awk '/VmHWM/ {print $2 / 1024}' "/proc/$WORKER_PID/status")
  kill "$SERVER_PID" "$WORKER_PID"; wait "$SERVER_PID" "$WORKER_PID" 2>/dev/null || true
  trap - EXIT
  SURVEY_ARGS=(--survey survey-out)
fi
python3 "$HERE/errors.py" mw open3d.json "${SURVEY_ARGS[@]}" "${CAPS[@]}"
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
if [ -n "${WORKER_CPU:-}" ]; then
  python3 - survey.time "$WORKER_CPU" "$WORKER_RSS" <<'PY'
import re, sys
t = open(sys.argv[1]).read()
w = re.search(r"Elapsed.*: (?:(\d+):)?(\d+):([0-9.]+)", t).groups()
wall = float(w[0] or 0) * 3600 + float(w[1]) * 60 + float(w[2])
print(f"survey job: {wall:.1f} s wall (the client's: uploads, the job, downloads); the worker "
      f"process {float(sys.argv[2]):.1f} s CPU, max RSS {float(sys.argv[3]):.0f} MiB")
PY
fi
