"""The serving core behind the routes: per-route admission (bounded queues) and the pipeline worker processes."""
