#!/usr/bin/env bash
# The prepared GPU check: bf16-mixed training speed of the paper-size Swin-T (largest batch, torch.compile off
# and on), the CUDA grids and metrics against the CPU's, and the loader workers one GPU needs. One JSON object
# on stdout; at most 8 minutes on one H100 or H200 (a hard stop at 480 s). Without CUDA it says so and exits 0.
# Flags go to benchmarks/gpu_check.py (see its docstring). PYTHON picks the interpreter (default: .venv's).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
[ -x "$PYTHON" ] || PYTHON=python3
exec timeout 480 "$PYTHON" benchmarks/gpu_check.py "$@"
