#!/usr/bin/env bash
# The built-in VLA on a GPU machine, from this checkout's .venv (bash scripts/setup.sh first; a CUDA
# build of torch 2.13.0 on that machine): CPU vs GPU chunk latency, synchronisations per rollout chunk,
# two smoke MOSAR iterations and 20 evaluation episodes on the GPU. Usage: bash scripts/gpu_check.sh [cuda:0]
set -euo pipefail
cd "$(dirname "$0")/.."
nvidia-smi -L >/dev/null 2>&1 || { echo "gpu_check: no NVIDIA GPU visible (nvidia-smi -L failed)" >&2; exit 2; }
export MUJOCO_GL=${MUJOCO_GL:-egl} HF_HUB_OFFLINE=1
.venv/bin/python scripts/gpu_check.py --device "${1:-cuda}"
