#!/usr/bin/env bash
# The GPU check of issue 49 in one command of at most 8 minutes, on a machine with a CUDA
# device and the DDAD sample: guided matching on the GPU against the CPU
# (benchmarks/bench_device.py), its table in benchmarks/results/device.md.
#
#   bash benchmarks/device_check.sh [REALDATA]      (default ../shared/realdata)
#
# It uses .venv when there is one whose torch sees CUDA, else the python on PATH (a CUDA torch
# installed there); the package's other dependencies must be installed (./install.sh, then
# pip install torch from the CUDA index). The CPU path never needs this.
set -euo pipefail
cd "$(dirname "$0")/.."
REALDATA=${1:-../shared/realdata}
PY=python3
for cand in .venv/bin/python python3 python; do
  if command -v "$cand" >/dev/null 2>&1 &&
    "$cand" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
    PY=$cand
    break
  fi
done
"$PY" -c 'import torch; print("torch", torch.__version__, "cuda", torch.cuda.is_available())'
"$PY" -c 'import sfm_pseudo' 2>/dev/null || "$PY" -m pip install --no-deps -e . -q
mkdir -p benchmarks/results
timeout 480 "$PY" benchmarks/bench_device.py --realdata "$REALDATA" --device cuda \
  --markdown benchmarks/results/device.md
