"""Serving blob bytes: level prefixes, strong ETags, conditional and Range requests.

**Level prefix** (``?levels=d``, ``0 <= d <= h``): the bytes of a blob that render every
level ``<= d``, the same rule as :func:`wavetex.client.streaming.level_prefix` (see
docs/format.md: levels ``b..d`` are a byte prefix of every node blob):

- ``base``: pyramid levels ``0 .. min(d, b)``, i.e. up to ``level_ranges[min(d, b)][1]``;
- ``coeffsT``: node levels ``b .. d-1`` (at most the texture's own ``levels``), up to
  ``level_ranges[m-1][1]`` with ``m = min(levels, d - b)``, 0 bytes when ``m <= 0``;
- ``children``: node levels ``b .. d-2`` (no child step is taken from level ``d-1``).

Node-blob prefixes are rounded up to whole texture rows (the upload unit), capped at the
blob. A prefix is its own representation: ETag ``"<blob sha256>.levels-<d>"``, immutable
like the whole blob, and Range requests apply within it.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import BinaryIO

from wavetex.encoder.container import Manifest
from wavetex.server.errors import ParameterError, RangeNotSatisfiable

CHUNK = 256 * 1024


def prefix_length(m: Manifest, name: str, level: int) -> int:
    """Bytes of blob ``name`` needed to render every level ``0 .. level`` (module docstring)."""
    if not 0 <= level <= m.levels:
        raise ParameterError(f"levels={level} outside 0..{m.levels}")
    spec, b = m.blobs[name], m.base_levels
    if name == "base":
        return spec.level_ranges[min(level, b)][1]
    walked = max(level - b, 0)
    if name == "children":
        levels = max(walked - 1, 0)
    else:
        own = next(lv for blob, _, _, lv in m.coeff_textures if blob == name)
        levels = min(own, walked)
    end = spec.level_ranges[levels - 1][1] if levels > 0 else 0
    row = spec.nbytes // spec.height
    return min(-(-end // row) * row, spec.nbytes)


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
