#!/usr/bin/env bash
# pi0.5 on a GPU machine with Python >= 3.12 and a package index: installs LeRobot 0.6.x beside this
# project in a fresh venv, then runs scripts/gpu_check_pi05.py (LeRobot's pi05 vs ours from the same
# random weights, max |diff| <= 1e-3 in fp32; one MOSAR minibatch at pi0.5 size in bf16).
# Usage: bash scripts/gpu_check_pi05.sh [VENV_DIR]    (needs ~20 GB of GPU memory and ~15 GB of RAM)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.12}
VENV=${1:-.venv-pi05}
command -v "$PY" >/dev/null || { echo "gpu_check_pi05: needs Python >= 3.12 (LeRobot 0.6.x); set PYTHON=..." >&2; exit 2; }
nvidia-smi -L >/dev/null 2>&1 || { echo "gpu_check_pi05: no NVIDIA GPU visible (nvidia-smi -L failed)" >&2; exit 2; }
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
"$VENV/bin/pip" install -q --upgrade pip
"$VENV/bin/pip" install -q "lerobot[pi]>=0.6,<0.7"      # brings a CUDA torch and transformers 5
"$VENV/bin/pip" install -q --no-deps -e .
"$VENV/bin/pip" install -q tyro rich safetensors "peft>=0.17" tokenizers
HF_HUB_OFFLINE=1 "$VENV/bin/python" scripts/gpu_check_pi05.py "${@:2}"
