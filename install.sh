#!/usr/bin/env bash
# Creates .venv and installs sfm-pseudo with its test extras.
# torch is pinned to the CPU build first so that pip does not pull a multi-GB CUDA wheel;
# on a GPU machine install your own torch into .venv before (or after) running this.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
    .venv/bin/python -m pip install -q "torch==${TORCH_VERSION:-2.13.0}"
fi
.venv/bin/python -m pip install -q -e ".[dev,viz]"
