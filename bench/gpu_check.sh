#!/usr/bin/env bash
# Full-resolution training steps/s (SeaFeats, SeaCLIP) and two-model ensemble inference
# images/s on a GPU machine, bounded to under 10 minutes. Run from the repository root:
#   bash bench/gpu_check.sh              # on a machine with a CUDA GPU
#   bash bench/gpu_check.sh --cpu-smoke  # anywhere: toy sizes on the CPU, proves it runs
# Extra arguments go to bench/gpu_check.py (see --help there).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
[ -x "$PYTHON" ] || PYTHON=python3
LIMIT_S=${GPU_CHECK_LIMIT_S:-540}

if [[ " $* " != *" --cpu-smoke "* ]]; then
  if ! command -v nvidia-smi >/dev/null 2>&1 || ! nvidia-smi -L >/dev/null 2>&1; then
    echo "gpu_check: no NVIDIA GPU here (nvidia-smi finds none); try --cpu-smoke" >&2
    exit 2
  fi
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  if ! "$PYTHON" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    echo "gpu_check: torch in $PYTHON cannot use the GPU (CPU-only build?)" >&2
    exit 2
  fi
fi
echo "gpu_check: $(date -u +%FT%TZ), limit ${LIMIT_S} s"
timeout --signal=INT --kill-after=20 "$LIMIT_S" "$PYTHON" bench/gpu_check.py "$@"
