"""The service as a Ray Serve application: the FastAPI app as the ingress, each ONNX model its own deployment.

    proxy (every node) -> PianoIngress (FastAPI app of service.app, N replicas)
                              -> model_piano_layer, model_mri_encoder, model_rgb_* (M replicas each)

- The ingress runs the very app of single-process mode (:func:`service.app.create_app`) with one difference,
  :class:`RayServiceState`: where the service would put a :class:`service.runtime.batcher.DynamicBatcher` in front of
  a model, it gets a :class:`RemoteModel`, an ``Infer``-style callable whose call is a deployment handle call.
  Pipelines and routes cannot tell the difference.
- Each model deployment batches with Ray Serve's own ``@serve.batch`` (rows counted with ``batch_size_fn``,
  requests of different input shapes run as separate model calls), sized by ``user_config``.
- Replicas, CPUs and autoscaling come from the Serve config file (``deploy/ray/serve_config.yaml``).
- Results must be shared by every ingress replica: use ``store_backend=s3`` (:mod:`service.storage.s3`). With the
  local store each replica keeps its own directory and a result is found only by the replica that made it.
  With S3, a running job's progress is written to the bucket too, so its status URL answers 202 through any
  replica (:meth:`RayServiceState.publish_status`).
- Resilience: a model call lost with its replica (node failure) is retried on another replica; Serve's proxy
  answers a request whose ingress replica died with an error; nothing waits forever.

Every response carries ``X-Piano-Node`` (the Ray node of the ingress replica that answered) and, for the layer
path, ``X-Piano-Model-Node`` (the node(s) whose model replica ran the request), so operators and tests can see
where requests ran. They are Ray node ids (opaque), never IP addresses.

Started by ``piano-serve --ray`` (which runs ``serve run`` on the config file), ``serve run`` or ``serve deploy``;
``build(args)`` is the application builder the config file names. Imports ``ray``: only Ray mode loads this.
"""

from __future__ import annotations

import asyncio
import contextvars
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from ray import serve
from ray.exceptions import RayActorError
from ray.serve.exceptions import BackPressureError, DeploymentUnavailableError, ReplicaUnavailableError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.config import Settings
from service.errors import ServiceError
from service.runtime.batcher import QueueFullError, batch_policy, rows_of, run_grouped
from service.runtime.pipelines import MRI_BONENET, MRI_ENCODER, MRI_FINE_BONENET, MRI_FINGER_POSE
from service.state import Job, ServiceState
from service.storage.store import LocalDiskStore

log = logging.getLogger("piano_serve")

Arrays = dict[str, np.ndarray]

ROOT = Path(__file__).resolve().parents[2]  # the directory holding service/ (the checkout or site-packages)
DEFAULT_CONFIG = ROOT / "deploy" / "ray" / "serve_config.yaml"
INGRESS_NAME = "PianoIngress"
LAYER = "piano_layer"
PATH_FIELDS = ("model_path", "layer_onnx", "mri_model_dir", "rgb_model_dir", "rgb_detector_dir", "store_dir", "tmp_dir")
# A dead replica is retried this many times: model calls are pure functions, so a retry is always safe.
RETRIES_ON_REPLICA_LOSS = 3
STATUS_EVERY_S = 2.0  # shared job status: written on every stage change, and at most this often otherwise


def deployment_name(model: str) -> str:
    """The Serve deployment serving model ``model`` (the name the config file's ``deployments`` use)."""
    return f"model_{model}"


def node_label() -> str:
    """This process's Ray node id, shortened (enough to tell nodes apart; ``ray list nodes`` has the full id)."""
    import ray

    return ray.get_runtime_context().get_node_id()[:16]


# -- batching inside a model replica ---------------------------------------------------------------------------


def _batch_rows(requests: list[Arrays]) -> int:
    return sum(rows_of(r) for r in requests)


class ModelDeployment:
    """One ONNX model (or the PIANO layer) behind ``@serve.batch``; a Serve deployment per model.

    Args:
        model: the service's name for it (``piano_layer``, ``mri_encoder``, ``rgb_<file stem>``).
        path: the ONNX file (None for the PIANO layer, which :func:`service.runtime.layer.load_layer` finds from
            settings).
        settings: ``Settings`` overrides (paths already absolute).
    """

    def __init__(self, model: str, path: str | None, settings: dict[str, Any]) -> None:
        self.model = model
        self.settings = Settings(**settings)
        if model == LAYER:
            from piano.model import PianoModel
            from service.runtime.layer import load_layer

            piano = PianoModel.load(self.settings.model_path)
            self.infer, self.info = load_layer(
                piano, self.settings.layer_backend, self.settings.layer_onnx, self.settings.onnx_threads
            )
        else:
            from piano.runtime import OnnxModel

            self.infer = OnnxModel(str(path), intra_threads=self.settings.onnx_threads)
            self.info = {"path": str(path)}
        self.node = node_label()
        # One model call at a time per replica (onnxruntime uses its own threads); the event loop stays free
        # for Serve's health checks and for forming the next batch.
        self._pool = ThreadPoolExecutor(1, thread_name_prefix=f"model-{model}")
        max_batch_size, max_queue_delay_s = batch_policy(self.settings)
        self.reconfigure({"max_batch_size": max_batch_size, "batch_wait_timeout_s": max_queue_delay_s})
        log.info("model %s ready on node %s (%s)", model, self.node, self.info)

    def reconfigure(self, user_config: dict[str, Any] | None) -> None:
        """``user_config`` from the Serve config: ``max_batch_size`` (rows), ``batch_wait_timeout_s``."""
        user_config = user_config or {}
        if "max_batch_size" in user_config:
            self.max_batch_size = max(1, int(user_config["max_batch_size"]))
            self._batched.set_max_batch_size(self.max_batch_size)  # type: ignore[attr-defined]  # serve.batch's
        if "batch_wait_timeout_s" in user_config:
            self._batched.set_batch_wait_timeout_s(float(user_config["batch_wait_timeout_s"]))  # type: ignore[attr-defined]

    @serve.batch(max_batch_size=32, batch_wait_timeout_s=0.002, batch_size_fn=_batch_rows)
    async def _batched(self, requests: list[Arrays]) -> list[Arrays]:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._pool, run_grouped, self.infer, requests)

    async def __call__(self, inputs: Arrays) -> dict[str, Any]:
        """``{"outputs": this request's rows of every output, "node": where it ran}``."""
        inputs = {name: np.ascontiguousarray(a) for name, a in inputs.items()}
        if rows_of(inputs) > self.max_batch_size:
            # Larger than a batch on its own: run it alone, as the in-process batcher does.
            outputs = await asyncio.get_running_loop().run_in_executor(self._pool, self.infer, inputs)
        else:
            outputs = await self._batched(inputs)
        return {"outputs": outputs, "node": self.node}

    def describe(self) -> dict[str, Any]:
        return {"model": self.model, "node": self.node, **self.info}


# -- the ingress side: models through deployment handles ------------------------------------------------------

# The model nodes one HTTP request's model calls ran on (set per request by NodeHeaderMiddleware).
_model_nodes: contextvars.ContextVar[set[str] | None] = contextvars.ContextVar("piano_model_nodes", default=None)


def _replica_lost(exc: BaseException) -> bool:
    return isinstance(exc, RayActorError | ReplicaUnavailableError)


class RemoteModel:
    """A model deployment as the service's batcher: ``submit(inputs) -> Future`` and blocking ``__call__``.

    The queue bound of the in-process batcher becomes a bound on calls in flight from this ingress replica
    (plus Serve's ``max_queued_requests`` on the deployment); either answers 503 + Retry-After. Calls lost
    with a replica (node failure) are retried on another replica.
    """

    def __init__(
        self,
        handle: Any,
        name: str,
        *,
        max_batch_size: int,
        max_in_flight: int,
        retry_after_s: float,
        timeout_s: float = 300.0,
        on_reply: Callable[[str], None] | None = None,
    ) -> None:
        self.handle = handle
        self.name = name
        self.max_batch_size = max_batch_size  # reported in "models"; the deployment's user_config rules
        self.max_in_flight = max_in_flight
        self.retry_after_s = retry_after_s
        self.timeout_s = timeout_s
        self.on_reply = on_reply
        self._in_flight = 0
        self._lock = threading.Lock()
        self._closed = False

    @property
    def queue_depth(self) -> int:
        """Calls sent and not yet answered."""
        return self._in_flight

    def _enter(self) -> None:
        with self._lock:
            if self._closed:
                raise ServiceError(503, "model_unavailable", f"the {self.name} model is shutting down")
            if self._in_flight >= self.max_in_flight:
                raise QueueFullError(self.name, self.retry_after_s)
            self._in_flight += 1

    def _leave(self) -> None:
        with self._lock:
            self._in_flight -= 1

    def _translate(self, exc: BaseException) -> BaseException:
        if isinstance(exc, BackPressureError):
            return QueueFullError(self.name, self.retry_after_s)
        if isinstance(exc, TimeoutError):
            return ServiceError(504, "model_timeout", f"the {self.name} model did not answer in {self.timeout_s:g} s")
        if _replica_lost(exc) or isinstance(exc, DeploymentUnavailableError):
            return ServiceError(
                503,
                "model_unavailable",
                f"no {self.name} model replica is reachable; retry later",
                headers={"Retry-After": str(int(max(1, self.retry_after_s)))},
            )
        return exc  # errors raised by the model itself arrive as their own classes (InvalidInputError, ...)

    def _reply(self, reply: dict[str, Any]) -> Arrays:
        if self.on_reply is not None:
            self.on_reply(reply["node"])
        return reply["outputs"]

    async def call_async(self, inputs: Arrays, nodes: set[str] | None = None) -> Arrays:
        """Await the model's outputs for ``inputs`` (on the replica's event loop)."""
        self._enter()
        try:
            for attempt in range(RETRIES_ON_REPLICA_LOSS + 1):
                try:
                    reply = await asyncio.wait_for(self.handle.remote(inputs), self.timeout_s)
                    break
                except Exception as exc:
                    if not _replica_lost(exc) or attempt == RETRIES_ON_REPLICA_LOSS:
                        raise self._translate(exc) from exc
                    log.warning("%s replica lost (%s); retrying", self.name, type(exc).__name__)
                    await asyncio.sleep(0.2 * (attempt + 1))
        finally:
            self._leave()
        if nodes is not None:
            nodes.add(reply["node"])
        return self._reply(reply)

    def __call__(self, inputs: Arrays) -> Arrays:
        """Blocking call, for job threads (never on the event loop)."""
        self._enter()
        try:
            for attempt in range(RETRIES_ON_REPLICA_LOSS + 1):
                try:
                    reply = self.handle.remote(inputs).result(timeout_s=self.timeout_s)
                    break
                except Exception as exc:
                    if not _replica_lost(exc) or attempt == RETRIES_ON_REPLICA_LOSS:
                        raise self._translate(exc) from exc
                    log.warning("%s replica lost (%s); retrying", self.name, type(exc).__name__)
                    time.sleep(0.2 * (attempt + 1))
        finally:
            self._leave()
        return self._reply(reply)

    def submit(self, inputs: Arrays) -> Future:
        """Start a call; the future resolves to the outputs (as DynamicBatcher.submit). On the event loop
        (the routes) the call is a task there; from any other thread it runs in a helper thread."""
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return _helper_pool().submit(self, inputs)
        future: Future = Future()
        task = loop.create_task(self.call_async(inputs, _model_nodes.get()))

        def settle(done: asyncio.Task) -> None:
            if done.cancelled():
                future.cancel()
            elif done.exception() is not None:
                future.set_exception(done.exception())
            else:
                future.set_result(done.result())

        task.add_done_callback(settle)
        return future

    def close(self) -> None:
        with self._lock:
            self._closed = True


_helper: ThreadPoolExecutor | None = None
_helper_lock = threading.Lock()


def _helper_pool() -> ThreadPoolExecutor:
    global _helper
    with _helper_lock:
        if _helper is None:
            _helper = ThreadPoolExecutor(8, thread_name_prefix="remote-model")
        return _helper


class RayServiceState(ServiceState):
    """:class:`service.state.ServiceState` whose models are Serve deployments instead of local batchers.

    A model is matched to a deployment by the service's name for it (``piano_layer``, ``mri_encoder``,
    ``rgb_palm``, ...) or by its ONNX file; a model with no deployment keeps a local batcher in the ingress
    (logged). With a shared store, running jobs publish their progress there (:meth:`publish_status`).
    """

    def __init__(self, settings: Settings, handles: dict[str, Any], paths: dict[str, str]) -> None:
        # The pipelines stay in the ingress's job threads: their models are the Serve deployments.
        super().__init__(settings.model_copy(update={"pipeline_mode": "thread"}))
        # Progress of running jobs is shared through the store when the store is shared (S3).
        self.shared_status = not isinstance(self.store, LocalDiskStore)
        self.handles = handles
        self.paths = {str(Path(p).resolve()): name for name, p in paths.items()}
        self.remote: list[RemoteModel] = []
        from prometheus_client import Counter

        self.remote_calls = Counter(
            "piano_remote_model_calls",
            "model calls answered by a Ray Serve model replica, by model and node",
            ["model", "node"],
            registry=self.metrics.registry,
        )

    # -- job status every replica can see -----------------------------------------------------------------------

    def new_job(self, job_id: str, kind: str) -> Job:
        """A job whose progress is also written to the shared store, so that polling its status URL through
        any replica answers 202 with the progress (not 404) until ``result.json`` or the failure is there."""
        job = super().new_job(job_id, kind)
        if self.shared_status:
            local_update = job.update
            last: list[Any] = [0.0, ""]  # time and stage of the last status written

            def update(stage: str, progress: float) -> None:
                local_update(stage, progress)
                now = time.monotonic()
                if stage != last[1] or now - last[0] >= STATUS_EVERY_S:
                    last[:] = [now, stage]
                    self.publish_status(job)

            job.update = update  # type: ignore[method-assign]
        return job

    def publish_status(self, job: Job) -> None:
        """Write the job's status where the results route of every replica looks for a job's outcome
        (``error.json`` carries its own ``http_status``; 202 here). Runs in the job's own thread, so it is
        ordered before the job's real outcome, which replaces it (``result.json`` is read first anyway)."""
        from service import results

        doc = job.status_doc() | {
            "updated_at": round(time.time(), 3),  # a job whose replica died stops updating: clients can tell
            "http_status": 202,
        }
        try:
            self.store.put(job.id, results.ERROR_JSON, results.dumps(doc))
        except Exception as exc:  # never fail the job for its progress report (deleted result, store hiccup)
            log.debug("job status not published: %s", type(exc).__name__)

    def make_batcher(self, infer, name: str):
        path = getattr(infer, "path", None)
        target = name if name in self.handles else self.paths.get(str(Path(path).resolve())) if path else None
        if target is None:
            log.warning("model %s has no Ray Serve deployment; batching it inside the ingress", name)
            return super().make_batcher(infer, name)
        s = self.settings
        remote = RemoteModel(
            self.handles[target],
            name,
            max_batch_size=batch_policy(s)[0],
            max_in_flight=s.max_queue_size,
            retry_after_s=s.retry_after_s,
            on_reply=lambda node: self.remote_calls.labels(name, node).inc(),
        )
        self.metrics.track_queue(name, lambda: remote.queue_depth)
        self.remote.append(remote)
        return remote  # the local ``infer`` is dropped here: the deployment holds the model

    def close(self) -> None:
        for remote in self.remote:
            remote.close()
        super().close()


class NodeHeaderMiddleware:
    """Adds ``X-Piano-Node`` (ingress node) and ``X-Piano-Model-Node`` (model nodes) to every response."""

    def __init__(self, app: ASGIApp, node: str) -> None:
        self.app = app
        self.node = node.encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        nodes: set[str] = set()
        token = _model_nodes.set(nodes)

        async def send_with_nodes(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [*message.get("headers", []), (b"x-piano-node", self.node)]
                if nodes:
                    headers.append((b"x-piano-model-node", ",".join(sorted(nodes)).encode()))
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, send_with_nodes)
        finally:
            _model_nodes.reset(token)


@serve.ingress()
class PianoIngress:
    """The FastAPI app of single-process mode, built in each replica around :class:`RayServiceState`."""

    def __init__(self, settings: dict[str, Any], models: dict[str, Any], paths: dict[str, str]) -> None:
        self._settings = dict(settings)
        self._models = models
        self._paths = paths

    def __serve_build_asgi_app__(self) -> ASGIApp:
        from service.app import create_app

        settings = Settings(**self._settings)
        if settings.store_backend == "local":
            # Replicas must not share one local directory (each indexes only its own results).
            replica = serve.get_replica_context().replica_id.unique_id
            settings = settings.model_copy(update={"store_dir": settings.store_dir / f"replica-{replica}"})
            log.warning("store_backend=local under Ray: results are kept per replica; use store_backend=s3")
        state = RayServiceState(settings, self._models, self._paths)
        app = create_app(settings, state=state)
        app.add_middleware(NodeHeaderMiddleware, node=node_label())
        return app


# -- building the application ----------------------------------------------------------------------------------


def resolve_settings(overrides: dict[str, Any] | None, root: Path = ROOT) -> dict[str, Any]:
    """Settings for every replica: environment + ``overrides``, relative paths made absolute against ``root``
    (replicas run in Ray's own working directories, not where ``serve run`` was started)."""
    settings = Settings(**(overrides or {}))
    resolved = dict(overrides or {})
    for field in PATH_FIELDS:
        value = getattr(settings, field)
        if value is not None:
            path = Path(value).expanduser()
            resolved[field] = str(path if path.is_absolute() else root / path)
    return resolved


def discover_models(settings: Settings) -> dict[str, str | None]:
    """The models to deploy, by the service's names for them: the PIANO layer always; the MRI encoder, bone net
    and fine bone net if their files exist; the photo models if the photo pipeline (``piano.rgb``) is installed
    and their files exist."""
    models: dict[str, str | None] = {LAYER: None}
    for name, path in (
        ("mri_encoder", settings.mri_model_dir / MRI_ENCODER),
        ("mri_bonenet", settings.mri_model_dir / MRI_BONENET),
        ("mri_bonenet_fine", settings.mri_model_dir / MRI_FINE_BONENET),
        ("mri_finger_pose", settings.mri_model_dir / MRI_FINGER_POSE),
    ):
        if path.is_file():
            models[name] = str(path)
    try:
        from piano.rgb import pipeline as rgb
    except ImportError:
        return models
    for name, path in (
        ("rgb_palm", settings.rgb_detector_dir / rgb.PALM_FILE),
        ("rgb_landmarks", settings.rgb_detector_dir / rgb.LANDMARK_FILE),
        ("rgb_lift", settings.rgb_model_dir / rgb.LIFT_FILE),
    ):
        if path.is_file():
            models[name] = str(path)
    return models


def build(args: dict[str, Any] | None = None) -> Any:
    """The Serve application builder named by the config file (``import_path: service.scale.ray_app:build``).

    ``args``: ``settings`` (``Settings`` field overrides; ``PIANO_SERVE_*`` environment variables apply too),
    ``models`` (``auto``, default: every model whose file exists; or a list of names to deploy).
    Deployment options (replicas, CPUs, autoscaling, ``user_config``) come from the config file.
    """
    args = dict(args or {})
    overrides = resolve_settings(args.get("settings"))
    settings = Settings(**overrides)
    models = discover_models(settings)
    wanted = args.get("models", "auto")
    if wanted != "auto":
        unknown = set(wanted) - set(models)
        if unknown:
            raise ValueError(f"cannot deploy {sorted(unknown)}: no such model file (have {sorted(models)})")
        models = {name: path for name, path in models.items() if name in wanted or name == LAYER}
    deployment = serve.deployment(
        ModelDeployment,
        max_ongoing_requests=64,
        max_queued_requests=max(1, settings.max_queue_size),
    )
    # CPU shares are scheduling tokens: the defaults let the layer, the photo models and the ingress share
    # two cores; the config file sets real shares per deployment on a cluster.
    handles = {
        name: deployment.options(
            name=deployment_name(name), ray_actor_options={"num_cpus": 0.5 if name == LAYER else 0.25}
        ).bind(name, path, overrides)
        for name, path in models.items()
    }
    paths = {name: path for name, path in models.items() if path is not None}
    ingress = serve.deployment(
        PianoIngress, name=INGRESS_NAME, ray_actor_options={"num_cpus": 0.5}, max_ongoing_requests=64
    )
    return ingress.bind(overrides, handles, paths)


# -- piano-serve --ray -----------------------------------------------------------------------------------------


def serve_main(
    config: Path | None = None, host: str | None = None, port: int | None = None, address: str | None = None
) -> int:
    """``piano-serve --ray``: ``serve run`` on the config file (a local Ray instance unless ``address`` names a
    cluster), with ``--host``/``--port`` written into its ``http_options``; blocks until interrupted (SIGINT or
    SIGTERM, which ``serve run`` gets as SIGINT and answers by shutting Serve down)."""
    import yaml

    config = Path(config or DEFAULT_CONFIG)
    document = yaml.safe_load(config.read_text())
    http = document.setdefault("http_options", {})
    if host:
        http["host"] = host
    if port:
        http["port"] = port
    serve_cli = Path(sys.executable).with_name("serve")
    command = [str(serve_cli) if serve_cli.exists() else "serve", "run"]
    if address:
        command += ["--address", address]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    with tempfile.TemporaryDirectory(prefix="piano-ray-") as tmp:
        effective = Path(tmp) / config.name
        effective.write_text(yaml.safe_dump(document, sort_keys=False))
        log.info("serve run %s (from %s): http://%s:%s", effective, config, http.get("host"), http.get("port"))
        proc = subprocess.Popen(
            [*command, str(effective)],
            env=env,
            cwd=ROOT,
            # Ctrl-C must reach `serve run` (which then shuts Serve down) even where SIGINT was inherited ignored.
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
        previous = signal.signal(signal.SIGTERM, lambda *_: proc.send_signal(signal.SIGINT))
        try:
            while True:
                try:
                    return proc.wait()
                except KeyboardInterrupt:  # the terminal's Ctrl-C reached `serve run` too: wait for its shutdown
                    proc.send_signal(signal.SIGINT)
        finally:
            signal.signal(signal.SIGTERM, previous)
