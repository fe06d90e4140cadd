"""The HTTP API: one module per concern, each with its router; the ``/v1`` routers check the API keys.

- :mod:`service.api.operations`: ``/healthz``, ``/readyz``, ``/metrics``;
- :mod:`service.api.inference`: ``POST /v1/layer``, ``/v1/mri``, ``/v1/rgb``, ``/v1/results/{id}/refit``;
- :mod:`service.api.results`: ``/v1/results/{id}`` and its files, ``/v1/label-table.*``;
- :mod:`service.api.running` (running a request as a job) and :mod:`service.api.deps` (what every route
  shares: the state, the API-key check of the ``/v1`` routers).
"""

from service.api import inference, operations, results

# Included by the app one by one: FastAPI keeps a router included into another router as one opaque route,
# and the request metrics label requests by their route's path template.
ROUTERS = (operations.router, inference.router, results.router)

__all__ = ["ROUTERS"]
