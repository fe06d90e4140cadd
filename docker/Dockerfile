# syntax=docker/dockerfile:1.6
# piano-serve runtime image: numpy + onnxruntime, no torch, and nothing derived from the PIANO model file.
#
#   docker build -f docker/Dockerfile -t piano-serve .
#   docker run --rm -p 8000:8000 -v /path/to/piano_model:/models:ro piano-serve
#   docker run --rm -p 8000:8000 -v piano-data:/var/lib/piano -e PIANO_FETCH_MODEL=1 piano-serve   # or fetch it
#   curl http://127.0.0.1:8000/readyz
#
# The official PIANO model file (PIANO_RIGHT_dict.pkl, from https://github.com/reyuwei/PIANO_model) is not
# redistributable: it is mounted at run time (PIANO_MODEL, default /models/PIANO_RIGHT_dict.pkl) or, with
# PIANO_FETCH_MODEL=1, downloaded at first start into the volume (docker/entrypoint.sh); never copied into the
# image, so the image can be pushed. The layer runs on its numpy backend (the ONNX layer would embed
# the model's template and needs torch to export; both backends give the same numbers, tests/service/
# test_layer_backends.py). Stage 1 (builder) converts the third-party MediaPipe hand models to ONNX (no torch)
# and builds the wheel; stage 2 installs the runtime dependencies and copies the committed trained models.
# tests/docker/test_recipe.py runs stage 2's steps in a clean virtual environment where docker cannot run.

FROM python:3.11-slim AS builder
WORKDIR /src
COPY . .
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN pip install ".[convert]" \
 && python -m model_export.rgb.convert --out artifacts/rgb --body \
 && pip wheel --no-deps --wheel-dir /wheels .

FROM python:3.11-slim AS runtime
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN useradd --system --create-home --home-dir /app piano
WORKDIR /app
COPY --from=builder /wheels /wheels
# Runtime dependencies only (pyproject's `dependencies`: no torch, no training extras).
RUN pip install /wheels/*.whl && rm -rf /wheels \
 && python -c "import service.app, sys; sys.exit('torch' in sys.modules)"
COPY --from=builder /src/artifacts/rgb /app/artifacts/rgb
COPY --from=builder /src/models /app/models
COPY docker/entrypoint.sh /usr/local/bin/piano-entrypoint
RUN mkdir -p /var/lib/piano /models && chown piano /var/lib/piano
ENV PIANO_MODEL=/models/PIANO_RIGHT_dict.pkl \
    XDG_CACHE_HOME=/var/lib/piano/cache \
    PIANO_SERVE_HOST=0.0.0.0 \
    PIANO_SERVE_PORT=8000 \
    PIANO_SERVE_LAYER_BACKEND=numpy \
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
# Ready, not only alive: every route's models loaded and its queue taking work (503 otherwise).
HEALTHCHECK --interval=30s --timeout=5s --start-period=120s \
  CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"
ENTRYPOINT ["piano-entrypoint"]
CMD ["piano-serve"]
