#!/usr/bin/env bash
# `make gpu-check`: the GPU check on a CUDA machine whose Python already has torch, Lightning,
# numpy, scipy and safetensors (no venv, no network). pytest, when missing, comes from the wheels
# `make gpu-prepare` put in .gpu/wheels (pure-Python wheels, unpacked into .gpu/site; nothing is
# installed into that Python). Output folder: $GPU_CHECK_OUT (default gpu_check/); arguments go
# to bench/gpu_check.py (e.g. --steps engine train).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! "$PY" -c "import pytest" 2>/dev/null; then
  if ! ls .gpu/wheels/*.whl >/dev/null 2>&1; then
    echo "gpu-check: pytest is missing and .gpu/wheels holds no wheels: run 'make gpu-prepare' where" \
         "there is a network and carry .gpu with the tree" >&2
    exit 2
  fi
  for w in .gpu/wheels/*.whl; do "$PY" -m zipfile -e "$w" .gpu/site; done
  export PYTHONPATH="$PWD/.gpu/site${PYTHONPATH:+:$PYTHONPATH}"
fi
exec "$PY" bench/gpu_check.py --out "${GPU_CHECK_OUT:-gpu_check}" "$@"
