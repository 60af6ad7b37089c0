#!/usr/bin/env bash
# Create .venv and install usseg with everything it needs (CPU torch unless a GPU is present).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip 2>&1 | grep -v "is ignored" || true
if ! python -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    python -m pip install -q "torch>=2.2"                       # CUDA build
  elif ls /opt/wheels/torch-*+cpu-* >/dev/null 2>&1; then
    python -m pip install -q "torch==2.13.0"                    # CPU build on local disk
  else
    python -m pip install -q torch --index-url https://download.pytorch.org/whl/cpu
  fi
fi
python -m pip install -q -e '.[test]' 2>&1 | grep -v "is ignored" || true
python -c "import usseg, torch, onnxruntime, mujoco, numba, cv2; print('usseg set up: torch', torch.__version__, '| cuda', torch.cuda.is_available())"
