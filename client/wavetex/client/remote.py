"""Rendering from a wavetex server: a container whose bytes arrive as the views need them.

The client trusts no server. :meth:`RemoteContainer.open` reads the dataset (``GET {url}``:
its manifest), checks it (:func:`~wavetex.encoder.container.parse_manifest`) and binds it
by :attr:`RemoteContainer.manifest_sha256`, the sha256 of its canonical JSON: a server's
claim (the ``X-Wavetex-Manifest-Sha256`` header or a ``manifest_sha256`` field) and a
caller's pin (``manifest_sha256=``) must equal it. Each blob is kept as a sparse file in
the cache directory, ``CACHE/<key[:2]>/<key>`` (the blob's bytes at their own offsets,
holes where nothing was fetched), beside ``<key>.json``, the ranges present. The key is
:func:`blob_identity`, the sha256 over what the bytes are verified by (the blob's sha256,
size, page size and page digests), never a name the server chooses: a manifest that
changes any digest lands in another entry, and two datasets with the same blob share one.

Version 4 containers carry a digest per page (``page_size`` bytes, docs/format.md): every
range is widened to whole pages and each page is checked against its digest on arrival,
before it is written; a bad page is a :class:`ContainerError` naming the server, the blob
and the page, and nothing of that fetch is recorded. A page read back from the cache is
checked again the first time this process uses it, and one damaged on disk is dropped
from the index and fetched again. Version 2 and 3 containers have no page digests: their
blobs are fetched whole and checked against their sha256 before anything is kept, so no
unverifiable byte enters the shared cache.

:meth:`RemoteContainer.require` (called by :func:`wavetex.client.textures.upload`) gets the
ranges a frame needs: without a view the level prefix (computed here from the manifest),
with one the server's plan (``GET {url}/plan``: only the nodes under the view's region). It
fetches what the cache lacks: a blob's whole level prefix in one ``GET ?levels=L``
(compressed where the server offers it; the rest of its last page by Range), anything
else as ``Range`` requests of whole pages, a few at a time. Everything not fetched reads
as zeros and is never reached by the frame's samples.

The cache directory is ``$WAVETEX_CACHE_DIR``, else ``$XDG_CACHE_HOME/wavetex``, else
``~/.cache/wavetex``. Needs the ``remote`` extra (httpx).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import mmap
import os
import threading
import time
import zlib
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.container import (
    MANIFEST_HEADER,
    MAX_MANIFEST_BYTES,
    BlobSpec,
    Container,
    Manifest,
    check_children,
    page_span,
    parse_manifest,
)
from wavetex.encoder.container import manifest_sha256 as manifest_digest
from wavetex.encoder.errors import ContainerError, InputError
from wavetex.encoder.plan import (
    FULL_REGION,
    Ranges,
    View,
    level_prefix,
    merge_ranges,
    subtract_ranges,
)

FETCH_WORKERS = 8
TIMEOUT = 60.0


def cache_dir() -> Path:
    """Where fetched blob bytes are kept (module docstring)."""
    if path := os.environ.get("WAVETEX_CACHE_DIR"):
        return Path(path)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "wavetex"


def blob_identity(spec: BlobSpec, page_size: int) -> str:
    """The cache key of a blob: the sha256 over what the client verifies its bytes by
    (sha256, size, page size and page digests; the last two empty before version 4), so
    a manifest that names another digest for any page lands in another cache entry."""
    text = f"wavetex blob\0{spec.sha256}\0{spec.nbytes}\0{page_size}\0{spec.pages}"
    return hashlib.sha256(text.encode()).hexdigest()


class BlobCache:
    """One blob's sparse cache file and the ranges it holds (module docstring): whole
    pages, each checked against its digest when it arrived, and again when this process
    first reads it from the file; before version 4 (no page digests), only the whole blob,
    checked against its sha256."""

    def __init__(self, root: Path, spec: BlobSpec, page_size: int = 0) -> None:
        self.spec, self.page_size = spec, page_size
        self.key = blob_identity(spec, page_size)
        folder = root / self.key[:2]
        folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / self.key
        self.index = folder / f"{self.key}.json"
        self.lock = folder / f"{self.key}.lock"
        with open(self.path, "ab") as f:
            if os.fstat(f.fileno()).st_size != spec.nbytes:
                f.truncate(spec.nbytes)
        self._map: mmap.mmap | None = None
        self.verified = False
        self.good: set[int] = set()  # pages checked by this process (version 4)

    @property
    def paged(self) -> bool:
        """Whether the blob has page digests (version 4): partial bytes are verifiable."""
        return self.page_size > 0

    def pages(self, start: int, end: int) -> range:
        """The pages that hold bytes ``[start, end)``."""
        return range(start // self.page_size, -(-end // self.page_size))

    def have(self) -> Ranges:
        try:
            raw = json.loads(self.index.read_text())
            ranges = [(int(a), int(b)) for a, b in raw]
        except (OSError, ValueError, TypeError):
            return []
        return merge_ranges([(max(a, 0), min(b, self.spec.nbytes)) for a, b in ranges])

    def usable(self, need: Ranges) -> Ranges:
        """The ranges held, after checking the pages of ``need`` this process has not
        checked yet against their digests (a blob without page digests: its sha256, once
        it is whole). Bytes that fail (damaged on this disk) are dropped from the index, so
        they are fetched again."""
        have = self.have()
        if not have:
            return have
        if not self.paged:
            if have != [(0, self.spec.nbytes)]:  # never recorded by this build: fetch again
                return []
            if not self.verified:
                digest = hashlib.sha256()
                for _lo, data in self._read(0, self.spec.nbytes):
                    digest.update(data)
                if digest.hexdigest() != self.spec.sha256:
                    self.forget()
                    return []
                self.verified = True
            return have
        ps, n = self.page_size, self.spec.nbytes
        todo = [  # pages of need held and not checked yet, as byte runs
            (p * ps, min((p + 1) * ps, n))
            for a, b in _intersect(need, have)
            for p in self.pages(a, b)
            if p not in self.good
        ]
        bad: Ranges = []
        for s, e in merge_ranges(todo):
            for lo, data in self._read(s, e):
                for i, page in enumerate(self.pages(lo, lo + len(data))):
                    chunk = data[i * ps : (i + 1) * ps]
                    if self.spec.check_pages(page, chunk, ps) is None:
                        self.good.add(page)
                    else:
                        bad.append((page * ps, min((page + 1) * ps, n)))
        if bad:
            with self.locked():
                kept = subtract_ranges(self.have(), merge_ranges(bad))
                self._write_index(kept)
            return kept
        return have

    def _read(self, start: int, end: int) -> Iterator[tuple[int, bytes]]:
        """The cache file's bytes ``[start, end)`` in page-aligned chunks of about 4 MiB."""
        step = max(self.page_size, 1) * max(1, (4 << 20) // max(self.page_size, 1))
        fd = os.open(self.path, os.O_RDONLY)
        try:
            for lo in range(start, end, step):
                yield lo, os.pread(fd, min(step, end - lo), lo)
        finally:
            os.close(fd)

    @contextmanager
    def locked(self) -> Iterator[None]:
        """Serializes writers of this blob (other processes sharing the cache)."""
        with open(self.lock, "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def write(self, start: int, data: bytes) -> None:
        fd = os.open(self.path, os.O_WRONLY)
        try:
            os.pwrite(fd, data, start)
        finally:
            os.close(fd)

    def record(self, added: Ranges) -> None:
        """Add ``added`` to the index (after their bytes were written and verified)."""
        self._write_index(merge_ranges(self.have() + added))

    def _write_index(self, ranges: Ranges) -> None:
        tmp = self.index.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(ranges))
        os.replace(tmp, self.index)

    def complete(self) -> bool:
        return self.have() == [(0, self.spec.nbytes)] or self.spec.nbytes == 0

    def view(self) -> memoryview:
        if self.spec.nbytes == 0:
            return memoryview(b"")
        if self._map is None:
            with open(self.path, "rb") as f:
                self._map = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        data = memoryview(self._map)
        if not self.verified and self.complete():
            if hashlib.sha256(data).hexdigest() != self.spec.sha256:
                self.forget()
                raise ContainerError(f"cached blob {self.path} is corrupt (sha256 mismatch)")
            self.verified = True
        return data

    def forget(self) -> None:
        self.index.unlink(missing_ok=True)
        self.good.clear()


def _intersect(a: Ranges, b: Ranges) -> Ranges:
    """The bytes in both ``a`` and ``b`` (each ascending and disjoint)."""
    out: Ranges = []
    i = j = 0
    while i < len(a) and j < len(b):
        lo, hi = max(a[i][0], b[j][0]), min(a[i][1], b[j][1])
        if lo < hi:
            out.append((lo, hi))
        if a[i][1] < b[j][1]:
            i += 1
        else:
            j += 1
    return out


@dataclass(frozen=True)
class Fetch:
    """One verification unit of blob ``name``: bytes ``[start, end)`` (whole pages, or
    the whole blob before version 4), fetched as a level prefix (``levels``, the prefix
    ``prefix`` bytes long, and the rest of its last page by Range) or one Range request."""

    name: str
    start: int
    end: int
    levels: int | None = None
    prefix: int = 0


@dataclass
class FetchStats:
    """What the fetches of a container cost: requests, bytes received (``wire_bytes``,
    compressed where the server compressed) and stored, and bytes already cached."""

    requests: int = 0
    fetched_bytes: int = 0
    wire_bytes: int = 0
    cached_bytes: int = 0
    plans: list[dict[str, Any]] = field(default_factory=list)


class RemoteContainer(Container):
    """A container served by ``wavetex serve`` at ``url`` (``.../v1/datasets/ID``); a
    :class:`~wavetex.encoder.container.BlobSource` whose bytes arrive in ``require``."""

    def __init__(
        self,
        url: str,
        raw: dict[str, Any],
        http: Any,
        cache: Path,
        manifest_sha256: str | None = None,
        claimed: str | None = None,
    ) -> None:
        if not isinstance(raw.get("manifest"), dict):
            raise InputError(f"{url}: not a wavetex dataset")
        try:
            digest = manifest_digest(raw["manifest"])
        except ValueError:  # a NaN or infinity: parse_manifest names where
            digest = ""
        manifest = parse_manifest(raw["manifest"], url)
        for what, expected in (("the pinned", manifest_sha256), ("the server's", claimed)):
            if expected is not None and expected.strip().strip('"').lower() != digest:
                raise ContainerError(
                    f"{url}: the manifest's sha256 is {digest}, not {expected[:70]!r}"
                    f" ({what} manifest sha256)"
                )
        super().__init__(manifest, b"", url)
        self.manifest_sha256 = digest  # what the manifest is bound by (module docstring)
        self.url, self.http = url.rstrip("/"), http
        self.file_bytes = int(raw.get("file_bytes", 0))
        self.blobs = {
            name: BlobCache(cache, spec, manifest.page_size)
            for name, spec in manifest.blobs.items()
        }
        self.stats = FetchStats()
        self._lock = threading.Lock()
        self._tree_checked = False

    @classmethod
    def open(  # type: ignore[override]
        cls, url: str, cache: Path | None = None, manifest_sha256: str | None = None
    ) -> RemoteContainer:
        """Read the dataset at ``url``; ``manifest_sha256`` (hex, optional) pins its
        manifest (:func:`~wavetex.encoder.container.manifest_sha256` of the file's)."""
        try:
            import httpx
        except ImportError:
            raise InputError(
                "rendering from a server needs the remote extra: pip install 'wavetex[remote]'"
            ) from None
        http = httpx.Client(timeout=TIMEOUT, follow_redirects=True)
        try:
            raw, headers = _json_answer(http, url)
            if "manifest" not in raw:
                raise InputError(f"{url}: not a wavetex dataset")
            claimed = headers.get(MANIFEST_HEADER.lower()) or raw.get("manifest_sha256")
            claim = claimed if isinstance(claimed, str) else None
            if claimed is not None and claim is None:
                raise InputError(f"{url}: malformed manifest_sha256 {str(claimed)[:40]}")
            return cls(url, raw, http, cache or cache_dir(), manifest_sha256, claim)
        except BaseException:
            http.close()  # nothing else holds it: a failed open leaks no connection
            raise

    def close(self) -> None:
        self.http.close()

    def blob_bytes(self, name: str) -> memoryview:
        if name not in self.blobs:
            raise KeyError(name)
        return self.blobs[name].view()

    def base_level(self, level: int) -> NDArray[np.float32]:
        """As :meth:`Container.base_level`, fetching the base textures first if needed."""
        self.require(min(level, self.manifest.base_levels))
        return super().base_level(level)

    def require(self, level: int, view: View | None = None) -> None:
        """Fetch what rendering ``level`` of ``view`` (a :class:`View`; None: everything
        up to the level) needs and the cache lacks (module docstring)."""
        m = self.manifest
        if view is None or (m.dims <= 2 and view.region == FULL_REGION):  # all of each level
            prefix = level_prefix(m, level)
            need, whole = prefix.ranges(), set(prefix.ranges())
        else:
            x0, y0, x1, y1 = view.region
            params: dict[str, Any] = {"level": level, "region": f"{x0},{y0},{x1},{y1}"}
            if view.leading:
                params["leading"] = ",".join(str(u) for u in view.leading)
            plan = _json(self.http, f"{self.url}/plan", params)
            need = plan_ranges(m, level, plan, f"{self.url}/plan")
            self.stats.plans.append({k: v for k, v in plan.items() if k != "blobs"})
            whole = set()
        self._fetch_missing(need, whole, level)

    def fetch_ranges(self, need: dict[str, Ranges]) -> None:
        """Fetch the byte ranges ``need`` (blob -> sorted disjoint ranges) that the cache
        lacks, each widened to whole pages, a run of adjacent pages one Range request, at
        most ``FETCH_WORKERS`` in flight (the pages of :mod:`wavetex.client.paging`)."""
        self._fetch_missing({name: r for name, r in need.items() if r}, set(), None)

    def _fetch_missing(self, need: dict[str, Ranges], whole: set[str], level: int | None) -> None:
        """Fetch what the cache lacks of ``need``; the blobs in ``whole`` are level
        prefixes of ``level``, fetched in one compressible GET when nothing is cached."""
        jobs: list[Fetch] = []
        for name, ranges in need.items():
            cache = self.blobs[name]
            have = cache.usable(ranges)
            missing = subtract_ranges(ranges, have)
            self.stats.cached_bytes += sum(e - s for s, e in ranges) - sum(
                e - s for s, e in missing
            )
            n = cache.spec.nbytes
            if not missing:
                continue
            if not cache.paged:  # no page digests: the whole blob, checked by its sha256
                jobs.append(Fetch(name, 0, n))
            elif name in whole and not have and level is not None:  # one compressible GET
                end = page_span(0, ranges[0][1], cache.page_size, n)[1]
                jobs.append(Fetch(name, 0, end, level, ranges[0][1]))
            else:
                spans = merge_ranges([page_span(s, e, cache.page_size, n) for s, e in missing])
                jobs.extend(Fetch(name, s, e) for s, e in spans)
        if not jobs:
            self._check_tree()
            return
        with ThreadPoolExecutor(FETCH_WORKERS) as pool:
            list(pool.map(self._fetch, jobs))  # each verified before it is written
        for name in {job.name for job in jobs}:  # recorded only when every fetch passed
            cache = self.blobs[name]
            with cache.locked():
                cache.record([(job.start, job.end) for job in jobs if job.name == name])
        for name, ranges in need.items():  # a frame is never drawn with data missing
            if subtract_ranges(ranges, self.blobs[name].have()):
                raise InputError(f"{self.url}: blob {name} lacks bytes the frame needs")
        self._check_tree()

    def _check_tree(self) -> None:
        """Once the children blob is whole (and its sha256 checked), check the tree's
        structure as every reader does (:func:`~wavetex.encoder.container.check_children`)."""
        cache = self.blobs["children"]
        if not self._tree_checked and cache.complete():
            words = np.frombuffer(cache.view(), "<u4")
            check_children(self.manifest, words, self.url)
            self._tree_checked = True

    def _fetch(self, job: Fetch) -> None:
        """Fetch ``job``'s bytes, check them (each page against its digest; a blob without
        page digests against its sha256) and write them into the cache file; a bad page
        raises :class:`ContainerError` and nothing of it is written."""
        name, start, end = job.name, job.start, job.end
        cache = self.blobs[name]
        spec = cache.spec
        url = f"{self.url}/blobs/{name}"
        if job.levels is not None:
            data, wire = self._get(url, spec, 0, job.prefix, job.levels)
            if job.prefix < end:  # the rest of the prefix's last page
                tail, more = self._get(url, spec, job.prefix, end, None)
                data, wire = data + tail, wire + more
        else:
            data, wire = self._get(url, spec, start, end, None, whole=not cache.paged)
        if cache.paged:
            bad = spec.check_pages(start // cache.page_size, data, cache.page_size)
            if bad is not None:
                lo = bad * cache.page_size
                hi = min(lo + cache.page_size, spec.nbytes)
                raise ContainerError(
                    f"{self.url}: blob {name} page {bad} (bytes {lo}-{hi - 1}) does not match"
                    " its digest in the manifest; nothing of it was cached"
                )
        elif hashlib.sha256(data).hexdigest() != spec.sha256:
            raise ContainerError(
                f"{self.url}: blob {name} does not match its sha256; nothing of it was cached"
            )
        cache.write(start, data)
        with self._lock:
            if cache.paged:
                cache.good.update(cache.pages(start, end))
            else:
                cache.verified = True
            self.stats.requests += 1 + (job.levels is not None and job.prefix < end)
            self.stats.fetched_bytes += len(data)
            self.stats.wire_bytes += wire

    def _get(
        self,
        url: str,
        spec: BlobSpec,
        start: int,
        end: int,
        level: int | None,
        whole: bool = False,
    ) -> tuple[bytes, int]:
        """Bytes ``[start, end)`` of a blob: its level prefix (``level``), the whole blob
        (``whole``) or one Range request; each read under a cap (:func:`_read_capped`)."""
        import httpx

        if level is not None or whole:  # gzip only: inflated under a cap here
            params = {"levels": level} if level is not None else None
            request = self.http.build_request(
                "GET", url, params=params, headers={"Accept-Encoding": "gzip"}
            )
            status = 200
        else:
            request = self.http.build_request(
                "GET", url, headers={"Range": f"bytes={start}-{end - 1}", "Accept-Encoding": "gzip"}
            )
            status = 206
        try:
            response = self.http.send(request, stream=True)
            try:
                return _read_capped(response, url, status, spec.sha256, end - start)
            finally:
                response.close()
        except httpx.TransportError as exc:
            raise InputError(f"{url}: cannot reach the server ({exc})") from None
        except httpx.DecodingError as exc:
            raise InputError(f"{url}: the answer does not decompress ({exc})") from None


def _read_capped(
    response: Any, url: str, status: int, sha256: str, expected: int
) -> tuple[bytes, int]:
    """The body of a streamed blob response, exactly ``expected`` bytes, and the bytes it
    took on the wire. ``expected`` (from the manifest and the plan) caps both what is read
    from the wire (with room for a compressor's framing) and what it inflates to: reading
    stops, with an error, as soon as either is past it, so a server cannot make the
    client hold more than one chunk beyond what it asked for."""
    if response.status_code != status:
        declared = response.headers.get("content-length", "")
        message = response.reason_phrase or ""
        if declared.isdigit() and int(declared) <= 1 << 16:  # a small error answer
            response.read()
            message = _message(response)
        raise InputError(f"{url}: HTTP {response.status_code} {message}")
    etag = response.headers.get("etag", "")
    if not etag.startswith(f'"{sha256}'):
        raise InputError(f"{url}: the server sent another version of the blob ({etag})")
    wire_cap = expected + expected // 64 + 4096
    declared = response.headers.get("content-length")
    if declared is not None and (not declared.isdigit() or int(declared) > wire_cap):
        raise InputError(f"{url}: the server announces {declared[:30]} bytes, expected {expected}")
    coding = response.headers.get("content-encoding", "identity").strip().lower()
    if coding not in ("identity", "gzip"):
        raise InputError(f"{url}: unasked-for content encoding {coding[:30]!r}")
    inflate = zlib.decompressobj(16 + zlib.MAX_WBITS) if coding == "gzip" else None
    too_much = f"{url}: the server sent more than the {expected} bytes expected"
    chunks: list[bytes] = []
    got = wire = 0
    for raw in response.iter_raw():
        wire += len(raw)
        if wire > wire_cap:
            raise InputError(too_much)
        while raw:  # inflate at most one byte past the cap, whatever the ratio
            if inflate is None:
                out, raw = raw, b""
            else:
                try:
                    out = inflate.decompress(raw, expected - got + 1)
                except zlib.error as exc:
                    raise InputError(f"{url}: the answer does not decompress ({exc})") from None
                raw = inflate.unconsumed_tail
            got += len(out)
            if got > expected:
                raise InputError(too_much)
            chunks.append(out)
            if inflate is not None and not out and raw:
                raise InputError(f"{url}: the answer does not decompress")
    if inflate is not None and (not inflate.eof or inflate.unused_data):
        raise InputError(f"{url}: the compressed answer is truncated or has trailing bytes")
    if got != expected:
        raise InputError(f"{url}: expected {expected} bytes, got {got}")
    return b"".join(chunks), wire


MAX_PLAN_RANGES = 1 << 20  # ranges of one plan, all blobs together


def plan_ranges(m: Manifest, level: int, plan: dict[str, Any], url: str) -> dict[str, Ranges]:
    """A server's plan for ``level``, checked against the manifest before anything is
    cached: every range ascending, disjoint and inside the level prefix of its blob (the
    server's ranges always are, :mod:`wavetex.encoder.plan`), at most
    :data:`MAX_PLAN_RANGES` of them, and each blob's prefix of the levels fetched whole
    (``min(b, level)``: the base pyramid, the roots) covered; anything else is refused."""
    prefix = level_prefix(m, level).blobs
    whole = level_prefix(m, min(m.base_levels, level)).blobs
    blobs = plan.get("blobs")
    if not isinstance(blobs, dict) or not set(blobs) <= set(prefix):
        raise InputError(f"{url}: malformed plan (unknown blobs)")
    need: dict[str, Ranges] = {}
    count = 0
    for name, size in prefix.items():
        raw = blobs.get(name, {"ranges": []})
        ranges = raw.get("ranges") if isinstance(raw, dict) else None
        if not isinstance(ranges, list):
            raise InputError(f"{url}: malformed plan (blob {name})")
        count += len(ranges)
        if count > MAX_PLAN_RANGES:
            raise InputError(f"{url}: the plan has more than {MAX_PLAN_RANGES} ranges")
        out: Ranges = []
        end = 0
        for r in ranges:
            if (
                not isinstance(r, list)
                or len(r) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in r)
                or not end <= r[0] < r[1] <= size
            ):
                raise InputError(
                    f"{url}: plan range {str(r)[:40]} of blob {name} is outside its"
                    f" level prefix [0, {size}) or out of order"
                )
            out.append((r[0], r[1]))
            end = r[1]
        if whole.get(name) and subtract_ranges([(0, whole[name])], out):
            raise InputError(f"{url}: the plan leaves out levels of blob {name} it must hold")
        if out:
            need[name] = out
    return need


def _message(response: Any) -> str:
    try:
        return str(response.json()["error"]["message"])
    except (ValueError, KeyError, TypeError):
        return response.reason_phrase or ""


MAX_JSON_BYTES = MAX_MANIFEST_BYTES + (4 << 20)  # a dataset's (its manifest) or plan's answer
BUSY_RETRIES = 3  # a busy answer (503/429 with Retry-After) asked again at most this often
BUSY_WAIT_S = 10.0  # and after at most this long each time


def _json(http: Any, url: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
    """A JSON object from ``url``, read streaming, uncompressed, at most MAX_JSON_BYTES."""
    return _json_answer(http, url, params)[0]


def _json_answer(
    http: Any, url: str, params: dict[str, Any] | None = None
) -> tuple[dict[str, Any], dict[str, str]]:
    """As :func:`_json`, with the answer's headers (lower-case names)."""
    for attempt in range(BUSY_RETRIES + 1):
        try:
            return _json_once(http, url, params)
        except ServerBusy as busy:
            if attempt == BUSY_RETRIES:
                raise InputError(str(busy)) from None
            time.sleep(busy.wait)
    raise AssertionError("unreachable")


class ServerBusy(Exception):
    """A 503 or 429 answer with ``Retry-After`` (seconds): asked again after ``wait``."""

    def __init__(self, message: str, wait: float) -> None:
        super().__init__(message)
        self.wait = wait


def _retry_after(value: str | None) -> float | None:
    """``Retry-After`` in seconds (the delay form; at most BUSY_WAIT_S), None if absent."""
    if value is None or not value.strip().isdigit():
        return None
    return min(float(value.strip()), BUSY_WAIT_S)


def _json_once(
    http: Any, url: str, params: dict[str, Any] | None
) -> tuple[dict[str, Any], dict[str, str]]:
    import httpx

    try:
        with http.stream("GET", url, params=params, headers={"Accept-Encoding": "identity"}) as r:
            if r.status_code != 200:
                declared = r.headers.get("content-length", "")
                message = r.reason_phrase or ""
                if declared.isdigit() and int(declared) <= 1 << 16:
                    r.read()
                    message = _message(r)
                wait = _retry_after(r.headers.get("retry-after"))
                if r.status_code in (429, 503) and wait is not None:
                    raise ServerBusy(f"{url}: HTTP {r.status_code} {message}", wait)
                raise InputError(f"{url}: HTTP {r.status_code} {message}")
            if r.headers.get("content-encoding", "identity").strip().lower() != "identity":
                raise InputError(f"{url}: unasked-for content encoding")
            headers = {k.lower(): v for k, v in r.headers.items()}
            body = bytearray()
            for chunk in r.iter_raw():
                body += chunk
                if len(body) > MAX_JSON_BYTES:
                    raise InputError(f"{url}: the answer is longer than {MAX_JSON_BYTES} bytes")
    except httpx.TransportError as exc:
        raise InputError(f"{url}: cannot reach the server ({exc})") from None
    try:
        out = json.loads(body)
    except ValueError:
        raise InputError(f"{url}: the answer is not JSON") from None
    if not isinstance(out, dict):
        raise InputError(f"{url}: unexpected answer")
    return out, headers
