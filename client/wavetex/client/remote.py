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
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.container import BlobSpec, Container, parse_manifest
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
            self.stats.plans.append({k: v for k, v in plan.items() if k != "blobs"})
            need = {
                name: [(int(a), int(b)) for a, b in blob["ranges"]]
                for name, blob in plan["blobs"].items()
            }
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
            return
        with ThreadPoolExecutor(FETCH_WORKERS) as pool:
            list(pool.map(lambda job: self._fetch(*job), jobs))
        for name in {name for name, *_ in jobs}:
            cache = self.blobs[name]
            with cache.locked():
                cache.record([(s, e) for n, s, e, _ in jobs if n == name])

    def _fetch(self, name: str, start: int, end: int, level: int | None) -> None:
        """Fetch ``[start, end)`` of blob ``name`` into its cache file (a whole level
        prefix when ``level`` is given, else one Range request)."""
        spec = self.manifest.blobs[name]
        url = f"{self.url}/blobs/{name}"
        import httpx

        try:
            if level is not None:
                response, expected = self.http.get(url, params={"levels": level}), 200
            else:
                range_ = {"Range": f"bytes={start}-{end - 1}"}
                response, expected = self.http.get(url, headers=range_), 206
        except httpx.TransportError as exc:
            raise InputError(f"{url}: cannot reach the server ({exc})") from None
        if response.status_code != expected:
            raise InputError(f"{url}: HTTP {response.status_code} {_message(response)}")
        etag = response.headers.get("etag", "")
        if not etag.startswith(f'"{spec.sha256}'):
            raise InputError(f"{url}: the server sent another version of the blob ({etag})")
        data = response.content
        if len(data) != end - start:
            raise InputError(f"{url}: expected {end - start} bytes, got {len(data)}")
        self.blobs[name].write(start, data)
        with self._lock:
            self.stats.requests += 1
            self.stats.fetched_bytes += len(data)
            self.stats.wire_bytes += response.num_bytes_downloaded


def _message(response: Any) -> str:
    try:
        return str(response.json()["error"]["message"])
    except (ValueError, KeyError, TypeError):
        return response.reason_phrase or ""


def _json(http: Any, url: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
    import httpx

    try:
        response = http.get(url, params=params)
    except httpx.TransportError as exc:
        raise InputError(f"{url}: cannot reach the server ({exc})") from None
    if response.status_code != 200:
        raise InputError(f"{url}: HTTP {response.status_code} {_message(response)}")
    try:
        out = response.json()
    except ValueError:
        raise InputError(f"{url}: the answer is not JSON") from None
    if not isinstance(out, dict):
        raise InputError(f"{url}: unexpected answer")
    return out
