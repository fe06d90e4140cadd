# syntax=docker/dockerfile:1.6
# piano-serve image for a Ray cluster (KubeRay or `ray up`): the runtime image (docker/Dockerfile) plus the
# `scale` extra (Ray Serve, boto3) and wget, which KubeRay's default health probes call. Still no torch.
#
#   docker build -f docker/Dockerfile --build-context piano_model=../shared/piano_model -t piano-serve .
#   docker build -f deploy/ray/Dockerfile -t piano-serve-ray .
#
# Every node of the cluster runs this image, so each replica finds the package, the PIANO model file, the
# layer ONNX and the trained models at the absolute paths docker/Dockerfile sets (PIANO_SERVE_*).
ARG BASE=piano-serve
FROM ${BASE}
USER root
# The pins are those of pyproject.toml's `scale` extra: keep them in step.
RUN apt-get update && apt-get install -y --no-install-recommends wget && rm -rf /var/lib/apt/lists/* \
 && pip install "ray[serve]==2.61.0" "boto3==1.44.23" \
 && python -c "import service.scale.ray_app, sys; sys.exit('torch' in sys.modules)"
# The Serve config travels with the image for `piano-serve --ray --ray-config /app/deploy/ray/serve_config.yaml`.
COPY deploy/ray/serve_config.yaml /app/deploy/ray/serve_config.yaml
# Results must be shared between replicas: S3 by default here (bucket and endpoint come from the deployment).
ENV PIANO_SERVE_STORE_BACKEND=s3 \
    OMP_NUM_THREADS=1 \
    RAY_USAGE_STATS_ENABLED=0
USER piano
