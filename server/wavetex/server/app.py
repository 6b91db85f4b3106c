"""The application factory: :func:`create_app` wires settings, storage, catalog and jobs."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.types import ASGIApp

from wavetex.encoder.container import MANIFEST_HEADER
from wavetex.server.blobs import ServedCache
from wavetex.server.catalog import Catalog
from wavetex.server.errors import install_error_handlers
from wavetex.server.jobs import JobRunner
from wavetex.server.routes import Dependencies, bearer_auth, create_router
from wavetex.server.s3store import open_store
from wavetex.server.settings import Settings
from wavetex.server.storage import Store
from wavetex.server.timeouts import BodyTimeout

log = logging.getLogger("wavetex.server")


def create_app(settings: Settings | None = None, *, store: Store | None = None) -> FastAPI:
    """The service for ``settings`` (default: from ``WAVETEX_*``), containers in ``store``
    (default: ``WAVETEX_STORE``, :func:`~wavetex.server.s3store.open_store`, else
    ``DATA/containers``), datasets and jobs in ``DATA/catalog.sqlite3``.

    On startup, jobs a stopped server left queued or running are marked failed
    ("interrupted"), and stored containers that no dataset names (a crash inside a commit
    or a delete) are removed; datasets are never touched.
    """
    settings = settings or Settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    catalog = Catalog(settings.data_dir / "catalog.sqlite3")
    store = store or open_store(settings.store, settings.data_dir, settings.s3_endpoint_url)
    runner = JobRunner(catalog, store, settings)
    served = ServedCache(catalog, store)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.threads is not None:  # the pool of asyncio.to_thread
            pool = ThreadPoolExecutor(settings.threads, thread_name_prefix="wavetex")
            asyncio.get_running_loop().set_default_executor(pool)
        interrupted = catalog.interrupt_unfinished()
        if interrupted:
            log.warning("marked %d unfinished job(s) of a previous run failed", interrupted)
        swept = await asyncio.to_thread(catalog.sweep_orphans, store)  # no job runs yet
        if swept:
            log.warning("removed %d stored container(s) that no dataset names", swept)
        await runner.start()
        try:
            yield
        finally:
            await runner.stop()

    import wavetex

    # the API's version is its path prefix (/v1); the document's is the package's
    app = FastAPI(title="wavetex", version=wavetex.__version__, lifespan=lifespan)
    app.state.settings = settings
    app.state.served = served
    install_error_handlers(app)
    app.add_middleware(BodyTimeout, seconds=settings.body_timeout_s)
    deps = Dependencies(
        catalog=lambda: catalog,
        store=lambda: store,
        served=lambda: served,
        runner=lambda: runner,
        authorize=bearer_auth(settings),
    )
    app.include_router(create_router(deps, settings))
    return app


CORS_EXPOSED = ("ETag", "Content-Range", "Content-Length", "Accept-Ranges", "Content-Encoding",
                "Retry-After", MANIFEST_HEADER)  # fmt: skip


def cross_origin_reads(app: ASGIApp, settings: Settings) -> ASGIApp:
    """``app`` answering cross-origin reads (CORS) from ``WAVETEX_CORS_ORIGINS``: GET and
    HEAD with the Range and conditional headers, their answer headers exposed. Writes are
    not offered to other origins: a browser preflights a cross-origin POST or DELETE (its
    Authorization or body type is not "simple") and is refused, and a simple one without
    the token is refused by the loopback Origin check (:func:`routes.bearer_auth`)."""
    from starlette.middleware.cors import CORSMiddleware

    origins = settings.read_origins
    if not origins:
        return app
    return CORSMiddleware(
        app,
        allow_origins=origins,
        allow_methods=["GET", "HEAD"],
        allow_headers=["Range", "If-None-Match", "If-Range", "Accept-Encoding"],
        expose_headers=list(CORS_EXPOSED),
        max_age=600,
    )
