#!/usr/bin/env bash
# Set up (first run) and start the service on http://127.0.0.1:8000 with the trained models.
# Usage: bash scripts/serve.sh [--host H] [--port P]; settings via PIANO_SERVE_* environment variables or .env.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
# numpy's BLAS threads buy nothing on the fits' small matrices and thrash against onnxruntime's and each other's
# under load (a bone fit took 5.7 s instead of 1.1 s on a busy 2-core machine); onnxruntime keeps its own pool.
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"
exec .venv/bin/piano-serve "$@"
