#!/usr/bin/env bash
# Time to write a cloud as COPC (bench/copc/copc_bench.rs), then laspy's CopcReader opening
# the file (bench/copc/check_laspy.py): prints the machine and Markdown for bench/RESULTS.md.
#   bench/copc/run.sh [SOURCE] [RUNS]      default: sim:hall:standard 3
# SOURCE: a scan file (a rectification's rectified.e57, ...) or sim:SCENE:SCALE (that
# capture's scan in W). The Python check needs `pip install laspy lazrs` (PYTHON to choose
# the interpreter); without laspy it is skipped, saying so.
set -euo pipefail
cd "$(dirname "$0")/../.."
source="${1:-sim:hall:standard}"
runs="${2:-3}"
if [ -x bench/machine.sh ]; then bench/machine.sh; else uname -a; nproc; free -g; fi
# Built as part of the workspace (the features every test build uses: nothing rebuilds).
cargo build -q --workspace --example copc_bench
target="${CARGO_TARGET_DIR:-target}"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
out="$work/cloud.copc.laz"
"$target/debug/examples/copc_bench" "$source" "$out" "$runs"
python="${PYTHON:-python3}"
if "$python" -c 'import laspy, lazrs' 2>/dev/null; then
  echo
  "$python" bench/copc/check_laspy.py "$out"
else
  echo "laspy/lazrs not installed for $python: the laspy check was skipped"
fi
