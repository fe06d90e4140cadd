"""Scaling out: the service as a Ray Serve application (``service.scale.ray_app:build``)."""
