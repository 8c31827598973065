#!/usr/bin/env bash
# A time-bounded libFuzzer run of every target (or of those named), where cargo-fuzz is
# installed: FLYSCAN_FUZZ_SECONDS per target (default 10), over the seed corpus (made first),
# with the limits of README.md (2 GiB, 10 s an input). A crash fails the run and leaves its
# input in fuzz/artifacts/<target>/. Without cargo-fuzz it says so and exits 0: cargo-fuzz is
# not on the development machines (it needs nightly compiler flags; see README.md for the
# RUSTC_BOOTSTRAP route on stable).
# Usage: fuzz/run_bounded.sh [target...]
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
seconds="${FLYSCAN_FUZZ_SECONDS:-10}"
if ! cargo fuzz --version >/dev/null 2>&1; then
    echo "fuzz/run_bounded.sh: skipped: cargo-fuzz is not installed (cargo install cargo-fuzz)"
    exit 0
fi
"$here/seed_corpus.sh" >/dev/null
cd "$here"
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
    mapfile -t targets < <(RUSTC_BOOTSTRAP=1 cargo fuzz list)
fi
for t in "${targets[@]}"; do
    echo "== $t: ${seconds} s"
    RUSTC_BOOTSTRAP=1 cargo fuzz run "$t" "corpus/$t" -- \
        -max_total_time="$seconds" -rss_limit_mb=2048 -timeout=10
done
