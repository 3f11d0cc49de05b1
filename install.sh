#!/usr/bin/env bash
# Creates .venv and installs sfm-pseudo with its test extras.
# torch is pinned first (TORCH_VERSION, default 2.13.0) unless .venv has one. Which build pip
# picks depends on its indexes: TORCH_INDEX=https://download.pytorch.org/whl/cpu forces the
# CPU build (plain PyPI serves the CUDA one on Linux). On a GPU machine install your own torch
# into .venv before running this.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
    .venv/bin/python -m pip install -q ${TORCH_INDEX:+--index-url "$TORCH_INDEX"} "torch==${TORCH_VERSION:-2.13.0}"
fi
.venv/bin/python -m pip install -q -e ".[dev,viz]"
