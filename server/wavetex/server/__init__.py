"""wavetex.server: the HTTP texture service (FastAPI on uvicorn).

Public surface: :func:`create_app` and :class:`Settings` (both need the ``server`` extra,
``pip install 'wavetex[server]'``, and are imported on first use so that importing this
package stays cheap); the command is ``wavetex serve`` (:mod:`wavetex.server.cli`).

HTTP API (JSON unless noted; errors are ``{"error": {"type": ..., "message": ...}}``)::

    GET    /v1/health
    POST   /v1/datasets?filename=&kind=&threshold=|target_ratio=|target_psnr=|lossless=
                        &quant=&base_levels=&max_width=&nonfinite=&shape=&dtype=
                        &channels_last=&material=
           body: the file (raw, or multipart field "file")        -> 202 job    [write]
    GET    /v1/datasets?limit=100&offset=0                         -> {items, total, ...}
    GET    /v1/datasets/{id}                                        -> row, manifest, stats
    DELETE /v1/datasets/{id}                                        -> 204          [write]
    GET    /v1/datasets/{id}/blobs/{name}[?levels=d]                -> bytes (ETag, Range)
    GET    /v1/datasets/{id}/plan?level=L[&region=&leading=&full=&gap=] -> ranges per blob
    GET    /v1/jobs/{id}                                            -> job
    GET    /v1/jobs/{id}/events                                     -> text/event-stream

A job is ``{id, state: queued|running|done|failed, progress 0..1, stage, error,
dataset_id, filename, created, updated, links}``; its event stream sends ``progress``
events on each change and ends with one ``done`` or ``failed`` event (data: the job).
Blobs are immutable: strong ETag (the blob's sha256), ``Cache-Control: public,
max-age=31536000, immutable``, ``If-None-Match`` (304), one ``Range`` (206 / 416) and
``If-Range``; ``?levels=d`` is the prefix for levels ``0..d`` (:mod:`wavetex.server.blobs`).
``[write]``: ``Authorization: Bearer $WAVETEX_TOKEN`` when a token is set; with none, only
a server bound to loopback accepts writes. Limits (:mod:`wavetex.server.settings`): upload
size and disk budget, queued and running jobs, plans in flight and nodes walked per plan,
header and body timeouts, connections.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Settings", "create_app"]


def __getattr__(name: str) -> Any:
    if name == "create_app":
        from wavetex.server.app import create_app

        return create_app
    if name == "Settings":
        from wavetex.server.settings import Settings

        return Settings
    raise AttributeError(f"module 'wavetex.server' has no attribute {name!r}")
