"""Errors of the service and the one table that maps every error to an HTTP status.

Everything below the route layer raises these (or the encoder's errors), never
``HTTPException``; :func:`install_error_handlers` turns them into responses with the body
``{"error": {"type": ..., "message": ...}}``::

    WavetexError
     ├── ServiceError
     │    ├── NotFound(KeyError)                 404
     │    │    ├── DatasetNotFound
     │    │    ├── JobNotFound
     │    │    └── BlobNotFound
     │    ├── Unauthorized(PermissionError)      401 (no or a wrong bearer token)
     │    ├── WritesDisabled(PermissionError)    403 (no token: not on loopback, or cross-site)
     │    ├── BodyTimedOut                       408 (a body chunk late; connection closed)
     │    ├── PayloadTooLarge(ValueError)        413
     │    ├── RangeNotSatisfiable(ValueError)    416
     │    ├── ParameterError(ValueError)         422
     │    ├── ServiceBusy                        503 + Retry-After (a limit of work in
     │    │                                          flight: queued jobs, plans)
     │    └── InsufficientStorage(OSError)       507 (the data dir's disk is full, or the
     │                                               disk budget of uploads is taken)
     ├── InputError, TargetError (ValueError)    422 (bad encode options)
     └── ContainerError(ValueError)              500 (a stored container is damaged)

A path parameter of the wrong form (an id that is not 32 hex digits) is a 404
``NotFound``, as an id that exists nowhere; any other parameter that does not validate, a
422 ``ValidationError``.

An ``OSError`` that reaches the routes (a full disk while an upload is written) or an
``sqlite3`` "database or disk is full" or "disk I/O error" becomes
:class:`InsufficientStorage` (:func:`storage_error`), any other a 500 JSON answer: never a
plain-text 500. A server error answering a request with a body closes the connection.
"""

from __future__ import annotations

import errno
import logging
import sqlite3
from typing import Any

from pydantic import BaseModel

from wavetex.encoder.errors import ContainerError, InputError, TargetError, WavetexError

log = logging.getLogger("wavetex.server")


class ServiceError(WavetexError):
    """Base class of the errors the service raises on purpose."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message

    def __str__(self) -> str:  # KeyError would quote the message
        return self.message


class NotFound(ServiceError, KeyError):
    """An id or name that does not exist."""


class DatasetNotFound(NotFound):
    pass


class JobNotFound(NotFound):
    pass


class BlobNotFound(NotFound):
    pass


class Unauthorized(ServiceError, PermissionError):
    """A write without the configured bearer token."""


class WritesDisabled(ServiceError, PermissionError):
    """A write to a server that has no token and listens beyond loopback."""


class PayloadTooLarge(ServiceError, ValueError):
    """An upload larger than ``max_upload_bytes``."""


class RangeNotSatisfiable(ServiceError, ValueError):
    """A Range outside the representation; ``size`` goes into ``Content-Range``."""

    def __init__(self, message: str, size: int) -> None:
        super().__init__(message)
        self.size = size


class ParameterError(ServiceError, ValueError):
    """A request parameter that is well-formed but not acceptable."""


class BodyTimedOut(ServiceError):
    """A request body whose next chunk did not come within ``WAVETEX_BODY_TIMEOUT_S``: 408,
    and the connection is closed (the rest of the body may still come)."""


class ServiceBusy(ServiceError):
    """A well-formed request refused for load (every place of a limit of work in flight is
    taken): 503 with ``Retry-After: retry_after`` (seconds); the same request may succeed
    later."""

    def __init__(self, message: str, retry_after: int = 1) -> None:
        super().__init__(message)
        self.retry_after = retry_after


class InsufficientStorage(ServiceError, OSError):
    """The disk of the data dir is full (or over quota), or what the server keeps for
    uploads is taken: nothing was stored."""


FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
SQLITE_FULL = 13  # sqlite3's result code for "database or disk is full"
SQLITE_IOERR = 10  # "disk I/O error" (primary code): what a full disk gives in WAL mode
FULL = "the server's disk is full: nothing was stored (free space in WAVETEX_DATA_DIR)"


def storage_error(exc: BaseException) -> InsufficientStorage | None:
    """The :class:`InsufficientStorage` that ``exc`` means, or None: an ``OSError`` of
    ENOSPC/EDQUOT/EFBIG or an ``sqlite3`` SQLITE_FULL (a full disk), an SQLite I/O error
    (growing its WAL or shared-memory file fails so on a full disk; or the disk fails)."""
    if isinstance(exc, OSError) and exc.errno in FULL_ERRNOS:
        return InsufficientStorage(FULL)
    if isinstance(exc, sqlite3.OperationalError):
        code = getattr(exc, "sqlite_errorcode", None) or 0
        if code == SQLITE_FULL:
            return InsufficientStorage(FULL)
        if code & 0xFF == SQLITE_IOERR:
            return InsufficientStorage(
                "the server could not write to its disk (full, or failing): nothing was stored"
            )
    return None


# The one table: most specific first (the first matching class decides), with what the
# answer means for the API's documentation (error_responses).
ANSWERS: tuple[tuple[type[Exception], int, str], ...] = (
    (NotFound, 404, "no such dataset, job or blob (or an id or name of the wrong form)"),
    (Unauthorized, 401, "no or a wrong bearer token"),
    (WritesDisabled, 403, "writes are disabled (no token: not on loopback, or cross-site)"),
    (BodyTimedOut, 408, "the request body stalled (WAVETEX_BODY_TIMEOUT_S)"),
    (PayloadTooLarge, 413, "the upload exceeds the server's limit"),
    (RangeNotSatisfiable, 416, "the range lies outside the representation"),
    (ParameterError, 422, "a bad parameter"),
    (ServiceBusy, 503, "the server is busy (a limit of work in flight): retry after Retry-After"),
    (
        InsufficientStorage,
        507,
        "the server's disk is full, or the disk budget of uploads in progress is taken",
    ),
    (InputError, 422, "a bad encode option or input"),
    (TargetError, 422, "an unreachable compression target"),
    (ContainerError, 500, "a stored container is damaged"),
)
STATUS: tuple[tuple[type[Exception], int], ...] = tuple((c, code) for c, code, _ in ANSWERS)
VALIDATION = "a query parameter of the wrong type or out of range"


class ErrorDetail(BaseModel):
    type: str
    message: str


class ErrorBody(BaseModel):
    """Every error answer: ``{"error": {"type": ..., "message": ...}}``."""

    error: ErrorDetail


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI descriptions of the error answers ``codes`` (and of 422 always), from
    :data:`ANSWERS`."""
    out: dict[int | str, dict[str, Any]] = {}
    for code in sorted({*codes, 422}):
        texts = [text for _, c, text in ANSWERS if c == code]
        if code == 422:
            texts.insert(0, VALIDATION)
        if not texts:
            raise KeyError(f"no error of the status table answers {code}")
        out[code] = {"model": ErrorBody, "description": "; ".join(texts)}
        if code == 503:
            out[code]["headers"] = {
                "Retry-After": {
                    "description": "seconds to wait before the same request",
                    "schema": {"type": "integer", "minimum": 0},
                }
            }
    return out


def status_of(exc: BaseException) -> int:
    return next((code for cls, code in STATUS if isinstance(exc, cls)), 500)


def error_body(kind: str, message: str) -> dict[str, Any]:
    return {"error": {"type": kind, "message": message}}


def error_headers(exc: BaseException) -> dict[str, str]:
    if isinstance(exc, Unauthorized):
        return {"WWW-Authenticate": "Bearer"}
    if isinstance(exc, RangeNotSatisfiable):
        return {"Content-Range": f"bytes */{exc.size}"}
    if isinstance(exc, ServiceBusy):
        return {"Retry-After": str(exc.retry_after)}
    if isinstance(exc, BodyTimedOut):
        return {"Connection": "close"}
    return {}


def closing(request: Any, code: int) -> dict[str, str]:
    """``Connection: close`` for a server error answering a request that has a body: the
    error may have stopped its reading half way (a full disk), and bytes of it left on the
    connection must not be read as the next request (RFC 9112, 9.6)."""
    headers = request.headers
    has_body = headers.get("content-length", "0") != "0" or "transfer-encoding" in headers
    return {"Connection": "close"} if code >= 500 and has_body else {}


def install_error_handlers(app: Any) -> None:
    """Install the handlers of :data:`ANSWERS`, request validation and routing errors."""
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import JSONResponse
    from starlette.exceptions import HTTPException as StarletteHTTPException

    async def on_wavetex(request: Any, exc: Exception) -> JSONResponse:
        code = status_of(exc)
        message = f"internal error: {exc}" if code == 500 else str(exc)
        headers = {**error_headers(exc), **closing(request, code)}
        return JSONResponse(error_body(type(exc).__name__, message), code, headers=headers)

    async def on_validation(request: Any, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        errors = exc.errors()
        parts = [
            f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg', 'invalid')}"
            for e in errors
        ]
        if errors and all(tuple(e.get("loc", ()))[:1] == ("path",) for e in errors):
            # an id or name of the wrong form names nothing: 404, as one that does not exist
            path = request.url.path if len(request.url.path) <= 200 else "the path"
            message = f"nothing at {path}: " + "; ".join(parts)
            return JSONResponse(error_body("NotFound", message), 404)
        return JSONResponse(error_body("ValidationError", "; ".join(parts)), 422)

    async def on_http(request: Any, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        return JSONResponse(
            error_body("HTTPError", str(exc.detail)), exc.status_code, headers=exc.headers
        )

    async def on_os(request: Any, exc: Exception) -> JSONResponse:
        log.error("%s %s: %s: %s", request.method, request.url.path, type(exc).__name__, exc)
        full = storage_error(exc)
        if full is not None:
            return await on_wavetex(request, full)
        return JSONResponse(
            error_body(type(exc).__name__, f"internal error: {exc}"), 500, closing(request, 500)
        )

    app.add_exception_handler(WavetexError, on_wavetex)
    app.add_exception_handler(RequestValidationError, on_validation)
    app.add_exception_handler(StarletteHTTPException, on_http)
    app.add_exception_handler(OSError, on_os)
    app.add_exception_handler(sqlite3.OperationalError, on_os)
