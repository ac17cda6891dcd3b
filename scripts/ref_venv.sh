#!/usr/bin/env bash
# Creates the Python environment in which `owas bench --with-pytorch` runs the PyTorch reference
# (shared/reference/bench.py) side by side with owas: torch (CPU use only) + numpy + scipy +
# scikit-learn + safetensors from PyPI, pinned. torch's Linux wheel is large (GBs with its
# CUDA runtime packages, which the CPU benchmark does not use).
# Usage: scripts/ref_venv.sh [VENV_DIR]   (default /work/venvs/ref; owas looks there, or in
# $OWAS_REF_PYTHON for the interpreter)
set -euo pipefail
venv="${1:-/work/venvs/ref}"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install -q --disable-pip-version-check \
    torch==2.15.0 numpy==2.4.6 scipy==1.17.1 scikit-learn==1.9.1 safetensors==0.8.0
"$venv/bin/python" -c 'import torch, numpy, scipy, sklearn, safetensors; print("torch", torch.__version__, "numpy", numpy.__version__)'
