"""The Ray Serve application's earlier import path, ``service.ray_app:build``, kept for Serve configs that
name it; the application lives in :mod:`service.scale.ray_app`."""

from service.scale.ray_app import build

__all__ = ["build"]
