"""Rendering from a wavetex server: a container whose bytes arrive as the views need them.

:meth:`RemoteContainer.open` reads the dataset (``GET {url}``: its manifest) and keeps each
blob as a sparse file in the cache directory, ``CACHE/<sha256[:2]>/<sha256>`` (the blob's
bytes at their own offsets, holes where nothing was fetched), beside ``<sha256>.json``, the
ranges present. Blobs are immutable and named by their sha256, which is also their ETag,
so a cached range never goes stale and two datasets with the same blob share it. A blob
whose every byte is present is checked against its sha256 before use; a partial one cannot
be, and relies on each response carrying the blob's ETag.

:meth:`RemoteContainer.require` (called by :func:`wavetex.client.textures.upload`) gets the
ranges a frame needs: without a view the level prefix (computed here from the manifest),
with one the server's plan (``GET {url}/plan``: only the nodes under the view's region). It
fetches what the cache lacks: a blob's whole level prefix in one ``GET ?levels=L``
(compressed where the server offers it), anything else as ``Range`` requests, a few at a
time. Everything not fetched reads as zeros and is never reached by the frame's samples.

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
    BlobSpec,
    Container,
    Manifest,
    check_children,
    parse_manifest,
)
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


class BlobCache:
    """One blob's sparse cache file and the ranges it holds (module docstring)."""

    def __init__(self, root: Path, spec: BlobSpec) -> None:
        self.spec = spec
        folder = root / spec.sha256[:2]
        folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / spec.sha256
        self.index = folder / f"{spec.sha256}.json"
        self.lock = folder / f"{spec.sha256}.lock"
        with open(self.path, "ab") as f:
            if os.fstat(f.fileno()).st_size != spec.nbytes:
                f.truncate(spec.nbytes)
        self._map: mmap.mmap | None = None
        self.verified = False

    def have(self) -> Ranges:
        try:
            raw = json.loads(self.index.read_text())
            ranges = [(int(a), int(b)) for a, b in raw]
        except (OSError, ValueError, TypeError):
            return []
        return merge_ranges([(max(a, 0), min(b, self.spec.nbytes)) for a, b in ranges])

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
        """Add ``added`` to the index (after their bytes were written), atomically."""
        ranges = merge_ranges(self.have() + added)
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

    def __init__(self, url: str, raw: dict[str, Any], http: Any, cache: Path) -> None:
        manifest = parse_manifest(raw["manifest"], url)
        super().__init__(manifest, b"", url)
        self.url, self.http = url.rstrip("/"), http
        self.file_bytes = int(raw.get("file_bytes", 0))
        self.blobs = {name: BlobCache(cache, spec) for name, spec in manifest.blobs.items()}
        self.stats = FetchStats()
        self._lock = threading.Lock()
        self._tree_checked = False

    @classmethod
    def open(cls, url: str, cache: Path | None = None) -> RemoteContainer:  # type: ignore[override]
        try:
            import httpx
        except ImportError:
            raise InputError(
                "rendering from a server needs the remote extra: pip install 'wavetex[remote]'"
            ) from None
        http = httpx.Client(timeout=TIMEOUT, follow_redirects=True)
        try:
            raw = _json(http, url)
            if "manifest" not in raw:
                raise InputError(f"{url}: not a wavetex dataset")
            return cls(url, raw, http, cache or cache_dir())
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
        jobs: list[tuple[str, int, int, int | None]] = []
        for name, ranges in need.items():
            cache = self.blobs[name]
            have = cache.have()
            missing = subtract_ranges(ranges, have)
            self.stats.cached_bytes += sum(e - s for s, e in ranges) - sum(
                e - s for s, e in missing
            )
            if missing and name in whole and not have:  # a whole prefix: one compressible GET
                jobs.append((name, 0, ranges[0][1], level))
            else:
                jobs.extend((name, s, e, None) for s, e in missing)
        if not jobs:
            self._check_tree()
            return
        with ThreadPoolExecutor(FETCH_WORKERS) as pool:
            list(pool.map(lambda job: self._fetch(*job), jobs))
        for name in {name for name, *_ in jobs}:
            cache = self.blobs[name]
            with cache.locked():
                cache.record([(s, e) for n, s, e, _ in jobs if n == name])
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

    def _fetch(self, name: str, start: int, end: int, level: int | None) -> None:
        """Fetch ``[start, end)`` of blob ``name`` into its cache file (a whole level
        prefix when ``level`` is given, else one Range request)."""
        spec = self.manifest.blobs[name]
        url = f"{self.url}/blobs/{name}"
        import httpx

        if level is not None:
            request = self.http.build_request(  # gzip only: inflated under a cap here
                "GET", url, params={"levels": level}, headers={"Accept-Encoding": "gzip"}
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
                data, wire = _read_capped(response, url, status, spec.sha256, end - start)
            finally:
                response.close()
        except httpx.TransportError as exc:
            raise InputError(f"{url}: cannot reach the server ({exc})") from None
        except httpx.DecodingError as exc:
            raise InputError(f"{url}: the answer does not decompress ({exc})") from None
        self.blobs[name].write(start, data)
        with self._lock:
            self.stats.requests += 1
            self.stats.fetched_bytes += len(data)
            self.stats.wire_bytes += wire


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


MAX_JSON_BYTES = 64 << 20  # a dataset's or plan's answer (manifests may carry extras)


def _json(http: Any, url: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
    """A JSON object from ``url``, read streaming, uncompressed, at most MAX_JSON_BYTES."""
    import httpx

    try:
        with http.stream("GET", url, params=params, headers={"Accept-Encoding": "identity"}) as r:
            if r.status_code != 200:
                declared = r.headers.get("content-length", "")
                message = r.reason_phrase or ""
                if declared.isdigit() and int(declared) <= 1 << 16:
                    r.read()
                    message = _message(r)
                raise InputError(f"{url}: HTTP {r.status_code} {message}")
            if r.headers.get("content-encoding", "identity").strip().lower() != "identity":
                raise InputError(f"{url}: unasked-for content encoding")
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
    return out
