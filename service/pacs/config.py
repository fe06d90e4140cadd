"""The bridge's settings: ``PIANO_PACS_*`` environment variables (or ``.env``), one pydantic-settings object."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict


class PacsSettings(BaseSettings):
    """Bridge settings. Environment variable = ``PIANO_PACS_`` + field name in upper case; ``qido_filters``
    is JSON (e.g. ``PIANO_PACS_QIDO_FILTERS='{"Modality": "MR", "BodyPartExamined": "HAND"}'``)."""

    model_config = SettingsConfigDict(env_prefix="PIANO_PACS_", env_file=".env", extra="ignore")

    mode: Literal["dicomweb", "dimse"] = "dicomweb"

    # The inference service
    service_url: str = "http://127.0.0.1:8000"
    service_api_key: SecretStr | None = Field(None, description="Bearer key for the service, if it needs one")
    service_timeout_s: float = Field(900.0, gt=0, description="longest wait for one inference request")

    # State and retries
    state_db: Path = Path("var/pacs/state.sqlite3")
    poll_interval_s: float = Field(30.0, gt=0, description="seconds between QIDO polls / scheduler rounds")
    max_attempts: int = Field(6, ge=1, description="tries per series before it is marked failed")
    backoff_base_s: float = Field(30.0, ge=0, description="first retry delay; doubles per attempt")
    backoff_max_s: float = Field(3600.0, ge=0)
    series_stable_s: float = Field(
        60.0, ge=0, description="a series is complete when no instance was added for this long"
    )
    max_series_bytes: int = Field(2 * 1024**3, ge=1, description="largest series fetched from the PACS")
    send_sr: bool = Field(True, description="store each hand's joints SR (TID 1500) beside its SEG")

    # DICOMweb
    dicomweb_url: str = "http://127.0.0.1:8042/dicom-web"
    dicomweb_username: str | None = None
    dicomweb_password: SecretStr | None = None
    dicomweb_token: SecretStr | None = Field(None, description="Bearer token for the PACS (instead of basic auth)")
    dicomweb_timeout_s: float = Field(120.0, gt=0)
    qido_filters: dict[str, str] = Field(
        default_factory=lambda: {"Modality": "MR"},
        description="QIDO-RS query parameters selecting the series to process (attribute keyword or tag -> value)",
    )
    qido_page_size: int = Field(100, ge=1, le=10_000)

    # DIMSE
    ae_title: str = Field("PIANO", max_length=16)
    bind_host: str = "127.0.0.1"
    port: int = Field(11112, ge=0, le=65535)
    incoming_dir: Path = Field(
        Path("var/pacs/incoming"), description="where received instances wait (deleted once their series is done)"
    )
    destination_ae_title: str = Field("ORTHANC", max_length=16)
    destination_host: str = "127.0.0.1"
    destination_port: int = Field(4242, ge=1, le=65535)
    dimse_timeout_s: float = Field(60.0, gt=0)
