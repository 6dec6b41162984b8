#!/usr/bin/env bash
# The policy's CPU latency beside PyTorch's on this machine, in one run:
# `foresight bench policy --compare-pytorch` times Foresight, then runs
# core/scripts/bench_pytorch.py (the same network and algorithm in PyTorch)
# on the same thread count, and prints both with their ratio.
#
# PyTorch is large (several GB with its CUDA libraries), so it lives in a
# virtual environment of its own, never in the project's .venv:
# FORESIGHT_TORCH_VENV (default .venv-torch), made here on first use.
#
#   scripts/bench-pytorch.sh                 # the aloha preset, 2 threads
#   PRESET=real RUNS=5 scripts/bench-pytorch.sh
#   RAYON_NUM_THREADS=4 scripts/bench-pytorch.sh
#   scripts/bench-pytorch.sh --precision bf16   # also the bf16 decoder (AVX512-BF16)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${FORESIGHT_TORCH_VENV:-.venv-torch}
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c 'import torch, torchvision' 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet torch torchvision
fi
cargo build --release -p foresight
target_dir=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
"$target_dir/release/foresight" bench policy --preset "${PRESET:-aloha}" --runs "${RUNS:-5}" \
  --compare-pytorch "$venv/bin/python" "$@"
