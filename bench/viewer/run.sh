#!/usr/bin/env bash
# The 3D viewer's time to first picture and to full detail in view on a multi-million-point
# cloud (bench/viewer/viewer_bench.rs): prints the machine, the cloud's octree and a Markdown
# table for bench/RESULTS.md.
#   bench/viewer/run.sh [SCENE] [SCALE] [RUNS]        default: hall standard 3
# Needs Debian's chromium and chromium-driver (scripts/services.sh installs them).
set -euo pipefail
cd "$(dirname "$0")/../.."
if [ -x bench/machine.sh ]; then bench/machine.sh; else uname -a; nproc; free -g; fi
# Built as part of the workspace (the features every test build uses: nothing rebuilds).
cargo build -q --workspace --bin flyscan --example viewer_bench
target="${CARGO_TARGET_DIR:-target}"
FLYSCAN_BIN="$target/debug/flyscan" "$target/debug/examples/viewer_bench" "$@"
