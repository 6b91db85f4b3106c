"""Serving blob bytes: level prefixes, strong ETags, conditional and Range requests.

**Level prefix** (``?levels=d``, ``0 <= d <= h``; a larger d is h): the bytes of a blob
that render every level ``<= d``, :func:`wavetex.encoder.plan.level_prefix` (levels
``b..d`` are a byte prefix of every node blob, rounded up to whole texture rows). A prefix
is its own representation: ETag ``"<blob sha256>.levels-<d>"``, immutable like the whole
blob, and Range requests apply within it.

**Compression**: a whole representation (no Range) goes zstd- or gzip-compressed where
``Accept-Encoding`` allows, with its own ETag (``...+zstd"``) and ``Vary: Accept-Encoding``.
A compressed representation of at most :data:`COMPRESS_WHOLE` bytes is made once and kept
(:class:`CompressedAnswers`: per file identity, blob, prefix and coding, least recently
used first out within a byte budget), so it is not compressed again per request and the
fast path can send it; larger ones are compressed as they stream.

**Verification**: no byte is served unchecked. A version 4 container carries a digest per
page (docs/format.md): before an answer is made, the pages it covers that were not checked
yet for this identity of the file are read and checked, and remembered
(:meth:`Served.verify`); a page that fails is refused with a 500 for every request that
covers it (one log line when found), while requests for other pages are served. A version
2 or 3 file is checked whole against the blob's sha256 on the first read of the blob. The
fast path (:mod:`wavetex.server.fastpath`) never checks: an answer that would need a check
goes to the route, which runs in a worker thread, so the event loop never hashes.

**Where the bytes come from**: a :class:`RangeReader` per open container. A local file
(:class:`FileReader`: ``os.pread``, memory-mapped for the manifest and plans) or an object
in an S3-compatible bucket (:class:`wavetex.server.s3store.ObjectReader`: Range GETs, each
conditional on the ETag seen at open, and :class:`RangeContainer`). The identity that keys
the checks and the kept compressed answers is the reader's: device, inode, size and mtime
of a file; bucket, key, ETag and size of an object. A reader that is not ``local`` (a
read is a network request) is never read on the event loop: the fast path answers only
what needs no read (a 304, a kept compressed answer).
"""

from __future__ import annotations

import hashlib
import json
import logging
import mmap
import os
import re
import threading
import zlib
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, BinaryIO, Protocol, runtime_checkable

import numpy as np

from wavetex.encoder.container import (
    HEADER,
    MAGIC,
    MAX_MANIFEST_BYTES,
    READ_VERSIONS,
    BlobSpec,
    Container,
    Manifest,
    check_children,
    page_digests,
    parse_manifest,
)
from wavetex.encoder.errors import ContainerError, UnsupportedVersion
from wavetex.encoder.plan import level_prefix
from wavetex.server.catalog import Catalog
from wavetex.server.errors import BlobNotFound, ParameterError, RangeNotSatisfiable
from wavetex.server.storage import Store

CHUNK = 256 * 1024
IMMUTABLE = "public, max-age=31536000, immutable"
SERVED_DATASETS = 256  # datasets kept open (memory-mapped) for reads
ZSTD_LEVEL = 3
GZIP_LEVEL = 6
MAX_LEVELS = 64  # the largest ``levels`` a request may name (a tree has fewer)
DIGITS = re.compile(r"[0-9]{1,18}")  # a number in a request: ASCII digits, < 2**63
COMPRESSED_BUDGET = 256 << 20  # bytes of compressed answers kept (CompressedAnswers)
COMPRESS_WHOLE = 32 << 20  # representations up to this size are compressed once and kept
OPENING_BYTES = 64 << 10  # a ranged container's first read: the header and (most) manifests

log = logging.getLogger("wavetex.server")


def parse_levels(text: str) -> int:
    """The ``levels`` query parameter of a blob read: ASCII digits, ``0..MAX_LEVELS``
    (:class:`ParameterError` otherwise). The fast path and the route both parse with it."""
    if not DIGITS.fullmatch(text) or int(text) > MAX_LEVELS:
        shown = text if len(text) <= 20 else f"{text[:20]}..."
        raise ParameterError(f"levels: expected a whole number 0..{MAX_LEVELS}, not {shown!r}")
    return int(text)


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
    first, dash, last = (part.strip() for part in spec.strip().partition("-"))
    if not dash or not (first or last):
        return None
    if (first and not DIGITS.fullmatch(first)) or (last and not DIGITS.fullmatch(last)):
        return None  # not ASCII digits, or too many of them: malformed, ignored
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


class CompressedAnswers:
    """Compressed representations, made once: a thread-safe LRU of ``budget`` bytes keyed
    by (file identity, blob, prefix, coding). A file that changes has another identity, so
    its old entries are never served and age out. Concurrent requests for one missing
    entry compress it once (the others wait for it)."""

    def __init__(self, budget: int = COMPRESSED_BUDGET) -> None:
        self.budget, self.size = budget, 0
        self._entries: OrderedDict[tuple[Any, ...], bytes] = OrderedDict()
        self._making: dict[tuple[Any, ...], threading.Lock] = {}
        self._lock = threading.Lock()

    def get(self, key: tuple[Any, ...]) -> bytes | None:
        with self._lock:
            body = self._entries.get(key)
            if body is not None:
                self._entries.move_to_end(key)
            return body

    def get_or_make(self, key: tuple[Any, ...], make: Callable[[], bytes]) -> bytes:
        """The entry ``key``, made by ``make()`` (once, whoever asks meanwhile) if missing."""
        body = self.get(key)
        if body is not None:
            return body
        with self._lock:
            making = self._making.setdefault(key, threading.Lock())
        try:
            with making:
                body = self.get(key)
                if body is None:
                    body = make()
                    self._put(key, body)
        finally:
            with self._lock:
                self._making.pop(key, None)
        return body

    def _put(self, key: tuple[Any, ...], body: bytes) -> None:
        if len(body) > self.budget:
            return
        with self._lock:
            old = self._entries.pop(key, None)
            self.size += len(body) - (len(old) if old is not None else 0)
            self._entries[key] = body
            while self.size > self.budget:
                _, dropped = self._entries.popitem(last=False)
                self.size -= len(dropped)


def file_identity(f: BinaryIO) -> tuple[int, int, int, int]:
    """What tells an open file's bytes apart from the ones a reader checked: device,
    inode, size and modification time (os.fstat)."""
    st = os.fstat(f.fileno())
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


@runtime_checkable
class RangeReader(Protocol):
    """The bytes of one stored container, read by range: :class:`FileReader` (a local
    file) or :class:`wavetex.server.s3store.ObjectReader` (an object in a bucket)."""

    local: bool  # a read is cheap (the page cache), so the event loop may make one
    chunk: int  # bytes per read where a range is streamed or checked

    @property
    def identity(self) -> Hashable:
        """What the bytes were when opened (keys the checks and the kept answers)."""
        ...

    @property
    def size(self) -> int:
        """Bytes of the container when opened."""
        ...

    def read(self, start: int, end: int) -> bytes:
        """Bytes ``[start, end)``: exactly ``end - start`` of them, of the bytes that were
        opened; :class:`ContainerError` when they are no longer there (the file shrank,
        the object changed)."""
        ...

    def changed(self) -> bool:
        """Whether the bytes are known to be no longer the ones opened."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class RangeStore(Protocol):
    """A store whose containers are read by range (:class:`RangeReader`), not as files."""

    def reader(self, key: str) -> RangeReader:
        """The container of ``key``, open for range reads; :class:`NotFound` if absent."""
        ...


class FileReader:
    """:class:`RangeReader` of an open local file (``os.pread``, never the memory map: a
    file that shrinks under the server gives an error, not SIGBUS)."""

    local = True
    chunk = CHUNK

    def __init__(self, file: BinaryIO, label: object = "<file>") -> None:
        self.file, self.label = file, label
        self._identity = file_identity(file)

    @property
    def identity(self) -> tuple[int, int, int, int]:
        return self._identity

    @property
    def size(self) -> int:
        return self._identity[2]

    def read(self, start: int, end: int) -> bytes:
        data = os.pread(self.file.fileno(), end - start, start)
        if len(data) != end - start:
            message = f"{self.label}: the file shrank under the server"
            log.error("%s (%d of %d bytes at %d)", message, len(data), end - start, start)
            raise ContainerError(message)
        return data

    def changed(self) -> bool:
        """Whether the file is no longer the one opened (size, inode or mtime differ)."""
        return file_identity(self.file) != self._identity

    def close(self) -> None:
        self.file.close()


class RangeContainer(Container):
    """A container read through a :class:`RangeReader` that is not a local file (an
    object in a bucket), so never held whole: :meth:`from_reader` reads the header and manifest
    (one read for most; :data:`OPENING_BYTES`) and checks them as
    :meth:`Container.from_buffer` does (magic, version, manifest sha256, the zero padding
    before the first blob, the size against the last blob's end); a blob the server needs
    whole (``children``, for region plans) is read on first use and checked like
    :meth:`Container.blob_bytes` (sha256, page digests) and, for ``children``, by
    :func:`check_children`, then kept. Blob bytes that are served are read and checked per
    page by :class:`Served`. The padding between later blobs is never read (nothing
    serves it)."""

    def __init__(self, manifest: Manifest, reader: RangeReader, path: object) -> None:
        super().__init__(manifest, None, path)
        self.reader = reader
        self._blobs: dict[str, bytes] = {}
        self._lock = threading.RLock()

    @classmethod
    def from_reader(cls, reader: RangeReader, path: object = "<object>") -> RangeContainer:
        size = reader.size

        def fail(why: str) -> ContainerError:
            return ContainerError(f"{path}: {why}")

        if size < HEADER.size:
            raise fail("truncated: shorter than the header")
        head = reader.read(0, min(size, OPENING_BYTES))
        magic, version, header_size, m_off, m_size, m_sha = HEADER.unpack_from(head, 0)
        if magic != MAGIC:
            raise fail("not a wavetex container (bad magic)")
        if version not in READ_VERSIONS:
            raise UnsupportedVersion(
                f"{path}: container format version {version!r}; this build reads {READ_VERSIONS}"
            )
        if header_size != HEADER.size or m_off != HEADER.size or m_off + m_size > size:
            raise fail("truncated or corrupt header")
        if m_size > MAX_MANIFEST_BYTES:
            raise fail(f"manifest of {m_size} bytes, more than {MAX_MANIFEST_BYTES}")
        if m_off + m_size > len(head):
            head += reader.read(len(head), m_off + m_size)
        raw = head[m_off : m_off + m_size]
        if hashlib.sha256(raw).digest() != m_sha:
            raise fail("corrupt manifest (sha256 mismatch)")
        try:
            decoded = json.loads(raw)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise fail(f"corrupt manifest ({exc})") from None
        manifest = parse_manifest(decoded, path)
        if manifest.version != version:
            raise fail(f"header version {version} != manifest version {manifest.version}")
        spans = sorted((s.offset, s.offset + s.nbytes) for s in manifest.blobs.values())
        if spans[-1][1] != size:
            raise fail(f"truncated or padded: {size} bytes, expected {spans[-1][1]}")
        first = spans[0][0]
        if first < m_off + m_size:
            raise fail("corrupt container (a blob overlaps the manifest)")
        if first > len(head):
            head += reader.read(len(head), first)
        if any(head[m_off + m_size : first]):
            raise fail("corrupt container (bytes between blobs)")
        return cls(manifest, reader, path)

    def blob_bytes(self, name: str) -> memoryview:
        spec = self.manifest.blobs.get(name)
        if spec is None:
            raise KeyError(name)
        with self._lock:
            data = self._blobs.get(name)
            if data is None:
                data = self.reader.read(spec.offset, spec.offset + spec.nbytes)
                if hashlib.sha256(data).hexdigest() != spec.sha256:
                    raise ContainerError(f"{self.path}: blob {name} is corrupt (sha256 mismatch)")
                ps = self.manifest.page_size
                if ps and page_digests(data, ps) != spec.pages:
                    raise ContainerError(
                        f"{self.path}: blob {name}: its page digests do not match its bytes"
                    )
                if name == "children":
                    words = np.frombuffer(data, dtype=np.dtype(spec.dtype))
                    check_children(self.manifest, words.reshape(-1, 2), self.path)
                self._blobs[name] = data
        return memoryview(data)


def open_reader(store: Store, key: str, label: object) -> RangeReader:
    """The container of ``key`` open for range reads: the store's own reader
    (:class:`RangeStore`) or its file (:class:`FileReader`)."""
    if isinstance(store, RangeStore):
        return store.reader(key)
    return FileReader(store.open(key), label)


def open_container(reader: RangeReader, label: object) -> Container:
    """The checked container of ``reader``: a local file memory-mapped and checked whole
    (:meth:`Container.from_buffer`), anything else a :class:`RangeContainer`."""
    if isinstance(reader, FileReader):
        buffer = mmap.mmap(reader.file.fileno(), 0, access=mmap.ACCESS_READ)
        return Container.from_buffer(buffer, label)
    return RangeContainer.from_reader(reader, label)


@dataclass(frozen=True)
class Served:
    """A stored dataset, open for reads: its container (for the manifest and plans), the
    :class:`RangeReader` its blob bytes are read from (an open binary file is taken as
    a :class:`FileReader`) and the reader's identity when it was opened. The bytes of an
    answer are checked before it is made (:meth:`verify`: the pages it covers, or a whole
    version 2/3 blob); a container whose identity changed is opened and checked again
    (:meth:`ServedCache.get`)."""

    container: Container
    reader: RangeReader
    identity: Hashable
    memo: dict[tuple[str, int | None], tuple[BlobSpec, int, str]] = field(default_factory=dict)
    verified: set[str] = field(default_factory=set)  # blobs that passed their sha256
    bad: dict[str, str] = field(default_factory=dict)  # blob name -> why it is refused
    pages_ok: dict[str, bytearray] = field(default_factory=dict)  # per page: 1 when checked
    bad_pages: dict[tuple[str, int], str] = field(default_factory=dict)  # -> why refused
    compressed: CompressedAnswers | None = None  # shared by the datasets of a ServedCache

    def __post_init__(self) -> None:
        if not isinstance(self.reader, RangeReader):  # an open file
            object.__setattr__(self, "reader", FileReader(self.reader, self.container.path))

    @property
    def manifest(self) -> Manifest:
        return self.container.manifest

    def changed(self) -> bool:
        """Whether the bytes are no longer the ones opened (a file's size, inode or mtime
        differ; an object's ETag did at a read)."""
        return self.reader.changed()

    def representation(self, name: str, levels: int | None) -> tuple[BlobSpec, int, str]:
        """Blob ``name`` (``levels``: its prefix): its spec, byte count and ETag."""
        key = (name, levels)
        known = self.memo.get(key)
        if known is None:
            m = self.manifest
            spec = m.blobs.get(name)
            if spec is None:
                raise BlobNotFound(f"{self.container.path} has no blob {name!r}")
            size = spec.nbytes if levels is None else prefix_length(m, name, levels)
            known = self.memo[key] = (spec, size, blob_etag(spec.sha256, levels))
        return known

    def _pages(self, name: str, spec: BlobSpec, start: int, end: int) -> tuple[bytearray, range]:
        ps = self.manifest.page_size
        ok = self.pages_ok.get(name)
        if ok is None:
            ok = self.pages_ok.setdefault(name, bytearray(-(-spec.nbytes // ps)))
        return ok, range(start // ps, -(-end // ps))

    def is_verified(self, name: str, spec: BlobSpec, start: int, end: int) -> bool:
        """Whether bytes ``[start, end)`` of blob ``name`` were checked (for this identity
        of the file), so that an answer can be made without reading them first."""
        if not self.manifest.page_size:
            return name in self.verified
        ok, pages = self._pages(name, spec, start, end)
        return all(ok[pages.start : pages.stop])

    def verify(
        self, name: str, spec: BlobSpec, start: int = 0, end: int | None = None, keep: int = 0
    ) -> bytes | None:
        """Check bytes ``[start, end)`` (default: all) of blob ``name`` before they are
        served: in a version 4 container each page they touch against its digest, once
        per identity of the file; in a version 2/3 one the whole blob against its sha256.
        :class:`ContainerError` (a 500) when one fails, logged once. Returns the bytes
        ``[start, end)`` when at most ``keep`` of them were all read by one read of the
        check (so the answer does not read them again: a second Range GET of an object),
        else None."""
        end = spec.nbytes if end is None else end
        if name in self.bad:
            raise ContainerError(self.bad[name])
        ps = self.manifest.page_size
        if ps and start < end:
            ok, pages = self._pages(name, spec, start, end)
            for page in pages:
                if (name, page) in self.bad_pages:
                    raise ContainerError(self.bad_pages[name, page])
            todo = [p for p in pages if not ok[p]]
            step = max(1, self.reader.chunk // ps)  # pages per read
            once = end - start <= keep and len(todo) == len(pages) <= step  # one read: kept
            data = b""
            i = 0
            while i < len(todo):
                j = i + 1  # a run of consecutive pages, at most ``step`` long
                while j < len(todo) and todo[j] == todo[j - 1] + 1 and j - i < step:
                    j += 1
                lo, hi = todo[i] * ps, min((todo[j - 1] + 1) * ps, spec.nbytes)
                data = self.read(spec.offset + lo, spec.offset + hi)
                failed = spec.check_pages(todo[i], data, ps)
                if failed is not None:
                    message = (
                        f"{self.container.path}: blob {name} page {failed} is corrupt"
                        " (it does not match its digest)"
                    )
                    log.error("refusing to serve %s", message)
                    self.bad_pages[name, failed] = message
                    raise ContainerError(message)
                ok[todo[i] : todo[j - 1] + 1] = b"\1" * (j - i)
                i = j
            if once:
                first = pages.start * ps
                return data[start - first : end - first]
            return None
        if name in self.verified or ps:
            return None
        digest = hashlib.sha256()
        for chunk in self.chunks(spec.offset, spec.offset + spec.nbytes):
            digest.update(chunk)
        if digest.hexdigest() != spec.sha256:
            message = f"{self.container.path}: blob {name} is corrupt (sha256 mismatch)"
            log.error("refusing to serve %s", message)
            self.bad[name] = message
            raise ContainerError(message)
        self.verified.add(name)
        return None

    def read(self, start: int, end: int) -> bytes:
        """Container bytes ``[start, end)``; :class:`ContainerError` if they are gone."""
        return self.reader.read(start, end)

    def chunks(self, start: int, end: int) -> Iterator[bytes]:
        step = self.reader.chunk
        for lo in range(start, end, step):
            yield self.read(lo, min(lo + step, end))


class ServedCache:
    """The last :data:`SERVED_DATASETS` datasets read, by id (thread-safe). Datasets are
    immutable, so an entry stays right until the dataset is deleted (:meth:`forget`) or
    its file changes on disk (each :meth:`get` compares the file's identity; a changed
    file is logged and opened again, so its damage is found and answered with a 500)."""

    def __init__(
        self,
        catalog: Catalog,
        store: Store,
        size: int = SERVED_DATASETS,
        compressed_budget: int = COMPRESSED_BUDGET,
    ) -> None:
        self.catalog, self.store, self.size = catalog, store, size
        self.compressed = CompressedAnswers(compressed_budget)
        self._entries: OrderedDict[str, Served] = OrderedDict()
        self._lock = threading.Lock()

    def peek(self, dataset_id: str) -> Served | None:
        """The open dataset, when it is open and its file unchanged; else None (then
        :meth:`get` opens it, reading and checking: not a thing for the event loop)."""
        with self._lock:
            served = self._entries.get(dataset_id)
        return served if served is not None and not served.changed() else None

    def get(self, dataset_id: str) -> Served:
        with self._lock:
            served = self._entries.get(dataset_id)
            if served is not None:
                self._entries.move_to_end(dataset_id)
        if served is not None:
            if not served.changed():
                return served
            log.error(
                "dataset %s: its container changed on disk (or in the bucket); opening it again",
                dataset_id,
            )
            self.forget(dataset_id)
        row = self.catalog.dataset(dataset_id)  # DatasetNotFound
        label = f"dataset {dataset_id}"
        reader = open_reader(self.store, row["key"], label)
        try:
            container = open_container(reader, label)
        except (OSError, ValueError) as exc:  # ContainerError is a ValueError
            reader.close()
            log.error("dataset %s: cannot open its container: %s", dataset_id, exc)
            if isinstance(exc, ContainerError):
                raise
            raise ContainerError(f"dataset {dataset_id}: cannot read its container") from None
        served = Served(container, reader, reader.identity, compressed=self.compressed)
        with self._lock:
            self._entries[dataset_id] = served
            while len(self._entries) > self.size:
                self._entries.popitem(last=False)
        return served

    def forget(self, dataset_id: str) -> None:
        with self._lock:
            self._entries.pop(dataset_id, None)


@dataclass(frozen=True)
class Answer:
    """An HTTP answer: ``body`` whole (bytes) or as a stream of chunks."""

    status: int
    headers: dict[str, str]
    body: bytes | Iterator[bytes]


@dataclass(frozen=True, kw_only=True)
class BlobRequest:
    """What a blob read asks for: the level prefix and the request headers that shape the
    answer (each None when absent)."""

    levels: int | None = None
    range: str | None = None
    if_none_match: str | None = None
    if_range: str | None = None
    accept_encoding: str | None = None

    @classmethod
    def from_headers(cls, headers: Mapping[str, str], levels: int | None = None) -> BlobRequest:
        """From a mapping of lower-case header names (e.g. Starlette's ``Headers``)."""
        return cls(
            levels=levels,
            range=headers.get("range"),
            if_none_match=headers.get("if-none-match"),
            if_range=headers.get("if-range"),
            accept_encoding=headers.get("accept-encoding"),
        )


class NotVerified(Exception):
    """:func:`answer_blob` with ``check=False``: the answer needs bytes not checked yet,
    compressing, or a read that is not ``local`` (a Range GET of an object): work for a
    worker thread, not the event loop."""


def answer_blob(
    served: Served,
    name: str,
    request: BlobRequest,
    whole_limit: int = 4 * CHUNK,
    check: bool = True,
) -> Answer:
    """The answer to ``GET .../blobs/NAME[?levels=d]`` for ``request`` (module docstring);
    identity bodies up to ``whole_limit`` bytes come whole, larger ones and compressed
    ones as streams (compressed ones up to :data:`COMPRESS_WHOLE` bytes come whole, made
    once: :class:`CompressedAnswers`). The bytes it covers are checked first
    (:meth:`Served.verify`); with ``check=False`` (the event loop's fast path)
    :class:`NotVerified` is raised instead when that, or compressing, would be needed."""
    levels, range_, if_range = request.levels, request.range, request.if_range
    if levels is not None:  # levels 0..d with d past the tree: every level, as d = h
        levels = min(levels, served.manifest.levels)
    if_none_match, accept_encoding = request.if_none_match, request.accept_encoding
    spec, size, etag = served.representation(name, levels)
    span = parse_range(range_, size) if range_ and if_range in (None, etag) else None
    coding = None if span is not None else choose_encoding(accept_encoding)
    if coding is not None:
        etag = encoded_etag(etag, coding)
    headers = {
        "ETag": etag,
        "Cache-Control": IMMUTABLE,
        "Accept-Ranges": "bytes",
        "Vary": "Accept-Encoding",
    }
    if etag_matches(if_none_match, etag):
        return Answer(304, headers, b"")
    start, end = span or (0, size)
    if not check and not served.is_verified(name, spec, start, end):
        raise NotVerified(name)
    remote = not check and not served.reader.local  # the event loop makes no network read
    if remote and (coding is None or served.compressed is None or size > COMPRESS_WHOLE):
        raise NotVerified(name)
    # bytes that fail their digest are never served; the check's read may be the body's
    checked = served.verify(name, spec, start, end, keep=whole_limit if coding is None else 0)
    lo, hi = spec.offset + start, spec.offset + end
    body: bytes | Iterator[bytes]
    if coding is not None:
        headers["Content-Encoding"] = coding
        cache = served.compressed
        if cache is not None and size <= COMPRESS_WHOLE:
            key = (served.identity, name, levels, coding)
            known = cache.get(key)
            if known is None and not check:
                raise NotVerified(name)  # compressing: the route's worker thread does it
            body = known or cache.get_or_make(
                key, lambda: b"".join(iter_compressed(served.chunks(lo, hi), coding))
            )
            headers["Content-Length"] = str(len(body))
        else:
            body = iter_compressed(served.chunks(lo, hi), coding)
    else:
        headers["Content-Length"] = str(end - start)
        if end - start > whole_limit:
            body = served.chunks(lo, hi)
        else:
            body = checked if checked is not None else served.read(lo, hi)
    if span is not None:
        headers["Content-Range"] = f"bytes {start}-{end - 1}/{size}"
    return Answer(206 if span else 200, headers, body)
