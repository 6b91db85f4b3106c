"""The HTTP API (``/v1``), built by :func:`create_router` from swappable dependencies.

(No ``from __future__ import annotations`` here: FastAPI reads the annotations, and the
``Annotated`` aliases are local to the factory.)

Routes translate between HTTP and the layers below; only this module knows FastAPI's
request and response types. Errors raised below become responses through the one table in
:mod:`wavetex.server.errors`.
"""

import asyncio
import hmac
import json
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Header, Path, Query, Request, Response
from fastapi.responses import JSONResponse, StreamingResponse

from wavetex.encoder.container import parse_manifest
from wavetex.server.blobs import blob_etag, etag_matches, iter_file, parse_range, prefix_length
from wavetex.server.catalog import TERMINAL, Catalog, new_id
from wavetex.server.errors import (
    BlobNotFound,
    ParameterError,
    Unauthorized,
    WritesDisabled,
)
from wavetex.server.jobs import JobRunner
from wavetex.server.options import EncodeRequest
from wavetex.server.settings import Settings
from wavetex.server.storage import Store
from wavetex.server.uploads import receive_upload

ID = r"^[0-9a-f]{32}$"
BLOB_NAME = r"^[A-Za-z0-9_]{1,64}$"
IMMUTABLE = "public, max-age=31536000, immutable"
EVENT_INTERVAL = 0.2  # seconds between job polls of an event stream
KEEPALIVE = 15.0  # seconds between comment lines of an idle event stream


@dataclass(frozen=True, kw_only=True)
class Dependencies:
    """What the routes use, each a plain callable FastAPI calls per request (swap any)."""

    catalog: Callable[[], Catalog]
    store: Callable[[], Store]
    runner: Callable[[], JobRunner]
    authorize: Callable[..., None]  # raises Unauthorized / WritesDisabled, or returns


def bearer_auth(settings: Settings) -> Callable[..., None]:
    """Writes need ``Authorization: Bearer TOKEN`` when a token is configured; without one
    they are open on a loopback-bound server and refused on any other."""
    token = settings.token.get_secret_value().encode() if settings.token else None
    host = settings.host

    def authorize(authorization: Annotated[str | None, Header()] = None) -> None:
        if token is None:
            if not settings.loopback:
                raise WritesDisabled(
                    f"writes are disabled: the server listens on {host} and has no token"
                    " (set WAVETEX_TOKEN)"
                )
            return
        scheme, _, given = (authorization or "").partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), token):
            raise Unauthorized("this endpoint needs 'Authorization: Bearer TOKEN'")

    return authorize


def _shape(text: str | None) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        return tuple(int(v) for v in text.lower().replace("x", ",").split(",") if v)
    except ValueError:
        raise ParameterError(f"shape: expected e.g. 512,512,140, got {text!r}") from None


def encode_request(
    kind: Literal["image", "volume", "brdf", "array"] | None = None,
    threshold: float | None = None,
    target_ratio: float | None = None,
    target_psnr: float | None = None,
    lossless: bool = False,
    quant: Literal["auto", "f32", "f16", "u8"] = "auto",
    base_levels: Annotated[str, Query(pattern=r"^(auto|[0-9]{1,2})$")] = "auto",
    max_width: Annotated[int, Query(ge=1, le=1 << 16)] = 16384,
    nonfinite: float | None = None,
    shape: Annotated[str | None, Query(max_length=64)] = None,
    dtype: Annotated[str | None, Query(max_length=16)] = None,
    channels_last: bool = False,
    material: Annotated[str | None, Query(max_length=128)] = None,
) -> EncodeRequest:
    """The options of ``wavetex encode`` from query parameters (names with underscores)."""
    return EncodeRequest(
        kind=kind,
        threshold=threshold,
        target_ratio=target_ratio,
        target_psnr=target_psnr,
        lossless=lossless,
        quant=quant,
        base_levels="auto" if base_levels == "auto" else int(base_levels),
        max_width=max_width,
        nonfinite=nonfinite,
        shape=_shape(shape),
        dtype=dtype,
        channels_last=channels_last,
        material=material,
    )


def job_json(job: dict[str, Any]) -> dict[str, Any]:
    links = {"self": f"/v1/jobs/{job['id']}", "events": f"/v1/jobs/{job['id']}/events"}
    if job.get("dataset_id"):
        links["dataset"] = f"/v1/datasets/{job['dataset_id']}"
    return {**job, "links": links}


def dataset_json(row: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in row.items() if k not in ("key", "manifest")}
    out["sha256"] = row["key"]
    out["links"] = {"self": f"/v1/datasets/{row['id']}"}
    manifest = row.get("manifest")
    if manifest is not None:
        out["manifest"] = manifest
        out["stats"] = {**manifest.get("stats", {}), "file_bytes": row["file_bytes"]}
        out["links"]["blobs"] = {
            name: f"/v1/datasets/{row['id']}/blobs/{name}" for name in manifest["blobs"]
        }
    return out


def create_router(deps: Dependencies, settings: Settings) -> APIRouter:
    CatalogDep = Annotated[Catalog, Depends(deps.catalog)]
    StoreDep = Annotated[Store, Depends(deps.store)]
    RunnerDep = Annotated[JobRunner, Depends(deps.runner)]
    DatasetId = Annotated[str, Path(pattern=ID)]
    JobId = Annotated[str, Path(pattern=ID)]
    writer = [Depends(deps.authorize)]
    router = APIRouter(prefix="/v1")

    @router.get("/health")
    def health() -> dict[str, str]:
        return {"status": "ok"}

    @router.post("/datasets", status_code=202, dependencies=writer)
    async def upload_dataset(
        request: Request,
        catalog: CatalogDep,
        runner: RunnerDep,
        params: Annotated[EncodeRequest, Depends(encode_request)],
        filename: Annotated[str | None, Query(max_length=256)] = None,
    ) -> JSONResponse:
        """Upload a file (raw body or multipart field ``file``) and queue its encoding."""
        await asyncio.to_thread(params.check, settings.max_axis, settings.max_samples)
        job_id = new_id()
        folder = runner.upload_dir(job_id)
        try:
            upload = await receive_upload(request, folder, filename, settings.max_upload_bytes)
        except BaseException:
            runner.discard_upload(folder)
            raise
        job = await asyncio.to_thread(catalog.create_job, job_id, upload.name, params.to_json())
        runner.submit(job_id, upload, upload.name)
        return JSONResponse(job_json(job), 202, headers={"Location": f"/v1/jobs/{job_id}"})

    @router.get("/datasets")
    def list_datasets(
        catalog: CatalogDep,
        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
        offset: Annotated[int, Query(ge=0)] = 0,
    ) -> dict[str, Any]:
        rows, total = catalog.datasets(limit, offset)
        return {
            "items": [dataset_json(r) for r in rows],
            "total": total,
            "limit": limit,
            "offset": offset,
        }

    @router.get("/datasets/{dataset_id}")
    def get_dataset(dataset_id: DatasetId, catalog: CatalogDep) -> dict[str, Any]:
        return dataset_json(catalog.dataset(dataset_id))

    @router.delete("/datasets/{dataset_id}", status_code=204, dependencies=writer)
    def delete_dataset(dataset_id: DatasetId, catalog: CatalogDep, store: StoreDep) -> Response:
        catalog.delete_dataset(dataset_id, store)
        return Response(status_code=204)

    @router.get("/datasets/{dataset_id}/blobs/{name}")
    def get_blob(
        dataset_id: DatasetId,
        name: Annotated[str, Path(pattern=BLOB_NAME)],
        catalog: CatalogDep,
        store: StoreDep,
        levels: Annotated[int | None, Query(ge=0, le=64)] = None,
        range_: Annotated[str | None, Header(alias="range")] = None,
        if_none_match: Annotated[str | None, Header()] = None,
        if_range: Annotated[str | None, Header()] = None,
    ) -> Response:
        """A blob's bytes (``?levels=d``: the prefix for levels 0..d), immutable."""
        row = catalog.dataset(dataset_id)
        m = parse_manifest(row["manifest"], f"dataset {dataset_id}")
        spec = m.blobs.get(name)
        if spec is None:
            raise BlobNotFound(f"dataset {dataset_id} has no blob {name!r}")
        size = spec.nbytes if levels is None else prefix_length(m, name, levels)
        etag = blob_etag(spec.sha256, levels)
        headers = {"ETag": etag, "Cache-Control": IMMUTABLE, "Accept-Ranges": "bytes"}
        if etag_matches(if_none_match, etag):
            return Response(status_code=304, headers=headers)
        span = parse_range(range_, size) if if_range in (None, etag) else None
        start, end = span or (0, size)
        headers["Content-Length"] = str(end - start)
        if span is not None:
            headers["Content-Range"] = f"bytes {start}-{end - 1}/{size}"
        f = store.open(row["key"])
        return StreamingResponse(
            iter_file(f, spec.offset + start, end - start),
            206 if span else 200,
            headers,
            media_type="application/octet-stream",
        )

    @router.get("/jobs/{job_id}")
    def get_job(job_id: JobId, catalog: CatalogDep) -> dict[str, Any]:
        return job_json(catalog.job(job_id))

    @router.get("/jobs/{job_id}/events")
    def job_events(job_id: JobId, catalog: CatalogDep) -> StreamingResponse:
        """Server-sent events: ``progress`` on each change, then one ``done`` or ``failed``."""
        first = catalog.job(job_id)

        async def events() -> AsyncIterator[str]:
            job, last, idle = first, None, 0.0
            while True:
                if job != last:
                    kind = job["state"] if job["state"] in TERMINAL else "progress"
                    yield f"event: {kind}\ndata: {json.dumps(job_json(job))}\n\n"
                    last, idle = job, 0.0
                    if kind != "progress":
                        return
                elif idle >= KEEPALIVE:
                    yield ": keep-alive\n\n"
                    idle = 0.0
                await asyncio.sleep(EVENT_INTERVAL)
                idle += EVENT_INTERVAL
                job = await asyncio.to_thread(catalog.job, job_id)

        return StreamingResponse(
            events(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"}
        )

    return router
