"""Serving blob bytes: level prefixes, strong ETags, conditional and Range requests.

**Level prefix** (``?levels=d``, ``0 <= d <= h``): the bytes of a blob that render every
level ``<= d``, :func:`wavetex.encoder.plan.level_prefix` (levels ``b..d`` are a byte
prefix of every node blob, rounded up to whole texture rows). A prefix is its own
representation: ETag ``"<blob sha256>.levels-<d>"``, immutable like the whole blob, and
Range requests apply within it.

**Compression**: a whole representation (no Range) goes zstd- or gzip-compressed where
``Accept-Encoding`` allows, with its own ETag (``...+zstd"``) and ``Vary: Accept-Encoding``.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator
from typing import Any, BinaryIO

from wavetex.encoder.container import Manifest
from wavetex.encoder.plan import level_prefix
from wavetex.server.errors import ParameterError, RangeNotSatisfiable

CHUNK = 256 * 1024
ZSTD_LEVEL = 3
GZIP_LEVEL = 6


def prefix_length(m: Manifest, name: str, level: int) -> int:
    """Bytes of blob ``name`` needed to render every level ``0 .. level`` (module docstring)."""
    if not 0 <= level <= m.levels:
        raise ParameterError(f"levels={level} outside 0..{m.levels}")
    return level_prefix(m, level).blobs[name]


def blob_etag(sha256: str, level: int | None) -> str:
    return f'"{sha256}"' if level is None else f'"{sha256}.levels-{level}"'


def etag_matches(header: str | None, etag: str) -> bool:
    """``If-None-Match``: ``*`` or a list of entity tags (weak comparison, RFC 9110 13.1.2)."""
    if header is None:
        return False
    tags = [t.strip().removeprefix("W/") for t in header.split(",")]
    return "*" in tags or etag in tags


def parse_range(header: str | None, size: int) -> tuple[int, int] | None:
    """A single ``Range: bytes=...`` as ``[start, end)`` within ``size`` bytes; None for no,
    a malformed or a multi-range header (answered with the whole representation)."""
    if header is None:
        return None
    unit, _, spec = header.strip().partition("=")
    if unit.strip().lower() != "bytes" or "," in spec:
        return None
    first, dash, last = spec.strip().partition("-")
    if not dash or not (first.isdigit() or last.isdigit()):
        return None
    if (first and not first.isdigit()) or (last and not last.isdigit()):
        return None
    if not first:  # suffix: the last N bytes
        length = int(last)
        if length == 0 or size == 0:
            raise RangeNotSatisfiable(f"range {header!r} of {size} bytes is empty", size)
        return max(size - length, 0), size
    start = int(first)
    end = min(int(last) + 1, size) if last else size
    if last and int(last) < start:
        return None  # invalid: ignored (RFC 9110 14.1.1)
    if start >= size:
        raise RangeNotSatisfiable(f"range {header!r} starts beyond the {size} bytes", size)
    return start, end


def iter_file(f: BinaryIO, offset: int, length: int) -> Iterator[bytes]:
    """``length`` bytes of ``f`` from ``offset`` in chunks; closes ``f``."""
    with f:
        f.seek(offset)
        while length > 0:
            chunk = f.read(min(CHUNK, length))
            if not chunk:
                raise OSError(f"{f.name}: ended {length} bytes early")
            length -= len(chunk)
            yield chunk


def choose_encoding(accept: str | None) -> str | None:
    """``zstd`` (when :mod:`zstandard` is installed) or ``gzip`` if ``Accept-Encoding``
    allows it (a ``q=0`` refuses), else None (identity)."""
    if not accept:
        return None
    allowed = set()
    for item in accept.split(","):
        token, _, params = item.strip().partition(";")
        try:
            q = float(params.strip().removeprefix("q=")) if params.strip() else 1.0
        except ValueError:
            continue
        if q > 0:
            allowed.add(token.strip().lower())
    if "zstd" in allowed and _zstd() is not None:
        return "zstd"
    return "gzip" if "gzip" in allowed else None


def encoded_etag(etag: str, coding: str) -> str:
    """The strong ETag of the ``coding`` form of a representation (its bytes differ)."""
    return f'{etag[:-1]}+{coding}"'


def _zstd() -> Any:
    try:
        import zstandard
    except ImportError:
        return None
    return zstandard


def iter_compressed(chunks: Iterator[bytes], coding: str) -> Iterator[bytes]:
    """``chunks`` compressed as one ``zstd`` or ``gzip`` stream."""
    if coding == "zstd":
        compressor = _zstd().ZstdCompressor(level=ZSTD_LEVEL).compressobj()
    else:
        compressor = zlib.compressobj(GZIP_LEVEL, zlib.DEFLATED, 31)
    for chunk in chunks:
        out = compressor.compress(chunk)
        if out:
            yield out
    yield compressor.flush()
