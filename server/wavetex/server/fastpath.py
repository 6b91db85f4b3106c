"""The read path for blob bytes without the framework: an ASGI layer in front of the app.

``GET /v1/datasets/{id}/blobs/{name}[?levels=d]`` is the request that streaming clients
send by the thousand (one per range of a plan). This layer answers it straight from the
:class:`~wavetex.server.blobs.ServedCache` with :func:`~wavetex.server.blobs.answer_blob`,
the same function the FastAPI route calls, whenever the answer is a whole body (ranges,
conditional answers, small identity responses, compressed answers already made and kept)
of bytes already checked. Anything else
(an error, a compressed or large stream, any other query parameter, any other request, a
dataset not open yet, bytes not checked yet) goes on to the app unchanged, so the route
stays the one definition of the endpoint and its documentation, and opening a container
and checking its pages (reading and hashing) happen in the route's worker thread, never
on the event loop. A container in an object store (its reader is not ``local``: a read is
a Range GET) is never read here either: this layer answers only its 304s and its kept
compressed answers, and the route makes every read (:class:`~wavetex.server.blobs.NotVerified`).
"""

from __future__ import annotations

import re
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any
from urllib.parse import parse_qsl

from wavetex.server.blobs import Answer, BlobRequest, ServedCache, answer_blob, parse_levels
from wavetex.server.errors import ParameterError

Scope = MutableMapping[str, Any]
ASGIApp = Callable[
    [Scope, Callable[..., Awaitable[Any]], Callable[..., Awaitable[Any]]], Awaitable[None]
]
BLOB_PATH = re.compile(r"/v1/datasets/([0-9a-f]{32})/blobs/([A-Za-z0-9_]{1,64})")
MEDIA = (b"content-type", b"application/octet-stream")
WANTED = (b"range", b"if-none-match", b"if-range", b"accept-encoding")  # what BlobRequest reads


def _answer(scope: Scope, served: ServedCache) -> Answer | None:
    found = BLOB_PATH.fullmatch(scope["path"])
    if found is None:
        return None
    levels = None
    if raw := scope.get("query_string"):
        for key, value in parse_qsl(raw.decode("latin-1"), keep_blank_values=True):
            if key != "levels" or levels is not None:
                return None  # the app validates and answers
            try:
                levels = parse_levels(value)  # the route's parser: the same answers
            except ParameterError:
                return None
    headers = {
        key.decode("latin-1"): value.decode("latin-1")
        for key, value in scope["headers"]
        if key in WANTED
    }
    request = BlobRequest.from_headers(headers, levels)
    dataset = served.peek(found[1])
    if dataset is None:  # not open (or changed): the route opens it, off the event loop
        return None
    try:
        answer = answer_blob(dataset, found[2], request, check=False)
    except Exception:  # NotVerified, and every error answer, come from the app's route
        return None
    return answer if isinstance(answer.body, bytes) else None


def fast_blobs(app: ASGIApp, served: ServedCache) -> ASGIApp:
    """``app`` with blob reads answered by this layer where it can (module docstring)."""

    async def layer(scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] == "http" and scope["method"] == "GET":
            answer = _answer(scope, served)
            if answer is not None:
                headers = [(k.lower().encode(), v.encode()) for k, v in answer.headers.items()]
                if answer.status != 304:
                    headers.append(MEDIA)
                await send(
                    {"type": "http.response.start", "status": answer.status, "headers": headers}
                )
                await send({"type": "http.response.body", "body": answer.body})
                return
        await app(scope, receive, send)

    return layer
