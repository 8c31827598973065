#!/usr/bin/env bash
# Queue benchmarks: claim latency, idle wake-up latency, 1,000 no-op jobs drained by 4
# workers, on SQLite and PostgreSQL (started by scripts/services.sh). Prints the machine and
# a Markdown table for bench/RESULTS.md.
set -euo pipefail
cd "$(dirname "$0")/../.."
source scripts/services.sh
if [ -x bench/machine.sh ]; then bench/machine.sh; else uname -a; nproc; free -g; fi
# The dev profile optimises every dependency (sqlx, SQLite, tokio) at opt-level 3; the queue
# code itself is I/O-bound, so a release build (minutes on 2 cores) changes little.
cargo run -p flyscan-worker --example queue_bench
