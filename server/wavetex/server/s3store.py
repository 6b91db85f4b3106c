"""Containers in an S3-compatible bucket: :class:`S3Store`, the object-store implementation
of :class:`wavetex.server.storage.Store` (the local directory is the other).

Layout under ``s3://BUCKET/PREFIX`` (the containers as in the local store)::

    PREFIX/containers/ab/abcdef....wct      the object whose bytes have sha256 abcdef...
    PREFIX/datasets/ID.json                 dataset ID's record: its row and manifest
    PREFIX/claims/abcdef.../ID              dataset ID names container abcdef... (empty)

Configuration (:func:`open_store`): ``WAVETEX_STORE=s3://bucket/prefix``; credentials,
region and profile from the usual ``AWS_*`` variables (``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_SESSION_TOKEN``, ``AWS_DEFAULT_REGION``, ``AWS_PROFILE``:
boto3's own chain, so instance roles work too); ``WAVETEX_S3_ENDPOINT_URL`` for an
endpoint other than AWS (MinIO, Ceph, R2, moto). Needs boto3: ``pip install 'wavetex[s3]'``.

Several servers, on several machines, serve one bucket, each with its own data directory
(catalog, uploads, jobs): the bucket is the only thing they share
(:class:`~wavetex.server.storage.SharedStore`). A key is the sha256 of the object's
bytes, so an object never changes once written; ``put`` of a key already there only
removes the local file (a HEAD first); a container is open for reads as an
:class:`ObjectReader` whose identity is bucket, key, ETag and size, and whose every read
is a Range GET conditional on that ETag (``If-Match``), so bytes checked once are the
bytes served later (an object replaced anyway answers 412: that read fails, the reader
says it changed, and the next request opens the object again). A dataset is committed
as claim, container, record: once its record is written every server serves it (its
catalog fetches the record and caches it as a row); deleting removes the record first
(gone for every server: a catalog checks the record before it answers from its cache),
then the claim, then the container once no claim names it. ``Catalog.sweep_orphans``
(at startup, and when an encoder process dies) removes claims without a record and
containers without a claim once older than ``WAVETEX_STORE_GRACE_S``, so a commit under
way on another server is never swept. What is left: a delete and a commit of the same
bytes on two servers within the same moment (between the delete's last claim check and
its DELETE) can lose that container; the next request for it answers 500.

Errors: a missing key is :class:`NotFound`; an object store that does not answer or
refuses (a timeout, a dropped connection, a 5xx or 403) is :class:`StoreUnavailable`
(503 + ``Retry-After``); a bad ``WAVETEX_STORE`` (no such bucket, no credentials, no
endpoint there) is one :class:`InputError` line at startup.
"""

from __future__ import annotations

import importlib
import io
import json
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO
from urllib.parse import urlsplit

from wavetex.encoder.errors import ContainerError, InputError
from wavetex.server.errors import NotFound, ServiceBusy
from wavetex.server.storage import KEY, LocalStore, Store, sha256_file

SCHEME = "s3://"
READ_CHUNK = 1 << 20  # buffering of ObjectFile (Store.open)
READ_BYTES = 4 << 20  # one Range GET where a range is streamed or checked (ObjectReader.chunk)
MULTIPART_BYTES = 64 << 20  # put: larger files go up in parts of this size
POOL_CONNECTIONS = 64  # connections kept to the endpoint (threads of the server read at once)
CONNECT_TIMEOUT_S = 5.0
READ_TIMEOUT_S = 60.0
EXTRA = "an s3:// store needs boto3: pip install 'wavetex[s3]'"
RECORDS = "datasets"  # PREFIX/datasets/ID.json: a dataset's record
CLAIMS = "claims"  # PREFIX/claims/KEY/ID: dataset ID names container KEY
DATASET_ID = re.compile(r"[0-9a-f]{32}")


class StoreUnavailable(ServiceBusy):
    """The object store did not answer, or refused (503 + ``Retry-After``): the same
    request may succeed later."""


def parse_store_url(url: str) -> tuple[str, str]:
    """``s3://bucket[/prefix]`` as (bucket, prefix without slashes at its ends);
    :class:`InputError` otherwise."""
    parts = urlsplit(url)
    if parts.scheme != "s3" or not parts.netloc or parts.query or parts.fragment:
        raise InputError(f"WAVETEX_STORE: expected s3://BUCKET[/PREFIX], not {url!r}")
    return parts.netloc, parts.path.strip("/")


def open_store(url: str | None, data_dir: Path, endpoint_url: str | None = None) -> Store:
    """The store ``url`` names: ``s3://bucket/prefix`` an :class:`S3Store` (checked: the
    bucket answers), a path a :class:`~wavetex.server.storage.LocalStore` there, None
    the local store in ``data_dir`` (the default)."""
    if not url:
        return LocalStore(data_dir)
    if not url.startswith(SCHEME):
        return LocalStore(Path(url))
    bucket, prefix = parse_store_url(url)
    store = S3Store(bucket, prefix, endpoint_url=endpoint_url)
    store.check()
    return store


def _module(name: str) -> Any:
    """The boto3/botocore module ``name`` (no stubs: typed Any); :class:`InputError`
    naming the extra when boto3 is not installed."""
    try:
        return importlib.import_module(name)
    except ImportError:
        raise InputError(EXTRA) from None


def _botocore() -> Any:
    return _module("botocore.exceptions")


def _status(exc: Exception) -> int:
    response = getattr(exc, "response", None) or {}
    return int(response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0))


def _code(exc: Exception) -> str:
    response = getattr(exc, "response", None) or {}
    return str(response.get("Error", {}).get("Code", type(exc).__name__))


class S3Store:
    """:class:`~wavetex.server.storage.Store` (and
    :class:`~wavetex.server.blobs.RangeStore`) in ``s3://bucket/prefix`` (module
    docstring). Thread-safe; pickled into the encoder processes without its client (each
    process makes its own)."""

    def __init__(self, bucket: str, prefix: str = "", *, endpoint_url: str | None = None) -> None:
        self.bucket, self.prefix = bucket, prefix.strip("/")
        self.endpoint_url = endpoint_url or None  # empty: AWS itself
        self._client: Any = None
        self._lock = threading.Lock()

    @property
    def url(self) -> str:
        return f"{SCHEME}{self.bucket}/{self.prefix}".rstrip("/")

    def __getstate__(self) -> dict[str, Any]:
        return {"bucket": self.bucket, "prefix": self.prefix, "endpoint_url": self.endpoint_url}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.bucket, self.prefix = state["bucket"], state["prefix"]
        self.endpoint_url = state["endpoint_url"]
        self._client, self._lock = None, threading.Lock()

    @property
    def client(self) -> Any:
        """The boto3 S3 client (made on first use; boto3 clients are thread-safe)."""
        with self._lock:
            if self._client is None:
                boto3 = _module("boto3")
                config = _module("botocore.config").Config(
                    max_pool_connections=POOL_CONNECTIONS,
                    connect_timeout=CONNECT_TIMEOUT_S,
                    read_timeout=READ_TIMEOUT_S,
                    retries={"mode": "standard", "max_attempts": 3},
                )
                self._client = boto3.session.Session().client(
                    "s3", endpoint_url=self.endpoint_url, config=config
                )
            return self._client

    def object_key(self, key: str) -> str:
        """The object name of container ``key`` (:class:`NotFound` for a malformed key)."""
        if not KEY.fullmatch(key):
            raise NotFound(f"no stored container {key!r}")
        name = f"containers/{key[:2]}/{key}.wct"
        return f"{self.prefix}/{name}" if self.prefix else name

    def _unavailable(self, exc: Exception, doing: str) -> StoreUnavailable:
        return StoreUnavailable(f"the object store {self.url} did not answer {doing} ({exc})")

    def check(self) -> None:
        """That the bucket answers (at startup): one :class:`InputError` line if not."""
        errors = _botocore()
        try:
            self.client.head_bucket(Bucket=self.bucket)
        except errors.ClientError as exc:
            status, code = _status(exc), _code(exc)
            why = {404: "no such bucket", 403: "access denied"}.get(status, code)
            raise InputError(f"WAVETEX_STORE {self.url}: {why} (HTTP {status})") from None
        except errors.BotoCoreError as exc:  # no credentials, no endpoint, a timeout
            raise InputError(f"WAVETEX_STORE {self.url}: {exc}") from None

    def head(self, key: str) -> dict[str, Any] | None:
        """The object's HEAD answer (``ETag``, ``ContentLength``), None when absent."""
        errors = _botocore()
        name = self.object_key(key)
        try:
            return dict(self.client.head_object(Bucket=self.bucket, Key=name))
        except errors.ClientError as exc:
            if _status(exc) == 404:
                return None
            raise self._unavailable(exc, f"HEAD {name}") from None
        except errors.BotoCoreError as exc:
            raise self._unavailable(exc, f"HEAD {name}") from None

    def put(self, source: Path, key: str | None = None) -> str:
        """Upload ``source`` as its sha256 (``key`` when the caller has it already;
        unless there already), then remove it."""
        errors = _botocore()
        transfer = _module("boto3.s3.transfer")
        key = key or sha256_file(source)
        if self.head(key) is None:
            name = self.object_key(key)
            parts = transfer.TransferConfig(
                multipart_threshold=MULTIPART_BYTES, multipart_chunksize=MULTIPART_BYTES
            )
            try:
                self.client.upload_file(str(source), self.bucket, name, Config=parts)
            except (errors.ClientError, errors.BotoCoreError) as exc:
                raise self._unavailable(exc, f"PUT {name}") from None
            except Exception as exc:  # boto3's S3UploadFailedError wraps the cause
                if type(exc).__name__ != "S3UploadFailedError":
                    raise
                raise self._unavailable(exc, f"PUT {name}") from None
        source.unlink()
        return key

    # --- the datasets' records and the containers' claims (storage.SharedStore) -------

    def _name(self, name: str) -> str:
        return f"{self.prefix}/{name}" if self.prefix else name

    def record_name(self, dataset_id: str) -> str:
        if not DATASET_ID.fullmatch(dataset_id):
            raise NotFound(f"no dataset {dataset_id!r}")
        return self._name(f"{RECORDS}/{dataset_id}.json")

    def claim_name(self, key: str, dataset_id: str) -> str:
        self.object_key(key)  # NotFound for a malformed key
        return self._name(f"{CLAIMS}/{key}/{dataset_id}")

    def _call(self, doing: str, method: str, **kwargs: Any) -> Any:
        """One request of the client, its failures as :class:`StoreUnavailable`."""
        errors = _botocore()
        try:
            return getattr(self.client, method)(Bucket=self.bucket, **kwargs)
        except (errors.ClientError, errors.BotoCoreError) as exc:
            raise self._unavailable(exc, doing) from None

    def _listed(self, under: str) -> Iterator[tuple[str, float]]:
        """Every object whose name starts with ``under`` (below the prefix): its name and
        its LastModified (seconds since the epoch)."""
        errors = _botocore()
        prefix = self._name(under)
        try:
            pages = self.client.get_paginator("list_objects_v2").paginate(
                Bucket=self.bucket, Prefix=prefix
            )
            for page in pages:
                for found in page.get("Contents", []):
                    yield str(found["Key"]), float(found["LastModified"].timestamp())
        except (errors.ClientError, errors.BotoCoreError) as exc:
            raise self._unavailable(exc, f"LIST {prefix}") from None

    def claim(self, key: str, dataset_id: str) -> None:
        name = self.claim_name(key, dataset_id)
        self._call(f"PUT {name}", "put_object", Key=name, Body=b"")

    def unclaim(self, key: str, dataset_id: str) -> None:
        name = self.claim_name(key, dataset_id)
        self._call(f"DELETE {name}", "delete_object", Key=name)

    def claimed(self, key: str) -> bool:
        under = self.claim_name(key, "")
        answer = self._call(f"LIST {under}", "list_objects_v2", Prefix=under, MaxKeys=1)
        return int(answer.get("KeyCount", 0)) > 0

    def put_record(self, dataset_id: str, record: dict[str, Any]) -> None:
        name = self.record_name(dataset_id)
        body = json.dumps(record, separators=(",", ":")).encode()
        self._call(f"PUT {name}", "put_object", Key=name, Body=body)

    def get_record(self, dataset_id: str) -> dict[str, Any] | None:
        errors = _botocore()
        name = self.record_name(dataset_id)
        try:
            answer = self.client.get_object(Bucket=self.bucket, Key=name)
            return dict(json.loads(answer["Body"].read()))
        except errors.ClientError as exc:
            if _status(exc) == 404 or _code(exc) == "NoSuchKey":
                return None
            raise self._unavailable(exc, f"GET {name}") from None
        except errors.BotoCoreError as exc:
            raise self._unavailable(exc, f"GET {name}") from None

    def has_record(self, dataset_id: str) -> bool:
        errors = _botocore()
        name = self.record_name(dataset_id)
        try:
            self.client.head_object(Bucket=self.bucket, Key=name)
            return True
        except errors.ClientError as exc:
            if _status(exc) == 404:
                return False
            raise self._unavailable(exc, f"HEAD {name}") from None
        except errors.BotoCoreError as exc:
            raise self._unavailable(exc, f"HEAD {name}") from None

    def delete_record(self, dataset_id: str) -> None:
        name = self.record_name(dataset_id)
        self._call(f"DELETE {name}", "delete_object", Key=name)

    def record_ids(self) -> set[str]:
        ids = set()
        for name, _ in self._listed(f"{RECORDS}/"):
            stem = name.rsplit("/", 1)[-1].removesuffix(".json")
            if DATASET_ID.fullmatch(stem):
                ids.add(stem)
        return ids

    def sweep(self, grace_s: float) -> int:
        """Remove what no dataset record accounts for, once older than ``grace_s``: claims
        of datasets without a record (a server that died between its claim and its
        record), then containers that no claim names (a crash inside a delete, or
        after an upload). A container is checked for claims again just before it goes, so
        a server committing the same bytes meanwhile keeps it (its claim comes first)."""
        now = time.time()
        records = self.record_ids()
        live: set[str] = set()
        removed = 0
        for name, modified in list(self._listed(f"{CLAIMS}/")):
            key, dataset_id = name.rsplit("/", 2)[-2:]
            if dataset_id in records or now - modified < grace_s:
                live.add(key)
                continue
            self._call(f"DELETE {name}", "delete_object", Key=name)
            removed += 1
        for name, modified in list(self._listed("containers/")):
            key = name.rsplit("/", 1)[-1].removesuffix(".wct")
            if not KEY.fullmatch(key) or key in live or now - modified < grace_s:
                continue
            if self.claimed(key):  # claimed since the listing: a commit under way
                continue
            self.delete(key)
            removed += 1
        return removed

    def reader(self, key: str) -> ObjectReader:
        """Container ``key`` open for range reads (its ETag and size fixed now)."""
        found = self.head(key)
        if found is None:
            raise NotFound(f"no stored container {key!r}")
        return ObjectReader(self, self.object_key(key), found["ETag"], int(found["ContentLength"]))

    def open(self, key: str) -> BinaryIO:
        """Container ``key`` as a seekable binary file whose reads are Range GETs."""
        return io.BufferedReader(ObjectFile(self.reader(key)), buffer_size=READ_CHUNK)

    def delete(self, key: str) -> None:
        errors = _botocore()
        name = self.object_key(key)
        try:
            self.client.delete_object(Bucket=self.bucket, Key=name)
        except (errors.ClientError, errors.BotoCoreError) as exc:
            raise self._unavailable(exc, f"DELETE {name}") from None

    def exists(self, key: str) -> bool:
        return KEY.fullmatch(key) is not None and self.head(key) is not None


class ObjectReader:
    """:class:`~wavetex.server.blobs.RangeReader` of one object: Range GETs with
    ``If-Match`` on the ETag seen at open (module docstring). Not ``local``: a read is a
    network request, never made on the event loop."""

    local = False
    chunk = READ_BYTES

    def __init__(self, store: S3Store, name: str, etag: str, size: int) -> None:
        self.store, self.name, self.etag, self._size = store, name, etag, size
        self.where = f"{SCHEME}{store.bucket}/{name}"
        self._changed = False

    @property
    def identity(self) -> tuple[str, str, str, str, int]:
        return "s3", self.store.bucket, self.name, self.etag, self._size

    @property
    def size(self) -> int:
        return self._size

    def read(self, start: int, end: int) -> bytes:
        if not 0 <= start <= end <= self._size:
            raise ContainerError(f"{self.where}: bytes {start}..{end} outside its {self._size}")
        if start == end:
            return b""
        errors = _botocore()
        store = self.store
        doing = f"GET {self.name} bytes {start}-{end - 1}"
        try:
            answer = store.client.get_object(
                Bucket=store.bucket,
                Key=self.name,
                Range=f"bytes={start}-{end - 1}",
                IfMatch=self.etag,
            )
            data = answer["Body"].read()
        except errors.ClientError as exc:
            if _status(exc) in (404, 412):
                self._changed = True
                raise ContainerError(
                    f"{self.where}: the object changed or went away under the server"
                ) from None
            raise store._unavailable(exc, doing) from None
        except errors.BotoCoreError as exc:
            raise store._unavailable(exc, doing) from None
        if len(data) != end - start:
            self._changed = True
            raise ContainerError(f"{self.where}: {len(data)} bytes where {end - start} were asked")
        return bytes(data)

    def changed(self) -> bool:
        return self._changed

    def close(self) -> None:
        """Nothing to close (the store's client is shared)."""


class ObjectFile(io.RawIOBase):
    """An :class:`ObjectReader` as a seekable, read-only raw file (``Store.open``)."""

    def __init__(self, reader: ObjectReader) -> None:
        super().__init__()
        self.reader, self.position = reader, 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self.position, io.SEEK_END: self.reader.size}[whence]
        self.position = max(base + offset, 0)
        return self.position

    def tell(self) -> int:
        return self.position

    def readinto(self, buffer: Any) -> int:
        view = memoryview(buffer).cast("B")
        end = min(self.position + len(view), self.reader.size)
        if end <= self.position:
            return 0
        data = self.reader.read(self.position, end)
        view[: len(data)] = data
        self.position = end
        return len(data)
