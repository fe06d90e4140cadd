#!/usr/bin/env bash
# Set up piano-serve in ./.venv and build the set-up-time artifacts (nothing here is committed):
#   artifacts/piano_layer.onnx   the PIANO layer as ONNX (embeds the model's template, so built locally)
#   artifacts/rgb/               MediaPipe hand models converted to ONNX (third-party weights)
# Usage: bash scripts/setup.sh [--dev]   (--dev adds test tools: pytest, ruff, node packages)
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
dev=0
[ "${1:-}" = "--dev" ] && dev=1

python=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$python" -m venv .venv
pip=".venv/bin/pip"
$pip install -q --upgrade pip
# torch (CPU) is needed at set-up to export the PIANO layer, and for training; the service runs without it.
$pip install -q "torch==2.13.0"
extras="train"
[ $dev = 1 ] && extras="train,dev"
$pip install -q -e ".[$extras]"

# The official model file: explicit PIANO_MODEL, else the user cache, else a checkout's ../shared copy,
# else download it from the official repository (needs internet).
if [ -z "${PIANO_MODEL:-}" ]; then
  cache="${XDG_CACHE_HOME:-$HOME/.cache}/piano/PIANO_RIGHT_dict.pkl"
  if [ -f "$cache" ]; then
    export PIANO_MODEL="$cache"
  elif [ -f "$root/../shared/piano_model/PIANO_RIGHT_dict.pkl" ]; then
    export PIANO_MODEL="$root/../shared/piano_model/PIANO_RIGHT_dict.pkl"
  else
    .venv/bin/piano fetch-model
    export PIANO_MODEL="$cache"
  fi
fi
echo "PIANO model: $PIANO_MODEL"

mkdir -p artifacts
.venv/bin/piano export-layer --out artifacts/piano_layer.onnx --n-shape 10
# MediaPipe Hands' palm detector and landmark model, and Holistic's pose detector, pose landmark and hand re-crop
# models (from the mediapipe==0.10.14 wheel on PyPI, cached in ~/.cache/piano/mediapipe) converted to ONNX and
# checked against the TFLite originals.
# Converted again when the converter's version (model_export.rgb.convert.CONVERTER_VERSION) has changed.
grep -q '"converter_version": 3,' artifacts/rgb/manifest.json 2>/dev/null \
  || .venv/bin/python -m model_export.rgb.convert --out artifacts/rgb --body

if [ $dev = 1 ] && command -v npm >/dev/null 2>&1; then
  (cd tools/gltf && npm ci --silent --no-audit --no-fund)
fi
echo "set-up complete"
