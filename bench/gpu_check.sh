#!/usr/bin/env bash
# The paper-scale GPU check (bench/gpu_check.py): CUDA fwd/bwd of small and a reduced-width
# llmi3d-7b at bf16, the /ground batching gain on the GPU, a DDP smoke; one JSON line.
#   bench/gpu_check.sh            on a CUDA machine
#   bench/gpu_check.sh --dry-run  on CPU, tiny sizes (what the tests run)
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PY:-.venv/bin/python}"
[ -x "$PY" ] || PY=python3
exec "$PY" -m bench.gpu_check "$@"
