#!/usr/bin/env bash
# Checks that the policy core's `cuda` feature compiles, on a machine with no
# GPU and no system CUDA: NVIDIA's compiler and headers come from PyPI (the
# `nvidia-cuda-*` wheels, the same that PyTorch installs) into a virtual
# environment outside the repository, and candle's CUDA kernels are compiled
# to PTX by their build script. Nothing runs on a GPU here; timing `predict`
# on one is `foresight bench policy` on a build with `--features cuda`.
#
#   scripts/check-cuda.sh                       # what CI runs
#   CUDA_COMPUTE_CAP=89 scripts/check-cuda.sh   # PTX for another GPU (default 90, an H100)
#
# 13.2 is the newest CUDA that cudarc 0.19 (candle 0.11's) knows: it reads
# the version from `nvcc --version`.
set -euo pipefail
cd "$(dirname "$0")/.."
CUDA_VERSION=13.2.86
venv=${CUDA_VENV:-/var/cache/foresight/cuda-13.2}
if [ ! -x "$venv/bin/pip" ]; then
  python3 -m venv "$venv"
fi
# About 1 GB; pip keeps what is already there.
"$venv/bin/pip" install -q --disable-pip-version-check \
  "nvidia-cuda-nvcc==$CUDA_VERSION" "nvidia-cuda-runtime==$CUDA_VERSION" "nvidia-cuda-crt==$CUDA_VERSION" \
  "nvidia-nvvm==$CUDA_VERSION" "nvidia-cuda-cccl==13.2.*" "nvidia-cublas==13.*" "nvidia-curand==10.*"
cuda=$(echo "$venv"/lib/python3*/site-packages/nvidia/cu13)
if [ ! -x "$cuda/bin/nvcc" ]; then
  echo "check-cuda: no nvcc under $cuda after installing nvidia-cuda-nvcc==$CUDA_VERSION" >&2
  exit 1
fi
export CUDA_PATH=$cuda CUDA_HOME=$cuda PATH=$cuda/bin:$PATH
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
# `check` compiles everything, the kernels included, and links nothing: a
# binary to run wants a GPU machine anyway.
cargo check -p foresight-core --features cuda
echo "check-cuda: foresight-core --features cuda compiles (nvcc $CUDA_VERSION, compute capability $CUDA_COMPUTE_CAP)"
