#!/usr/bin/env bash
# Sets up, builds and runs the whole test suite (unit, bus, end to end).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
# The end-to-end tests start the real binary; build it first.
cargo build --workspace --bins
log=$(mktemp)
trap 'rm -f "$log"' EXIT
status=0
cargo test --workspace --no-fail-fast "$@" 2>&1 | tee "$log" || status=$?
# One closing line for the whole suite (cargo prints one per test binary).
awk '/^test result:/ { for (i = 1; i <= NF; i++) { if ($(i+1) ~ /^passed;?$/) p += $i; if ($(i+1) ~ /^failed;?$/) f += $i } }
     END { printf "tests: %d passed, %d failed\n", p, f }' "$log"
exit $status
