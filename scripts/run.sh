#!/usr/bin/env bash
# Sets up, builds and runs Foresight on the default setup: a window when a
# display is available, headless otherwise. Extra arguments go to `foresight run`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
cargo build -p foresight
setup=assets/setups/sim-transfer-cube.toml
args=(run --setup "$setup")
if [ -z "${DISPLAY:-}${WAYLAND_DISPLAY:-}" ]; then
  # Three episodes of the shipped policy, then a report and a rerun recording.
  args+=(--headless --episodes 3 --report target/run/report.json --rrd target/run/run.rrd)
fi
target_dir=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
exec "$target_dir/debug/foresight" "${args[@]}" "$@"
