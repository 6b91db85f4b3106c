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
from pydantic import BaseModel

from wavetex.encoder.plan import DEFAULT_GAP, Plan, level_prefix, quad_box, region_plan
from wavetex.server.blobs import ServedCache, answer_blob, blob_etag
from wavetex.server.catalog import TERMINAL, Catalog, new_id
from wavetex.server.errors import (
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
MEDIA = "application/octet-stream"
EVENT_INTERVAL = 0.2  # seconds between job polls of an event stream
KEEPALIVE = 15.0  # seconds between comment lines of an idle event stream


class ErrorDetail(BaseModel):
    type: str
    message: str


class ErrorBody(BaseModel):
    """Every error answer: ``{"error": {"type": ..., "message": ...}}``."""

    error: ErrorDetail


_ERRORS = {
    401: "no or a wrong bearer token",
    403: "writes are disabled (no token, not on loopback)",
    404: "no such dataset, job or blob",
    413: "the upload exceeds the server's limit",
    416: "the range lies outside the representation",
    422: "a bad parameter or encode option",
}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI descriptions of the error answers ``codes`` (and of 422 always)."""
    return {
        code: {"model": ErrorBody, "description": _ERRORS[code]} for code in sorted({*codes, 422})
    }


BYTES = {"content": {"application/octet-stream": {}}}
BLOB_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {**BYTES, "description": "the blob (or its level prefix), maybe zstd/gzip-encoded"},
    206: {**BYTES, "description": "the requested range"},
    304: {"description": "not modified (If-None-Match)"},
    **errors(404, 416),
}
EVENTS = {
    200: {"content": {"text/event-stream": {}}, "description": "progress, then done or failed"}
}


@dataclass(frozen=True, kw_only=True)
class Dependencies:
    """What the routes use, each a plain callable FastAPI calls per request (swap any)."""

    catalog: Callable[[], Catalog]
    store: Callable[[], Store]
    served: Callable[[], ServedCache]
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


def _numbers(text: str, what: str, count: int) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != count or not all(0.0 <= v <= 1.0 for v in values):
        raise ParameterError(f"{what}: expected {count} comma-separated numbers in [0, 1]")
    return values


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
    ServedDep = Annotated[ServedCache, Depends(deps.served)]
    RunnerDep = Annotated[JobRunner, Depends(deps.runner)]
    DatasetId = Annotated[str, Path(pattern=ID)]
    JobId = Annotated[str, Path(pattern=ID)]
    writer = [Depends(deps.authorize)]
    router = APIRouter(prefix="/v1")

    @router.get("/health")
    def health() -> dict[str, str]:
        return {"status": "ok"}

    @router.post("/datasets", status_code=202, dependencies=writer, responses=errors(401, 403, 413))
    async def upload_dataset(
        request: Request,
        catalog: CatalogDep,
        runner: RunnerDep,
        params: Annotated[EncodeRequest, Depends(encode_request)],
        filename: Annotated[str | None, Query(max_length=256)] = None,
    ) -> JSONResponse:
        """Upload a file (raw body or multipart field ``file``) and queue its encoding."""
        await asyncio.to_thread(params.check, settings.max_axis, settings.max_samples)
        if await asyncio.to_thread(catalog.unfinished_jobs) >= settings.max_queued_jobs:
            raise ParameterError(
                f"{settings.max_queued_jobs} jobs are queued or running, this server's limit"
                " (WAVETEX_MAX_QUEUED_JOBS): try again later"
            )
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

    @router.get("/datasets", responses=errors())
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

    @router.get("/datasets/{dataset_id}", responses=errors(404))
    def get_dataset(dataset_id: DatasetId, catalog: CatalogDep) -> dict[str, Any]:
        return dataset_json(catalog.dataset(dataset_id))

    @router.delete(
        "/datasets/{dataset_id}",
        status_code=204,
        dependencies=writer,
        responses=errors(401, 403, 404),
    )
    def delete_dataset(
        dataset_id: DatasetId, catalog: CatalogDep, store: StoreDep, served: ServedDep
    ) -> Response:
        catalog.delete_dataset(dataset_id, store)
        served.forget(dataset_id)
        return Response(status_code=204)

    @router.get("/datasets/{dataset_id}/blobs/{name}", responses=BLOB_RESPONSES)
    def get_blob(
        dataset_id: DatasetId,
        name: Annotated[str, Path(pattern=BLOB_NAME)],
        served: ServedDep,
        levels: Annotated[int | None, Query(ge=0, le=64)] = None,
        range_: Annotated[str | None, Header(alias="range")] = None,
        if_none_match: Annotated[str | None, Header()] = None,
        if_range: Annotated[str | None, Header()] = None,
        accept_encoding: Annotated[str | None, Header()] = None,
    ) -> Response:
        """A blob's bytes (``?levels=d``: the prefix for levels 0..d), immutable. A whole
        representation is sent zstd- or gzip-compressed where the client accepts it (its
        own ETag); a Range answer is never compressed."""
        answer = answer_blob(
            served.get(dataset_id), name, levels, range_, if_none_match, if_range, accept_encoding
        )
        if answer.status == 304:
            return Response(status_code=304, headers=answer.headers)
        if isinstance(answer.body, bytes):
            return Response(answer.body, answer.status, answer.headers, MEDIA)
        return StreamingResponse(answer.body, answer.status, answer.headers, MEDIA)

    @router.get("/datasets/{dataset_id}/plan", responses=errors(404))
    def get_plan(
        dataset_id: DatasetId,
        served: ServedDep,
        level: Annotated[int, Query(ge=0, le=64)],
        region: Annotated[str | None, Query(max_length=128)] = None,
        leading: Annotated[str | None, Query(max_length=128)] = None,
        full: Annotated[int | None, Query(ge=0, le=64)] = None,
        gap: Annotated[int, Query(ge=0, le=1 << 24)] = DEFAULT_GAP,
    ) -> dict[str, Any]:
        """The byte ranges of each blob that render levels ``0..level``: every byte of
        the level prefix, or with ``region`` (``x0,y0,x1,y1``, normalized, texture order;
        3D/4D: ``leading`` coordinates of the slice) only the nodes under it below level
        ``full`` (default: the base levels). Ranges less than ``gap`` bytes apart are
        merged."""
        dataset = served.get(dataset_id)
        m = dataset.manifest
        if level > m.levels or (full is not None and full > level):
            raise ParameterError(f"need 0 <= full <= level <= {m.levels}")
        if region is None:
            if leading is not None or full is not None:
                raise ParameterError("leading and full need a region")
            prefix = level_prefix(m, level)
            plan = Plan(level, level, prefix, prefix.ranges())
        else:
            x0, y0, x1, y1 = _numbers(region, "region", 4)
            if not (x0 <= x1 and y0 <= y1):
                raise ParameterError("region: needs x0 <= x1 and y0 <= y1")
            if leading is not None and m.dims < 3:
                raise ParameterError(f"{m.dims}D data takes no leading coordinates")
            points = _numbers(leading, "leading", m.dims - 2) if leading is not None else ()
            box = quad_box(m.dims, (x0, y0, x1, y1), points)
            plan = region_plan(dataset.container, level, box, full, gap)
        out = plan.to_json()
        out["full_bytes"] = sum(spec.nbytes for spec in m.blobs.values())
        for name, blob in out["blobs"].items():
            blob["etag"] = blob_etag(m.blobs[name].sha256, None)
        return out

    @router.get("/jobs/{job_id}", responses=errors(404))
    def get_job(job_id: JobId, catalog: CatalogDep) -> dict[str, Any]:
        return job_json(catalog.job(job_id))

    @router.get("/jobs/{job_id}/events", responses={**EVENTS, **errors(404)})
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
