#!/usr/bin/env bash
# bench/gpu_check.py (its docstring says what it checks) from the repository root, stopped at 8 minutes.
cd "$(dirname "$0")/.." && exec timeout 480 "${PYTHON:-python}" bench/gpu_check.py "$@"
