#!/usr/bin/env bash
# Uploads at disk speed (not part of scripts/test): a 2 GiB tus upload into `flyscan serve`
# on the embedded default (SQLite and a local folder) over loopback, beside `dd conv=fsync`
# and `cp` + `sync` of the same bytes to the same disk, with the server's peak memory; then,
# unless S3=0, a smaller one into S3 on a moto server (scripts/services.sh starts it) beside
# a plain PUT to the same moto. Prints the machine and Markdown tables for bench/RESULTS.md.
# FLYSCAN_BIN picks the binary (default: a release build, built here if missing);
# BASELINE_BIN adds a second one (e.g. main's), measured back to back with it in the same run
# between the same peers. Extra arguments go to uploads.py (e.g. `--mib 512`).
set -euo pipefail
cd "$(dirname "$0")/../.."
target="${CARGO_TARGET_DIR:-$PWD/target}"
binary="${FLYSCAN_BIN:-$target/release/flyscan}"
if [ -z "${FLYSCAN_BIN:-}" ]; then
    cargo build --release --locked -p flyscan
fi
extra=()
if [ "${S3:-1}" != 0 ]; then
    export FLYSCAN_TEST_SKIP="postgres,openapi-validator,tuspy,tus-js,browser,initdb,tmpfs,deploy-validators"
    source scripts/services.sh
    extra=(--s3-endpoint "${FLYSCAN_TEST_S3_ENDPOINT:?moto is needed (scripts/services.sh); S3=0 skips it}"
           --s3-bucket "${FLYSCAN_TEST_S3_BUCKET}")
fi
bench/machine.sh
echo "- binary: $binary"
echo "- disk: $(df -T "${TMPDIR:-/tmp}" | awk 'NR==2 {print $1, $2}')"
binaries=(--binary "$binary")
if [ -n "${BASELINE_BIN:-}" ]; then
    echo "- baseline binary: $BASELINE_BIN"
    binaries=(--binary "baseline=$BASELINE_BIN" --binary "this=$binary")
fi
python3 bench/uploads/uploads.py "${binaries[@]}" --work "${TMPDIR:-/tmp}" "${extra[@]}" "$@"
