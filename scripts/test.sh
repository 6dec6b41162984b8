#!/usr/bin/env bash
# Sets up, builds and runs the whole test suite (unit, bus, end to end).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
# The end-to-end tests start the real binary; build it first.
cargo build --workspace --bins
cargo test --workspace "$@"
