#!/usr/bin/env bash
# Load benchmark (not part of scripts/test): one `flyscan serve --workers 0` and two
# `flyscan worker` processes (two jobs at a time each), 50 concurrent tus uploads (half of
# them cut off mid-body and resumed) and 1,000 `validate` jobs, on SQLite and on PostgreSQL
# (a fresh database from scripts/services.sh). Prints the machine and, per backend, the
# details and a Markdown row for bench/RESULTS.md. Extra arguments go to load.py for both
# backends (e.g. `--jobs 300 --uploads 20`); BACKENDS="sqlite" runs one.
set -euo pipefail
cd "$(dirname "$0")/../.."
export FLYSCAN_TEST_SKIP="${FLYSCAN_TEST_SKIP:-s3,openapi-validator,tuspy,tus-js,browser,initdb,tmpfs,deploy-validators}"
target="${CARGO_TARGET_DIR:-$PWD/target}"
# The dev profile optimises every dependency (hyper, sqlx, SQLite, image decoding) at
# opt-level 3; a release build takes 12–15 minutes on these machines.
cargo build --workspace --locked --bin flyscan
binary="${FLYSCAN_BIN:-$target/debug/flyscan}"
source scripts/services.sh
if [ -x bench/machine.sh ]; then bench/machine.sh; else uname -a; nproc; fi
status=0
for backend in ${BACKENDS:-sqlite postgres}; do
    echo "== $backend"
    extra=()
    if [ "$backend" = postgres ]; then
        extra=(--database-url "${FLYSCAN_TEST_DATABASE_URL:?PostgreSQL is needed (scripts/services.sh)}")
    fi
    python3 bench/load/load.py --binary "$binary" --backend "$backend" "${extra[@]}" "$@" || status=1
done
exit $status
