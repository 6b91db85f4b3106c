"""The HTTP API (``/v1``), built by :func:`create_router` from swappable dependencies.

(No ``from __future__ import annotations`` here: FastAPI reads the annotations, and the
``Annotated`` aliases are local to the factories.)

Routes translate between HTTP and the layers below; only this module knows FastAPI's
request and response types. Each group of routes has its own small factory (datasets,
blobs and plans, jobs); the work is done below: encode options by the dependency
:func:`wavetex.server.options.encode_request`, blob answers by
:mod:`wavetex.server.blobs`, plans by :mod:`wavetex.server.planning`. Errors raised below
become responses through the one table in :mod:`wavetex.server.errors`, which also
documents each route's error answers.
"""

import asyncio
import hmac
import html
import ipaddress
import json
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Annotated, Any
from urllib.parse import urlencode

from fastapi import APIRouter, Depends, Header, HTTPException, Path, Query, Request, Response
from fastapi.responses import HTMLResponse, JSONResponse, StreamingResponse
from fastapi.routing import APIRoute
from fastapi.security import HTTPBearer
from pydantic import BeforeValidator, Field

from wavetex.encoder.container import MANIFEST_HEADER, manifest_sha256
from wavetex.encoder.plan import DEFAULT_GAP
from wavetex.encoder.vocabulary import Filter
from wavetex.server.blobs import MAX_LEVELS, BlobRequest, ServedCache, answer_blob, parse_levels
from wavetex.server.catalog import TERMINAL, Catalog, new_id
from wavetex.server.errors import (
    ServiceBusy,
    Unauthorized,
    WritesDisabled,
    error_responses,
)
from wavetex.server.jobs import JobRunner
from wavetex.server.options import EncodeRequest, encode_query_openapi, encode_request
from wavetex.server.planning import (
    LEADING_PATTERN,
    REGION_PATTERN,
    PlanSlots,
    plan_for,
    plan_json,
)
from wavetex.server.settings import Settings
from wavetex.server.storage import Store
from wavetex.server.tiles import (
    FORMATS,
    IMMUTABLE,
    TileReaders,
    check_tile,
    display_options,
    render_tile,
    tile_etag,
    tilejson,
)
from wavetex.server.uploads import receive_upload
from wavetex.server.viewer import STATIC, page, viewer_document, web_file

ID = r"^[0-9a-f]{32}$"
BLOB_NAME = r"^[A-Za-z0-9_]{1,64}$"
MEDIA = "application/octet-stream"
EVENT_INTERVAL = 0.2  # seconds between job polls of an event stream
KEEPALIVE = 15.0  # seconds between comment lines of an idle event stream
PLAN_RETRY_S = 1  # Retry-After of a plan refused because every plan slot is taken
QUEUE_RETRY_S = 5  # Retry-After of an upload refused because every job place is taken
MAX_OFFSET = 1 << 53  # list offsets (SQLite integers end at 2**63 - 1)


def _levels(value: Any) -> Any:
    return parse_levels(value) if isinstance(value, str) else value


# ``levels`` of a blob read: an integer in the API's schema, parsed by parse_levels (as the
# fast path parses it), so ``levels=٣`` or 5000 digits are the same 422 on both; the bounds
# on the integer branch, so that the document states them (beside an anyOf they are lost)
Levels = Annotated[
    Annotated[int, Field(ge=0, le=MAX_LEVELS)] | None, BeforeValidator(_levels), Query()
]


BYTES: dict[str, Any] = {"content": {"application/octet-stream": {}}}
BLOB_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {**BYTES, "description": "the blob (or its level prefix), maybe zstd/gzip-encoded"},
    206: {**BYTES, "description": "the requested range"},
    304: {"description": "not modified (If-None-Match)"},
    **error_responses(404, 416),
}
# The body of an upload (read by receive_upload, not by FastAPI): the file itself, or a
# multipart form with the file in the field ``file``; never empty
UPLOAD_BODY: dict[str, Any] = {
    "required": True,
    "description": "the file to encode: the raw body, or the multipart field ``file``",
    "content": {
        MEDIA: {"schema": {"type": "string", "format": "binary", "minLength": 1}},
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "properties": {"file": {"type": "string", "format": "binary", "minLength": 1}},
                "required": ["file"],
            }
        },
    },
}
EVENTS: dict[int | str, dict[str, Any]] = {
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


def _loopback_authority(authority: str, port: int, default_port: int) -> bool:
    """Whether ``authority`` (``host[:port]``, as in a Host header or an Origin) names this
    machine's loopback (127.0.0.0/8, ``::1``, ``localhost``) at ``port``."""
    host, sep, given = authority.rpartition(":")
    if not sep or host.endswith(":") or (host.startswith("[") != host.endswith("]")):
        host, given = authority, ""  # no port (a bare IPv6 address has colons too)
    if given and not given.isdigit():
        return False
    if (int(given) if given else default_port) != port:
        return False
    host = host.removeprefix("[").removesuffix("]").lower()
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def same_machine(request: Request) -> bool:
    """Whether a request was addressed to this loopback server and, when it names one,
    comes from a page served by it: its ``Host`` is a loopback name with the server's port
    (no DNS rebinding) and its ``Origin``, when present, is too (no cross-site write)."""
    server = request.scope.get("server")
    port = int(server[1]) if server and server[1] is not None else 0
    host = request.headers.get("host")
    if host is None or not _loopback_authority(host, port, 80):
        return False
    origin = request.headers.get("origin")
    if origin is None:
        return True
    scheme, sep, rest = origin.partition("://")
    if not sep or scheme.lower() not in ("http", "https") or "/" in rest:
        return False  # also "null" (a sandboxed or file page)
    return _loopback_authority(rest, port, 443 if scheme.lower() == "https" else 80)


# The document's security scheme of the write routes (``HTTPBearer``; the check and its
# 401 answers stay bearer_auth's: it parses the header itself, to say what is wrong)
BEARER = HTTPBearer(auto_error=False, description="WAVETEX_TOKEN, where the server has one")


def bearer_auth(settings: Settings) -> Callable[..., None]:
    """Writes need ``Authorization: Bearer TOKEN`` when a token is configured (401: a
    missing or non-bearer header and a wrong token get different messages; the token given
    is never echoed); without one
    they are open on a loopback-bound server, to requests addressed to it from this machine
    (:func:`same_machine`), and refused on any other."""
    token = settings.token.get_secret_value().encode() if settings.token else None
    host = settings.host

    def authorize(request: Request, _: Annotated[Any, Depends(BEARER)]) -> None:
        authorization = request.headers.get("authorization")
        if token is None:
            if not settings.loopback:
                raise WritesDisabled(
                    f"writes are disabled: the server listens on {host} and has no token"
                    " (set WAVETEX_TOKEN)"
                )
            if not same_machine(request):
                raise WritesDisabled(
                    "writes are disabled for this request: without a token (WAVETEX_TOKEN)"
                    " only a request to a loopback Host, from no or a loopback Origin, may"
                    " write"
                )
            return
        scheme, _, given = (authorization or "").partition(" ")
        if scheme.lower() != "bearer" or not given.strip():
            what = "no Authorization header" if authorization is None else "not a bearer token"
            raise Unauthorized(f"this endpoint needs 'Authorization: Bearer TOKEN' ({what})")
        if not hmac.compare_digest(given.strip().encode(), token):
            raise Unauthorized("the bearer token is wrong")  # never echoed

    return authorize


def job_json(job: dict[str, Any]) -> dict[str, Any]:
    links = {"self": f"/v1/jobs/{job['id']}", "events": f"/v1/jobs/{job['id']}/events"}
    if job.get("dataset_id"):
        links["dataset"] = f"/v1/datasets/{job['dataset_id']}"
    return {**job, "links": links}


def dataset_json(row: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in row.items() if k not in ("key", "manifest", "summary")}
    out["sha256"] = row["key"]
    out["links"] = {"self": f"/v1/datasets/{row['id']}"}
    summary = row.get("summary")
    if summary is not None:  # a list item: the manifest's summary, not all of it
        out.update({k: v for k, v in summary.items() if k != "stats"})
        out["stats"] = {**(summary["stats"] or {}), "file_bytes": row["file_bytes"]}
    manifest = row.get("manifest")
    if manifest is not None:
        out["manifest"] = manifest
        out["stats"] = {**manifest.get("stats", {}), "file_bytes": row["file_bytes"]}
        out["links"]["blobs"] = {
            name: f"/v1/datasets/{row['id']}/blobs/{name}" for name in manifest["blobs"]
        }
        out["links"]["view"] = f"/v1/datasets/{row['id']}/view"
        if len(manifest.get("shape", ())) == 2:
            out["links"]["tiles"] = f"/v1/datasets/{row['id']}/tiles.json"
    return out


def create_router(deps: Dependencies, settings: Settings) -> APIRouter:
    """The ``/v1`` router: health, then the dataset, blob and job routes."""
    router = APIRouter(prefix="/v1")

    @router.get("/health")
    def health() -> dict[str, str]:
        return {"status": "ok"}

    add_dataset_routes(router, deps, settings)
    add_blob_routes(router, deps, settings)
    add_tile_routes(router, deps)
    add_viewer_routes(router, deps)
    add_job_routes(router, deps)
    add_head_and_allow(router)
    return router


HTTP_METHODS = ("GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "TRACE")


def add_head_and_allow(router: APIRouter) -> None:
    """``HEAD`` on every GET route (the GET answer's headers, no body; not in the API's
    document), and for every path a last route that answers any other method with a 405
    whose ``Allow`` lists all the methods of the path (Starlette's names only the first
    route that matched the path)."""
    allowed: dict[str, set[str]] = {}
    for route in list(router.routes):
        if isinstance(route, APIRoute):
            methods = allowed.setdefault(route.path, set())
            methods.update(route.methods or ())
            if "GET" in (route.methods or ()) and "HEAD" not in methods:
                methods.add("HEAD")
                router.add_api_route(
                    route.path.removeprefix(router.prefix),
                    route.endpoint,
                    methods=["HEAD"],
                    include_in_schema=False,
                    dependencies=route.dependencies,
                )
    for path, methods in allowed.items():
        others = [m for m in HTTP_METHODS if m not in methods]
        router.add_api_route(
            path.removeprefix(router.prefix),
            method_not_allowed(", ".join(m for m in HTTP_METHODS if m in methods)),
            methods=others,
            include_in_schema=False,
        )


def method_not_allowed(allow: str) -> Callable[[], None]:
    """An endpoint that answers 405 with ``Allow: allow``."""

    def refuse() -> None:
        raise HTTPException(405, "Method Not Allowed", headers={"Allow": allow})

    return refuse


def add_dataset_routes(router: APIRouter, deps: Dependencies, settings: Settings) -> None:
    """Upload (queue an encode), list, describe and delete datasets."""
    CatalogDep = Annotated[Catalog, Depends(deps.catalog)]
    RunnerDep = Annotated[JobRunner, Depends(deps.runner)]
    DatasetId = Annotated[str, Path(pattern=ID)]
    writer = [Depends(deps.authorize)]

    @router.post(
        "/datasets",
        status_code=202,
        dependencies=writer,
        responses=error_responses(401, 403, 408, 413, 503, 507),
        openapi_extra={"parameters": [encode_query_openapi()], "requestBody": UPLOAD_BODY},
    )
    async def upload_dataset(
        request: Request,
        catalog: CatalogDep,
        runner: RunnerDep,
        params: Annotated[EncodeRequest, Depends(encode_request)],
        filename: Annotated[str | None, Query(max_length=256)] = None,
    ) -> JSONResponse:
        """Upload a file (raw body or multipart field ``file``) and queue its encoding
        with the options of ``wavetex encode`` (query parameters, names with underscores)."""
        await asyncio.to_thread(params.check, settings.max_axis, settings.max_samples)
        if not runner.reserve():  # before the body is read: a slow upload holds a place
            raise ServiceBusy(
                f"{settings.max_queued_jobs} jobs are queued or running, this server's limit"
                " (WAVETEX_MAX_QUEUED_JOBS): try again later",
                QUEUE_RETRY_S,
            )
        job_id = new_id()
        folder = runner.upload_dir(job_id)
        held = runner.new_upload()
        try:
            upload = await receive_upload(
                request, folder, filename, settings.max_upload_bytes, held
            )
            job = await asyncio.to_thread(catalog.create_job, job_id, upload.name, params.to_json())
        except BaseException:
            runner.release()
            runner.discard_upload(folder)
            held.release()
            raise
        runner.submit(job_id, upload, upload.name, held)
        return JSONResponse(job_json(job), 202, headers={"Location": f"/v1/jobs/{job_id}"})

    @router.get("/datasets", responses=error_responses())
    def list_datasets(
        catalog: CatalogDep,
        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
        offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
    ) -> dict[str, Any]:
        rows, total = catalog.datasets(limit, offset)
        return {
            "items": [dataset_json(r) for r in rows],
            "total": total,
            "limit": limit,
            "offset": offset,
        }

    @router.get("/datasets/{dataset_id}", responses=error_responses(404))
    def get_dataset(
        dataset_id: DatasetId, catalog: CatalogDep, response: Response
    ) -> dict[str, Any]:
        row = catalog.dataset(dataset_id)
        # binds the manifest: what `wavetex info FILE` prints; the client checks it
        response.headers[MANIFEST_HEADER] = manifest_sha256(row["manifest"])
        return dataset_json(row)

    @router.delete(
        "/datasets/{dataset_id}",
        status_code=204,
        dependencies=writer,
        responses=error_responses(401, 403, 404),
    )
    def delete_dataset(
        dataset_id: DatasetId,
        catalog: CatalogDep,
        store: Annotated[Store, Depends(deps.store)],
        served: Annotated[ServedCache, Depends(deps.served)],
    ) -> Response:
        catalog.delete_dataset(dataset_id, store)
        served.forget(dataset_id)
        return Response(status_code=204)


def blob_request(
    levels: Levels = None,
    range_: Annotated[str | None, Header(alias="range")] = None,
    if_none_match: Annotated[str | None, Header()] = None,
    if_range: Annotated[str | None, Header()] = None,
    accept_encoding: Annotated[str | None, Header()] = None,
) -> BlobRequest:
    """The dependency of a blob read: its level prefix and the headers that shape it."""
    return BlobRequest(
        levels=levels,
        range=range_,
        if_none_match=if_none_match,
        if_range=if_range,
        accept_encoding=accept_encoding,
    )


def add_blob_routes(router: APIRouter, deps: Dependencies, settings: Settings) -> None:
    """Blob bytes and the plans that say which of them a view needs (at most
    ``settings.max_plans`` computed at once)."""
    ServedDep = Annotated[ServedCache, Depends(deps.served)]
    DatasetId = Annotated[str, Path(pattern=ID)]
    slots = PlanSlots(settings.max_plans)

    @router.get("/datasets/{dataset_id}/blobs/{name}", responses=BLOB_RESPONSES)
    def get_blob(
        dataset_id: DatasetId,
        name: Annotated[str, Path(pattern=BLOB_NAME)],
        served: ServedDep,
        blob: Annotated[BlobRequest, Depends(blob_request)],
    ) -> Response:
        """A blob's bytes (``?levels=d``: the prefix for levels 0..d), immutable. A whole
        representation is sent zstd- or gzip-compressed where the client accepts it (its
        own ETag); a Range answer is never compressed."""
        answer = answer_blob(served.get(dataset_id), name, blob)
        if answer.status == 304:
            return Response(status_code=304, headers=answer.headers)
        if isinstance(answer.body, bytes):
            return Response(answer.body, answer.status, answer.headers, MEDIA)
        return StreamingResponse(answer.body, answer.status, answer.headers, MEDIA)

    @router.get("/datasets/{dataset_id}/plan", responses=error_responses(404, 503))
    def get_plan(
        dataset_id: DatasetId,
        served: ServedDep,
        level: Annotated[int, Query(ge=0, le=64)],
        region: Annotated[str | None, Query(max_length=128, pattern=REGION_PATTERN)] = None,
        leading: Annotated[str | None, Query(max_length=128, pattern=LEADING_PATTERN)] = None,
        full: Annotated[int | None, Query(ge=0, le=64)] = None,
        gap: Annotated[int, Query(ge=0, le=1 << 24)] = DEFAULT_GAP,
    ) -> dict[str, Any]:
        """The byte ranges of each blob that render levels ``0..level``: every byte of
        the level prefix, or with ``region`` (``x0,y0,x1,y1``, normalized, texture order;
        3D/4D: ``leading`` coordinates of the slice) only the nodes under it below level
        ``full`` (default: the base levels). Ranges less than ``gap`` bytes apart are
        merged. A region whose plan would walk more than ``WAVETEX_MAX_PLAN_NODES`` nodes
        gets the whole level prefix (``full_level`` = ``level``); with
        ``WAVETEX_MAX_PLANS`` plans in flight, 503 and ``Retry-After``."""
        if not slots.acquire():
            raise ServiceBusy(
                f"{slots.size} plans are being computed, this server's limit"
                " (WAVETEX_MAX_PLANS): try again shortly",
                PLAN_RETRY_S,
            )
        with slots.held():
            dataset = served.get(dataset_id)
            plan = plan_for(dataset, level, region, leading, full, gap, settings.max_plan_nodes)
            return plan_json(dataset, plan)


# ?window=LO,HI of tiles and the viewer (LO < HI is checked by display.parse_window)
NUMBER = r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?"
WINDOW_PATTERN = rf"^{NUMBER},{NUMBER}$"
TILE_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "content": {media: {} for media in FORMATS.values()},
        "description": "the tile, RGBA",
    },
    304: {"description": "not modified (If-None-Match)"},
    **error_responses(404, 422),
}


def add_tile_routes(router: APIRouter, deps: Dependencies) -> None:
    """XYZ image tiles of 2D datasets and their TileJSON (:mod:`wavetex.server.tiles`)."""
    CatalogDep = Annotated[Catalog, Depends(deps.catalog)]
    ServedDep = Annotated[ServedCache, Depends(deps.served)]
    DatasetId = Annotated[str, Path(pattern=ID)]
    Window = Annotated[
        str | None,
        Query(
            max_length=64,
            pattern=WINDOW_PATTERN,
            description="LO,HI (LO < HI): data values black..white",
        ),
    ]
    Exposure = Annotated[float | None, Query(gt=0, description="float images: radiance scale")]
    readers = TileReaders()

    @router.get("/datasets/{dataset_id}/tiles.json", responses=error_responses(404, 422))
    def get_tilejson(
        dataset_id: DatasetId,
        request: Request,
        served: ServedDep,
        window: Window = None,
        exposure: Exposure = None,
    ) -> dict[str, Any]:
        """The TileJSON 3.0.0 of a 2D dataset: its tile URL template, zooms 0..maxzoom."""
        m = served.get(dataset_id).manifest  # an unknown dataset: 404 before the options
        display_options(window, exposure)  # a bad option: 422 here, not on every tile
        query = urlencode({k: v for k, v in (("window", window), ("exposure", exposure)) if v})
        return tilejson(m, dataset_id, str(request.base_url), query)

    def tile(
        dataset_id: str,
        z: int,
        x: int,
        y: int,
        fmt: str,
        catalog: Catalog,
        served: ServedCache,
        window: str | None,
        exposure: float | None,
        if_none_match: str | None,
    ) -> Response:
        key = catalog.dataset(dataset_id)["key"]  # an unknown dataset: 404 before the options
        dataset = served.get(dataset_id)
        shown = display_options(window, exposure)
        check_tile(dataset.manifest, z, x, y)
        etag = tile_etag(key, z, x, y, fmt, *shown)
        headers = {"ETag": etag, "Cache-Control": IMMUTABLE}
        if if_none_match is not None and etag in [t.strip() for t in if_none_match.split(",")]:
            return Response(status_code=304, headers=headers)
        body = render_tile(readers, key, dataset.container, z, x, y, fmt, *shown)
        return Response(body, 200, headers, FORMATS[fmt])

    def tile_route(fmt: str) -> Callable[..., Response]:
        def get_tile(
            dataset_id: DatasetId,
            z: Annotated[int, Path(ge=0, le=64)],
            x: Annotated[int, Path(ge=0, le=1 << 40)],
            y: Annotated[int, Path(ge=0, le=1 << 40)],
            catalog: CatalogDep,
            served: ServedDep,
            window: Window = None,
            exposure: Exposure = None,
            if_none_match: Annotated[str | None, Header()] = None,
        ) -> Response:
            """Tile ``x, y`` of level ``z`` (256 texels a side, from the top left),
            through the dataset's display mapping; immutable."""
            return tile(dataset_id, z, x, y, fmt, catalog, served, window, exposure, if_none_match)

        return get_tile

    for fmt in FORMATS:
        router.add_api_route(
            f"/datasets/{{dataset_id}}/tiles/{{z}}/{{x}}/{{y}}.{fmt}",
            tile_route(fmt),
            methods=["GET"],
            responses=TILE_RESPONSES,
            response_class=Response,
            name=f"get_tile_{fmt}",
        )


PAGE: dict[int | str, dict[str, Any]] = {200: {"content": {"text/html": {}}}}


def add_viewer_routes(router: APIRouter, deps: Dependencies) -> None:
    """The browser viewer (:mod:`wavetex.server.viewer`): a page per dataset, the index
    of datasets, the module it runs and what it needs to draw a dataset."""
    ServedDep = Annotated[ServedCache, Depends(deps.served)]
    DatasetId = Annotated[str, Path(pattern=ID)]

    @router.get("/viewer/", responses=PAGE)
    def viewer_index() -> HTMLResponse:
        """A page listing the datasets, each linked to its viewer."""
        return HTMLResponse(page("index.html"))

    @router.get(
        "/viewer/{name}",
        responses={200: {"content": {"text/javascript": {}}}, **error_responses(404)},
    )
    def viewer_file(name: Annotated[str, Path(max_length=64)]) -> Response:
        """The viewer's ES module (served here: the page needs no CDN)."""
        return Response(web_file(name), 200, {"Cache-Control": "no-cache"}, STATIC[name])

    @router.get("/datasets/{dataset_id}/view", responses={**PAGE, **error_responses(404)})
    def view_dataset(dataset_id: DatasetId, served: ServedDep) -> HTMLResponse:
        """The WebGL2 viewer of a dataset (query: width, height, region, leading, level,
        filter, window, exposure)."""
        m = served.get(dataset_id).manifest
        return HTMLResponse(
            page("view.html", ID=dataset_id, NAME=html.escape(m.name), SHAPE=json.dumps(m.shape))
        )

    @router.get("/datasets/{dataset_id}/viewer.json", responses=error_responses(404, 422))
    def viewer_json(
        dataset_id: DatasetId,
        served: ServedDep,
        filter: Annotated[Filter, Query()] = "nearest",
        window: Annotated[str | None, Query(max_length=64, pattern=WINDOW_PATTERN)] = None,
        exposure: Annotated[float | None, Query(gt=0)] = None,
    ) -> dict[str, Any]:
        """What the viewer compiles and fetches to draw the dataset."""
        m = served.get(dataset_id).manifest
        return viewer_document(m, filter, *display_options(window, exposure))


def add_job_routes(router: APIRouter, deps: Dependencies) -> None:
    """A job's state, and its progress as server-sent events."""
    CatalogDep = Annotated[Catalog, Depends(deps.catalog)]
    JobId = Annotated[str, Path(pattern=ID)]

    @router.get("/jobs/{job_id}", responses=error_responses(404))
    def get_job(job_id: JobId, catalog: CatalogDep) -> dict[str, Any]:
        return job_json(catalog.job(job_id))

    @router.get("/jobs/{job_id}/events", responses={**EVENTS, **error_responses(404)})
    def job_events(job_id: JobId, catalog: CatalogDep) -> StreamingResponse:
        """Server-sent events: ``progress`` on each change, then one ``done`` or ``failed``."""
        first = catalog.job(job_id)
        return StreamingResponse(
            job_event_stream(catalog, job_id, first),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache"},
        )


async def job_event_stream(
    catalog: Catalog, job_id: str, first: dict[str, Any]
) -> AsyncIterator[str]:
    """The event stream of a job: polls the catalog, keep-alive comments when idle."""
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
