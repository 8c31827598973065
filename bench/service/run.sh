#!/usr/bin/env bash
# Service benchmarks: tus upload throughput over loopback vs writing the same bytes to disk,
# and process memory during the upload (server and client share the process; the client
# generates its bytes as it sends them). Sizes in MiB (default 1024 2048). Prints the
# machine and a Markdown table for bench/RESULTS.md.
set -euo pipefail
cd "$(dirname "$0")/../.."
if [ -x bench/machine.sh ]; then bench/machine.sh; else uname -a; nproc; free -g; fi
# The dev profile optimises every dependency (hyper, sha2, SQLite) at opt-level 3.
if [ $# -eq 0 ]; then set -- 1024 2048; fi
cargo run -q -p flyscan-server --example service_bench -- "$@"
