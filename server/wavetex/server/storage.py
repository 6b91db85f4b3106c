"""Where container files live: a small interface and its local-directory implementation.

Containers are immutable and content-addressed: a file's key is the sha256 of its bytes
(64 lowercase hex digits), so a key names one content forever. The S3-compatible store
(:mod:`wavetex.server.s3store`) keeps the same four operations, and is a
:class:`SharedStore`: several servers serve it, each with its own catalog.

Local layout under ``root``::

    containers/ab/abcdef....wct     the file whose sha256 is abcdef...
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO, Protocol, runtime_checkable

from wavetex.server.errors import NotFound

KEY = re.compile(r"[0-9a-f]{64}")
CHUNK = 1 << 20


@runtime_checkable
class ListedStore(Protocol):
    """A store that can list its keys (so that files no dataset names can be swept)."""

    def keys(self) -> Iterator[str]:
        """Every key stored."""
        ...


@runtime_checkable
class SharedStore(Protocol):
    """A store that several servers share, each with its own data directory and catalog
    (:class:`wavetex.server.s3store.S3Store`): beside the containers it keeps the
    datasets' records (the truth every server reads; a catalog's rows are its cache of
    them) and, per container, which datasets name it (its claims), so that a container
    is removed only when no server's dataset names it.

    A dataset is committed as: claim, container, record (:meth:`put_record`, the moment
    every server sees it); deleted as: record, claim, then the container once unclaimed.
    What a crash leaves between those steps (a claim or a container without a record) is
    removed by :meth:`sweep` once older than a grace period (a server may be uploading)."""

    def put(self, source: Path, key: str | None = None) -> str:
        """:meth:`Store.put`, ``key`` the sha256 of ``source`` when known already."""
        ...

    def delete(self, key: str) -> None: ...

    def claim(self, key: str, dataset_id: str) -> None:
        """Record that ``dataset_id`` names container ``key`` (before it is stored)."""
        ...

    def unclaim(self, key: str, dataset_id: str) -> None: ...

    def claimed(self, key: str) -> bool:
        """Whether any dataset claims ``key``."""
        ...

    def put_record(self, dataset_id: str, record: dict[str, Any]) -> None: ...

    def get_record(self, dataset_id: str) -> dict[str, Any] | None:
        """The record of ``dataset_id``, None when there is none (deleted)."""
        ...

    def has_record(self, dataset_id: str) -> bool: ...

    def delete_record(self, dataset_id: str) -> None: ...

    def record_ids(self) -> set[str]:
        """The ids of every dataset with a record."""
        ...

    def sweep(self, grace_s: float) -> int:
        """Remove claims without a record and containers without a claim, each older than
        ``grace_s`` seconds; how many objects went."""
        ...


class Store(Protocol):
    """Immutable, content-addressed container files."""

    def put(self, source: Path) -> str:
        """Move the finished file ``source`` into the store; return its key."""
        ...

    def open(self, key: str) -> BinaryIO:
        """The file of ``key`` for reading (binary, seekable); :class:`NotFound` if absent."""
        ...

    def delete(self, key: str) -> None:
        """Remove ``key``; a missing key is not an error."""
        ...

    def exists(self, key: str) -> bool: ...


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


class LocalStore:
    """:class:`Store` in a local directory (``put`` is a rename within one file system)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root) / "containers"
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        if not KEY.fullmatch(key):
            raise NotFound(f"no stored container {key!r}")
        return self.root / key[:2] / f"{key}.wct"

    def put(self, source: Path) -> str:
        key = sha256_file(source)
        target = self.path(key)
        target.parent.mkdir(exist_ok=True)
        if target.exists():  # the same bytes are already stored
            source.unlink()
        else:
            os.replace(source, target)
        return key

    def open(self, key: str) -> BinaryIO:
        try:
            return open(self.path(key), "rb")
        except FileNotFoundError:
            raise NotFound(f"no stored container {key!r}") from None

    def delete(self, key: str) -> None:
        self.path(key).unlink(missing_ok=True)

    def exists(self, key: str) -> bool:
        return self.path(key).is_file()

    def keys(self) -> Iterator[str]:
        for path in self.root.glob("??/*.wct"):
            if KEY.fullmatch(path.stem) and path.parent.name == path.stem[:2]:
                yield path.stem
