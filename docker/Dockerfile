# syntax=docker/dockerfile:1.6
# piano-serve runtime image: numpy + onnxruntime, no torch.
#
# Build from the repository root, giving the folder that holds the official PIANO model file
# (PIANO_RIGHT_dict.pkl, not redistributed here) as a named build context:
#
#   docker build -f docker/Dockerfile --build-context piano_model=../shared/piano_model -t piano-serve .
#   docker run --rm -p 8000:8000 piano-serve          # then: curl http://127.0.0.1:8000/readyz
#
# Stage 1 (builder) installs torch and runs the project's set-up step (scripts/setup.sh), which builds the
# set-up-time artifacts into artifacts/ (the PIANO layer as ONNX, which embeds the model's template and is
# therefore never committed, plus whatever else set-up converts). Stage 2 copies only those artifacts, the
# committed trained models and the model file into a slim image and installs the runtime dependencies.

FROM python:3.11-slim AS builder
WORKDIR /src
COPY . .
COPY --from=piano_model PIANO_RIGHT_dict.pkl /opt/piano_model/PIANO_RIGHT_dict.pkl
ENV PIANO_MODEL=/opt/piano_model/PIANO_RIGHT_dict.pkl PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN bash scripts/setup.sh \
 && test -f artifacts/piano_layer.onnx \
 && .venv/bin/pip wheel --no-deps --wheel-dir /wheels .

FROM python:3.11-slim AS runtime
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN useradd --system --create-home --home-dir /app piano
WORKDIR /app
COPY --from=builder /wheels /wheels
# Runtime dependencies only (pyproject's `dependencies`: no torch, no training extras).
RUN pip install /wheels/*.whl && rm -rf /wheels \
 && python -c "import service.app, sys; sys.exit('torch' in sys.modules)"
COPY --from=builder /src/artifacts /app/artifacts
COPY --from=builder /src/models /app/models
COPY --from=builder /opt/piano_model /app/piano_model
RUN mkdir -p /var/lib/piano && chown piano /var/lib/piano
ENV PIANO_MODEL=/app/piano_model/PIANO_RIGHT_dict.pkl \
    PIANO_SERVE_HOST=0.0.0.0 \
    PIANO_SERVE_PORT=8000 \
    PIANO_SERVE_LAYER_ONNX=/app/artifacts/piano_layer.onnx \
    PIANO_SERVE_LAYER_BACKEND=onnx \
    PIANO_SERVE_MRI_MODEL_DIR=/app/models/mri \
    PIANO_SERVE_RGB_MODEL_DIR=/app/models/rgb \
    PIANO_SERVE_RGB_DETECTOR_DIR=/app/artifacts/rgb \
    PIANO_SERVE_STORE_DIR=/var/lib/piano/results \
    PIANO_SERVE_TMP_DIR=/var/lib/piano/tmp \
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1
USER piano
EXPOSE 8000
VOLUME ["/var/lib/piano"]
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s \
  CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"
CMD ["piano-serve"]
