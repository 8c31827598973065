#!/usr/bin/env bash
# Prints the machine a benchmark ran on, as Markdown list items for bench/RESULTS.md:
# CPU model, cores, memory, rustc version, git commit (with "+dirty" for local changes).
set -euo pipefail
cd "$(dirname "$0")/.."
cpu=$(grep -m1 'model name' /proc/cpuinfo 2>/dev/null | cut -d: -f2- | sed 's/^ *//' || true)
cores=$(nproc 2>/dev/null || echo "?")
mem=$(awk '/MemTotal/ {printf "%.1f GiB", $2 / 1048576}' /proc/meminfo 2>/dev/null || echo "?")
rustc_v=$(rustc --version 2>/dev/null || echo "rustc not found")
commit=$(git rev-parse --short HEAD 2>/dev/null || echo "unknown")
if [ -n "$(git status --porcelain --untracked-files=no 2>/dev/null)" ]; then commit="$commit+dirty"; fi
load=$(cut -d' ' -f1-3 /proc/loadavg 2>/dev/null || echo "?")
echo "- CPU: ${cpu:-unknown} (${cores} cores)"
echo "- memory: ${mem}"
echo "- rustc: ${rustc_v}"
echo "- commit: ${commit}"
echo "- load average at start: ${load}"
