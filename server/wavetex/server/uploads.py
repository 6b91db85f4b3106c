"""Receiving an upload: the request body, streamed to a file in chunks.

Two forms: the raw file as the body (any content type but multipart), or
``multipart/form-data`` with the file in the field ``file`` (its file name is used when the
query has none). Either way at most ``limit`` bytes are read (:class:`PayloadTooLarge`
beyond, before reading at all when ``Content-Length`` says so), and the body is never held
whole in memory.
"""

from __future__ import annotations

import asyncio
import re
import shutil
from pathlib import Path
from typing import Any

from starlette.datastructures import UploadFile
from starlette.requests import Request

from wavetex.server.errors import ParameterError, PayloadTooLarge

SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")
MAX_NAME = 128


def safe_filename(name: str | None) -> str:
    """A client-side file name reduced to one safe path component (extension kept)."""
    base = SAFE_NAME.sub("_", (name or "").replace("\\", "/").rsplit("/", 1)[-1]).strip(".")
    return base[-MAX_NAME:] or "upload"


def _too_large(limit: int) -> PayloadTooLarge:
    return PayloadTooLarge(f"upload exceeds this server's limit of {limit} bytes")


def _limited(request: Request, limit: int) -> Request:
    """``request`` whose body raises :class:`PayloadTooLarge` past ``limit`` bytes."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise _too_large(limit)
    seen = 0
    receive = request.receive

    async def counting() -> Any:
        nonlocal seen
        message = await receive()
        seen += len(message.get("body", b""))
        if seen > limit:
            raise _too_large(limit)
        return message

    return Request(request.scope, counting)


async def receive_upload(request: Request, folder: Path, filename: str | None, limit: int) -> Path:
    """Write the upload into ``folder`` (created) under its safe file name; return the path."""
    body = _limited(request, limit)
    folder.mkdir(parents=True)
    if request.headers.get("content-type", "").startswith("multipart/form-data"):
        async with body.form(max_files=1, max_fields=16) as form:
            part = form.get("file")
            if not isinstance(part, UploadFile):
                raise ParameterError("multipart upload without a 'file' field")
            path = folder / safe_filename(filename or part.filename)
            with open(path, "wb") as out:
                await asyncio.to_thread(shutil.copyfileobj, part.file, out, 1 << 20)
        return path
    path = folder / safe_filename(filename)
    with open(path, "wb") as out:
        async for chunk in body.stream():
            out.write(chunk)
    if path.stat().st_size == 0:
        raise ParameterError("empty upload body")
    return path
