"""Receiving an upload: the request body, streamed to a file in the upload folder.

Two forms: the raw file as the body (any content type but multipart), or
``multipart/form-data`` with the file in the field ``file`` (its file name is used when the
query has none), parsed as it arrives by python-multipart's streaming parser, so the file's
bytes go straight into the upload folder (never spooled to the system's temporary
directory and copied). Either way at most ``limit`` bytes are read
(:class:`PayloadTooLarge` beyond, before reading at all when ``Content-Length`` says so),
the body is never held whole in memory, and every byte received is first taken from a
:class:`DiskBudget`, the bytes that uploads in progress and queued jobs may hold on disk
together (:class:`UploadBudgetFull`, 507, beyond, before the body is stored when
``Content-Length`` says so; :class:`PayloadTooLarge` for an upload larger than all of it).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, BinaryIO

from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import Request

from wavetex.server.errors import InsufficientStorage, ParameterError, PayloadTooLarge

SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")
MAX_NAME = 128


def safe_filename(name: str | None) -> str:
    """A client-side file name reduced to one safe path component (extension kept)."""
    base = SAFE_NAME.sub("_", (name or "").replace("\\", "/").rsplit("/", 1)[-1]).strip(".")
    return base[-MAX_NAME:] or "upload"


MAX_FIELD_BYTES = 4096  # a multipart field other than the file (ignored)
MAX_PARTS = 16


class UploadBudgetFull(InsufficientStorage):
    """An upload that does not fit in what is left of the disk budget for uploads (507:
    the same upload fits once uploads in progress and queued jobs end; an upload larger
    than the whole budget, which never fits, is :class:`PayloadTooLarge`)."""


class DiskBudget:
    """The bytes that uploads in progress and queued jobs may hold on disk together
    (``WAVETEX_MAX_UPLOAD_DISK_BYTES``). Used on the event loop only: :meth:`take` checks
    and counts in one step, so concurrent uploads cannot overrun it."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.held = 0

    def take(self, n: int, own: int = 0) -> None:
        """Count ``n`` more bytes of an upload that holds ``own`` already, or raise
        (nothing counted): :class:`PayloadTooLarge` when the upload alone exceeds the whole
        budget, :class:`UploadBudgetFull` when others hold what it needs."""
        if own + n > self.size:
            raise PayloadTooLarge(
                f"the upload exceeds the {self.size} bytes this server keeps for uploads"
                " (WAVETEX_MAX_UPLOAD_DISK_BYTES)"
            )
        if self.held + n > self.size:
            raise UploadBudgetFull(
                f"uploads in progress and queued hold {self.held} of the {self.size} bytes"
                " this server keeps for uploads (WAVETEX_MAX_UPLOAD_DISK_BYTES): try again"
                " later"
            )
        self.held += n

    def give(self, n: int) -> None:
        self.held -= n


class Upload:
    """One upload being received: its file (once known) and the bytes it holds of the
    budget (:meth:`DiskBudget.give` them back with :attr:`held` when it is discarded)."""

    def __init__(self, budget: DiskBudget) -> None:
        self.budget = budget
        self.held = 0
        self.path: Path | None = None

    def take(self, n: int) -> None:
        self.budget.take(n, self.held)
        self.held += n

    def release(self) -> None:
        """Give back every byte taken (once)."""
        self.budget.give(self.held)
        self.held = 0


def _too_large(limit: int) -> PayloadTooLarge:
    return PayloadTooLarge(f"upload exceeds this server's limit of {limit} bytes")


def _limited(request: Request, limit: int, upload: Upload) -> Request:
    """``request`` whose body raises :class:`PayloadTooLarge` past ``limit`` bytes, and
    takes each byte from ``upload``'s budget (all declared ones at once, before the body)."""
    declared = request.headers.get("content-length")
    size = int(declared) if declared is not None and declared.isdigit() else None
    if size is not None and size > limit:
        raise _too_large(limit)
    if size is not None:
        upload.take(size)
    seen = 0
    receive = request.receive

    async def counting() -> Any:
        nonlocal seen
        message = await receive()
        n = len(message.get("body", b""))
        seen += n
        if seen > limit:
            raise _too_large(limit)
        if size is None:
            upload.take(n)
        return message

    return Request(request.scope, counting)


class _Parts:
    """The callbacks of python-multipart's :class:`MultipartParser`: the part named
    ``file`` is written to ``folder`` (file name: ``filename``, else the part's own) as it
    arrives; other parts are read and dropped."""

    def __init__(self, folder: Path, filename: str | None) -> None:
        self.folder, self.filename = folder, filename
        self.out: BinaryIO | None = None
        self.path: Path | None = None
        self.parts = 0
        self.field = b""
        self.value = b""
        self.headers: dict[bytes, bytes] = {}
        self.other = 0  # bytes of the current part that is not the file

    def callbacks(self) -> dict[str, Any]:
        return {
            "on_part_begin": self.part_begin,
            "on_header_field": lambda data, start, end: self._add("field", data[start:end]),
            "on_header_value": lambda data, start, end: self._add("value", data[start:end]),
            "on_header_end": self.header_end,
            "on_headers_finished": self.headers_finished,
            "on_part_data": self.part_data,
            "on_part_end": self.part_end,
        }

    def _add(self, which: str, data: bytes) -> None:
        setattr(self, which, getattr(self, which) + data)

    def part_begin(self) -> None:
        self.parts += 1
        if self.parts > MAX_PARTS:
            raise ParameterError(f"a multipart upload of more than {MAX_PARTS} parts")
        self.headers, self.field, self.value, self.other = {}, b"", b"", 0

    def header_end(self) -> None:
        self.headers[self.field.lower()] = self.value
        self.field, self.value = b"", b""

    def headers_finished(self) -> None:
        _, options = parse_options_header(self.headers.get(b"content-disposition", b""))
        if options.get(b"name") != b"file":
            return
        if self.path is not None:
            raise ParameterError("a multipart upload with more than one 'file' field")
        given = options.get(b"filename")
        name = self.filename or (given.decode("utf-8", "replace") if given else None)
        self.path = self.folder / safe_filename(name)
        self.out = open(self.path, "wb")

    def part_data(self, data: bytes, start: int, end: int) -> None:
        if self.out is not None:
            self.out.write(data[start:end])
            return
        self.other += end - start
        if self.other > MAX_FIELD_BYTES:
            raise ParameterError(f"a multipart field other than 'file' exceeds {MAX_FIELD_BYTES} B")

    def part_end(self) -> None:
        self.close()

    def close(self) -> None:
        if self.out is not None:
            self.out.close()
            self.out = None


async def _receive_multipart(body: Request, folder: Path, filename: str | None) -> Path:
    _, options = parse_options_header(body.headers.get("content-type", ""))
    boundary = options.get(b"boundary")
    if not boundary:
        raise ParameterError("multipart upload without a boundary")
    parts = _Parts(folder, filename)
    try:
        parser = MultipartParser(boundary, parts.callbacks())  # type: ignore[arg-type]
        async for chunk in body.stream():
            parser.write(chunk)
        parser.finalize()
    except FormParserError as exc:
        raise ParameterError(f"malformed multipart upload: {exc}") from None
    finally:
        parts.close()
    if parts.path is None:
        raise ParameterError("multipart upload without a 'file' field")
    return parts.path


async def receive_upload(
    request: Request, folder: Path, filename: str | None, limit: int, upload: Upload
) -> Path:
    """Write the upload into ``folder`` (created) under its safe file name; return the
    path. Its bytes are taken from ``upload``'s budget as they arrive."""
    body = _limited(request, limit, upload)
    folder.mkdir(parents=True)
    if request.headers.get("content-type", "").startswith("multipart/form-data"):
        path = await _receive_multipart(body, folder, filename)
    else:
        path = folder / safe_filename(filename)
        with open(path, "wb") as out:
            async for chunk in body.stream():
                out.write(chunk)
    if path.stat().st_size == 0:
        raise ParameterError("empty upload body")
    return path
