"""Service settings, read from ``WAVETEX_*`` environment variables (and keyword arguments).

Variables::

    WAVETEX_DATA_DIR               containers, SQLite catalog, uploads (default ./wavetex-data)
    WAVETEX_STORE                  where containers live: s3://BUCKET/PREFIX (the s3 extra;
                                   AWS_* credentials) or a directory (default DATA_DIR)
    WAVETEX_S3_ENDPOINT_URL        an S3-compatible endpoint other than AWS (MinIO, R2, ...)
    WAVETEX_HOST / WAVETEX_PORT    where ``wavetex serve`` binds (127.0.0.1:8000)
    WAVETEX_TOKEN                  bearer token for writes; unset: writes only on loopback
    WAVETEX_MAX_UPLOAD_BYTES       largest accepted upload body (413 beyond)
    WAVETEX_MAX_UPLOAD_DISK_BYTES  disk bytes of uploads in progress and queued (413 beyond)
    WAVETEX_MAX_CONCURRENT_JOBS    encoder processes running at once
    WAVETEX_MAX_QUEUED_JOBS        jobs queued or running at once (an upload beyond: 422)
    WAVETEX_MAX_AXIS               largest accepted size of one spatial axis
    WAVETEX_MAX_SAMPLES            largest accepted texel count (product of the shape)
    WAVETEX_JOB_MEMORY_BYTES       each job's memory budget: a job whose computed need is
                                   more fails up front naming it; and the address-space
                                   limit of each encoder process (none: half the RAM)
    WAVETEX_JOB_TILE               the jobs' --tile: auto (the default; the rule of
                                   ``wavetex encode``), none, or texels per tile axis
    WAVETEX_DASK_SCHEDULER         tiled jobs run on this dask.distributed scheduler
                                   (tcp://HOST:PORT; its workers read DATA/uploads by path);
                                   unset: on a local cluster in the encoder process
    WAVETEX_JOB_WORKERS            that local cluster's workers (default: the CPU count)
    WAVETEX_JOB_PROCESSES          its workers are processes, not threads (false)
    WAVETEX_STORE_GRACE_S          an object in an s3:// store that no dataset record names
                                   is swept once older than this (3600 s: a server may be
                                   uploading it); ``0``: never swept
    WAVETEX_MAX_PLANS              plans computed at once (a plan beyond: 503, Retry-After)
    WAVETEX_MAX_PLAN_NODES         nodes a region plan may walk (beyond: the level prefix)
    WAVETEX_HEADER_TIMEOUT_S       seconds a request's headers may take (then 408, closed; 10)
    WAVETEX_BODY_TIMEOUT_S         seconds between two chunks of a request body (then 408; 30)
    WAVETEX_KEEP_ALIVE_S           seconds an idle keep-alive connection stays open (5)
    WAVETEX_MAX_CONNECTIONS        connections and requests at once (uvicorn: 503 beyond; 1000)
    WAVETEX_THREADS                threads for blocking work of requests (Python's default)
    WAVETEX_CORS_ORIGINS           origins whose pages may read (comma-separated; * any, the
                                   default; empty: none); writes never cross origins
    WAVETEX_ACCESS_LOG             log every request (true)
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from wavetex.encoder.options import SCHEDULER_PATTERN, parse_tile


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="WAVETEX_", frozen=True)

    data_dir: Path = Path("wavetex-data")
    store: str | None = None
    s3_endpoint_url: str | None = None
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8000
    token: SecretStr | None = None
    max_upload_bytes: Annotated[int, Field(ge=1)] = 1 << 30
    max_upload_disk_bytes: Annotated[int, Field(ge=1)] = 8 << 30
    max_concurrent_jobs: Annotated[int, Field(ge=1, le=64)] = 2
    max_queued_jobs: Annotated[int, Field(ge=1)] = 64
    max_axis: Annotated[int, Field(ge=1)] = 1 << 16
    max_samples: Annotated[int, Field(ge=1)] = 1 << 28
    job_memory_bytes: Annotated[int, Field(ge=1 << 26)] | None = None
    job_tile: str = "auto"
    dask_scheduler: Annotated[str, Field(pattern=SCHEDULER_PATTERN)] | None = None
    job_workers: Annotated[int, Field(ge=1, le=1024)] | None = None
    job_processes: bool = False
    store_grace_s: Annotated[float, Field(ge=0)] = 3600.0
    max_plans: Annotated[int, Field(ge=1, le=1024)] = 4
    max_plan_nodes: Annotated[int, Field(ge=1)] = 1 << 20
    header_timeout_s: Annotated[float, Field(gt=0, le=3600)] = 10.0
    body_timeout_s: Annotated[float, Field(gt=0, le=3600)] = 30.0
    keep_alive_s: Annotated[int, Field(ge=1, le=3600)] = 5
    max_connections: Annotated[int, Field(ge=1)] = 1000
    threads: Annotated[int, Field(ge=1, le=1024)] | None = None
    cors_origins: str = "*"
    access_log: bool = True

    @field_validator("job_tile")
    @classmethod
    def _tile(cls, value: str) -> str:
        parse_tile(value)  # ValueError: the setting's one-line message
        return value

    @field_validator("dask_scheduler", mode="before")
    @classmethod
    def _unset(cls, value: object) -> object:
        return None if value == "" else value  # an empty variable: unset

    @property
    def job_run(self) -> dict[str, object]:
        """How the jobs' encodes run (:class:`wavetex.encoder.cli.EncodeRun`'s fields but
        the budget): a tile size asks for tiles as ``--tile N`` does; the scheduler alone
        does not (it names where tiles run, as ``$WAVETEX_DASK_SCHEDULER`` does)."""
        tile = parse_tile(self.job_tile)
        return {
            "tile": tile,
            "workers": self.job_workers,
            "processes": self.job_processes,
            "scheduler": self.dask_scheduler,
            "forced": isinstance(tile, int),
        }

    @property
    def read_origins(self) -> list[str]:
        """``cors_origins`` as a list (``["*"]``: any origin)."""
        return [o.strip() for o in self.cors_origins.split(",") if o.strip()]

    @property
    def loopback(self) -> bool:
        """Whether ``host`` is a loopback address (or ``localhost``)."""
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False

    @property
    def writes_open(self) -> bool:
        """Writes need no token: none is configured and only this machine can connect."""
        return self.token is None and self.loopback
