"""The service's one configuration object, read from ``PIANO_SERVE_*`` environment variables and ``.env``.

Every knob the service has lives here (model paths, batching, limits, store, auth, CORS); the library takes
explicit arguments and never reads this.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

MiB = 1024 * 1024
# Model files default to the checkout this package runs from (set-up writes artifacts/ there); an installed
# copy (the container image) sets the paths through the environment instead.
_ROOT = Path(__file__).resolve().parents[1]

CommaList = Annotated[list[str], NoDecode]


class Settings(BaseSettings):
    """Service settings. Environment variable = ``PIANO_SERVE_`` + field name in upper case."""

    model_config = SettingsConfigDict(env_prefix="PIANO_SERVE_", env_file=".env", extra="ignore")

    # Server
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    log_level: str = "info"

    # Models
    model_path: Path | None = Field(None, description="PIANO_RIGHT_dict.pkl; default: $PIANO_MODEL or the user cache")
    layer_onnx: Path = Field(_ROOT / "artifacts" / "piano_layer.onnx", description="the PIANO layer as ONNX")
    layer_backend: Literal["auto", "onnx", "numpy"] = Field(
        "auto", description="onnx: require layer_onnx; numpy: torch-free numpy layer; auto: onnx if the file exists"
    )
    mri_model_dir: Path = Field(_ROOT / "models" / "mri", description="the trained MRI encoder (+ manifest)")
    mri_labels_from_evidence: bool = Field(
        True,
        description="the bones refitted to the fine bone net's evidence (bonenet_fine.onnx) and label volumes "
        "from it (about 1.4 s more per 384x384x128 scan on 2 cores); False: the bone fit's bones rasterised",
    )
    mri_restart_fits: bool = Field(
        False,
        description="fit poor MRI bone fits again from other finger starts (piano.mri.bones.BoneFit.fit_restarted: "
        "mean Dice +0.02-0.04 on the evaluation sets, 1.4-3.9x the time per typical scan, docs/mri.md)",
    )
    rgb_model_dir: Path = Field(_ROOT / "models" / "rgb", description="the trained keypoint-to-PIANO regressor")
    rgb_detector_dir: Path = Field(_ROOT / "artifacts" / "rgb", description="the hand detector built at set-up")
    onnx_threads: int = Field(1, ge=0, description="onnxruntime intra-op threads per model (0 = onnxruntime default)")

    # Dynamic batching
    batching: bool = Field(True, description="False serves every request with its own model call (batch size 1)")
    max_batch_size: int = Field(32, ge=1, le=4096)
    max_queue_delay_ms: float = Field(
        0.0,
        ge=0.0,
        le=10_000.0,
        description="how long a batch may wait for more requests; 0 (Triton's default) batches what queued "
        "while the model was busy, without delaying a lone request",
    )
    max_queue_size: int = Field(256, ge=1, description="requests waiting per model before 503 + Retry-After")
    retry_after_s: int = Field(1, ge=1)
    worker_threads: int = Field(4, ge=1, description="threads for result files (GLB, previews) and store reads")
    post_threads: int = Field(
        1,
        ge=1,
        description="threads finishing layer requests (placement, measurements, JSON, store); each extra one "
        "competes with the event loop for the GIL, which /healthz latency under load shows",
    )
    max_concurrent_jobs: int = Field(
        8, ge=1, description="thread mode only: threads running MRI/photo jobs (process mode: the workers)"
    )

    # Pipelines and per-route admission (service.runtime)
    pipeline_mode: Literal["process", "thread"] = Field(
        "process",
        description="process: MRI and photo pipelines in worker processes, the API process only parses, admits "
        "and serves; thread: in the API process's job threads (Ray mode, whose models are deployments)",
    )
    mri_workers: int = Field(0, ge=0, description="MRI worker processes (jobs at once); 0 = the CPU count")
    rgb_workers: int = Field(0, ge=0, description="photo worker processes (jobs at once); 0 = half the CPUs, >= 1")
    mri_queue_size: int = Field(8, ge=0, description="MRI requests waiting for a worker; more answer 503 queue_full")
    rgb_queue_size: int = Field(4, ge=0, description="photo requests waiting for a worker; more answer 503")
    layer_concurrency: int = Field(32, ge=1, description="layer requests in progress at once")
    layer_queue_size: int = Field(256, ge=0, description="layer requests waiting; more answer 503 queue_full")
    worker_start_timeout_s: float = Field(300.0, gt=0, description="longest wait for a worker to load its models")
    mri_worker_nice: int = Field(
        5,
        ge=0,
        le=19,
        description="niceness added to MRI workers: scans are long batch work, so when the CPU is contended "
        "photos, layer requests and probes go first",
    )

    # Limits
    max_upload_bytes: int = Field(512 * MiB, ge=1)
    max_json_bytes: int = Field(1 * MiB, ge=1024, description="any non-upload request body (JSON for /v1/layer)")
    max_decompressed_bytes: int = Field(2048 * MiB, ge=1)
    max_voxels: int = Field(512 * 512 * 512, ge=1)
    max_dim: int = Field(2048, ge=1, description="largest size of one volume axis")
    max_image_pixels: int = Field(40_000_000, ge=1)
    max_zip_entries: int = Field(4096, ge=1)
    max_compression_ratio: float = Field(200.0, ge=1.0, description="per zip entry / gzip stream; bombs exceed this")
    max_parts: int = Field(8, ge=1, description="multipart parts per request")
    max_part_headers: int = Field(16, ge=1, description="header lines per multipart part")
    max_header_bytes: int = Field(8192, ge=64, description="bytes of one multipart part's headers")
    max_request_head_bytes: int = Field(64 * 1024, ge=1024, description="request line + HTTP headers, bytes")
    max_request_headers: int = Field(128, ge=8, description="HTTP header lines per request")
    request_head_timeout_s: float = Field(
        5.0, gt=0, description="longest time for a request's head (request line + headers) to arrive"
    )
    max_field_bytes: int = Field(1024, ge=1, description="bytes of a non-file form field")
    upload_idle_timeout_s: float = Field(15.0, gt=0, description="longest wait for the next chunk of a request body")
    upload_timeout_s: float = Field(300.0, gt=0, description="longest time to receive a whole request body")
    memory_budget_bytes: int = Field(
        2048 * MiB,
        ge=64 * MiB,
        description="estimated peak bytes that MRI jobs in progress may hold together (service.runtime.memory); "
        "a volume needing more answers 413, one not fitting beside the running jobs 503 + Retry-After",
    )
    max_layer_batch: int = Field(64, ge=1, le=64, description="hands per POST /v1/layer request")

    # Result store
    store_dir: Path = Field(Path("var/results"))
    store_ttl_s: float = Field(24 * 3600.0, gt=0)
    store_max_bytes: int = Field(2048 * MiB, ge=1)
    tmp_dir: Path | None = Field(None, description="where uploads are spooled; default: store_dir/../tmp")
    store_backend: Literal["local", "s3"] = Field(
        "local", description="local: store_dir on this machine; s3: a bucket every replica shares (service.storage.s3)"
    )
    s3_bucket: str | None = Field(None, description="bucket for store_backend=s3")
    s3_prefix: str = Field("piano-results/", description="key prefix inside the bucket")
    s3_endpoint_url: str | None = Field(None, description="S3-compatible server (MinIO, Ceph, ...); unset = AWS")
    s3_region: str | None = Field(None, description="bucket region; unset = boto3's default")
    s3_access_key_id: SecretStr | None = Field(None, description="unset = boto3's chain (env, profile, IAM role)")
    s3_secret_access_key: SecretStr | None = Field(None)
    s3_create_bucket: bool = Field(False, description="create the bucket when missing (development)")
    s3_lifecycle: bool = Field(False, description="add a lifecycle rule expiring the prefix a day after the TTL")

    # Auth and CORS
    api_keys: CommaList = Field(default_factory=list, description="comma-separated Bearer keys; empty = no auth")
    cors_origins: CommaList = Field(default_factory=list, description="comma-separated allowed origins")
    metrics_port: int | None = Field(
        None,
        ge=1,
        le=65535,
        description="serve /metrics only on this port (on HOST, without a key: expose it to the scraper alone); "
        "unset: /metrics on the main port, behind the API keys when they are set",
    )

    @field_validator("api_keys", "cors_origins", mode="before")
    @classmethod
    def _split_commas(cls, value: object) -> object:
        if isinstance(value, str):
            return [item.strip() for item in value.split(",") if item.strip()]
        return value

    def route_concurrency(self, route: str) -> int:
        """Jobs a route runs at once: its workers (MRI, photos; 0 = sized from the CPU count) or, for the layer,
        ``layer_concurrency``."""
        cpus = os.cpu_count() or 1
        if route == "mri":
            return self.mri_workers or cpus
        if route == "rgb":
            return self.rgb_workers or max(1, cpus // 2)
        return self.layer_concurrency

    def route_queue_size(self, route: str) -> int:
        """Requests a route keeps waiting before it answers 503 ``queue_full``."""
        return {"mri": self.mri_queue_size, "rgb": self.rgb_queue_size}.get(route, self.layer_queue_size)

    @property
    def upload_dir(self) -> Path:
        """Directory for spooled uploads (created on start)."""
        return self.tmp_dir if self.tmp_dir is not None else self.store_dir.parent / "tmp"
