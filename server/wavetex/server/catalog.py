"""The catalog: datasets and jobs in SQLite (stdlib ``sqlite3``, WAL), shared by the server
and its encoder processes.

Every call opens its own short connection, so the catalog may be used from any thread or
process. A dataset row exists only for a container that is completely stored: the encoder
process moves the file into the store and inserts the row in one write transaction, and
only while its job is still ``running`` (a job that a restart marked ``failed`` stays so).
A crash inside that transaction, after the file is stored, leaves a file that no dataset
names, as a crash inside a delete may (the row goes first); :meth:`Catalog.sweep_orphans`
removes them (at startup, and when an encoder process dies).

Job states: ``queued`` -> ``running`` -> ``done`` | ``failed``.
"""

from __future__ import annotations

import json
import sqlite3
import time
import uuid
from collections.abc import Iterable, Iterator
from contextlib import closing, contextmanager
from pathlib import Path
from typing import Any

from wavetex.server.errors import DatasetNotFound, JobNotFound
from wavetex.server.storage import ListedStore, SharedStore, Store, sha256_file

SCHEMA = """
CREATE TABLE IF NOT EXISTS datasets (
    id TEXT PRIMARY KEY, key TEXT NOT NULL, name TEXT NOT NULL, kind TEXT NOT NULL,
    created REAL NOT NULL, file_bytes INTEGER NOT NULL, job_id TEXT, manifest TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS datasets_key ON datasets (key);
CREATE INDEX IF NOT EXISTS datasets_created ON datasets (created, id);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, state TEXT NOT NULL, progress REAL NOT NULL, stage TEXT NOT NULL,
    error TEXT, dataset_id TEXT, filename TEXT NOT NULL, params TEXT NOT NULL,
    created REAL NOT NULL, updated REAL NOT NULL, pid INTEGER
);
"""
TERMINAL = ("done", "failed")
INTERRUPTED = "interrupted: the server stopped before the job finished"
_JOB_FIELDS = "id, state, progress, stage, error, dataset_id, filename, created, updated"
_DATASET_FIELDS = "id, key, name, kind, created, file_bytes, job_id"


def _row(record: dict[str, Any]) -> dict[str, Any]:
    """A shared store's dataset record as :meth:`Catalog.dataset` answers it."""
    fields = [f.strip() for f in _DATASET_FIELDS.split(",")]
    return {**{f: record.get(f) for f in fields}, "manifest": record["manifest"]}


def new_id() -> str:
    """A new dataset or job id: 32 lowercase hex digits."""
    return uuid.uuid4().hex


class Catalog:
    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.shared: SharedStore | None = None
        self.grace_s = 0.0
        with self._connect() as db:
            db.execute("PRAGMA journal_mode=WAL")
            db.executescript(SCHEMA)

    def share(self, store: Store, grace_s: float) -> None:
        """Serve the datasets of ``store`` when it is a :class:`SharedStore` (an s3://
        bucket that other servers serve too): their records there are the truth, this
        catalog's rows a cache of them (module docstring); ``grace_s``: the age below
        which :meth:`sweep_orphans` leaves an unaccounted object alone."""
        if isinstance(store, SharedStore):
            self.shared, self.grace_s = store, grace_s

    @contextmanager
    def _connect(self) -> Iterator[sqlite3.Connection]:
        with closing(sqlite3.connect(self.path, timeout=30, isolation_level=None)) as db:
            db.row_factory = sqlite3.Row
            db.execute("PRAGMA synchronous=NORMAL")
            yield db

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction (taken at once, so concurrent writers queue, not deadlock)."""
        with self._connect() as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")

    # jobs
    def create_job(self, job_id: str, filename: str, params: dict[str, Any]) -> dict[str, Any]:
        now = time.time()
        with self._write() as db:
            db.execute(
                "INSERT INTO jobs (id, state, progress, stage, filename, params, created, updated)"
                " VALUES (?, 'queued', 0, 'queued', ?, ?, ?, ?)",
                (job_id, filename, json.dumps(params), now, now),
            )
        return self.job(job_id)

    def job(self, job_id: str) -> dict[str, Any]:
        with self._connect() as db:
            row = db.execute(f"SELECT {_JOB_FIELDS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            raise JobNotFound(f"no job {job_id!r}")
        return dict(row)

    def job_params(self, job_id: str) -> dict[str, Any]:
        with self._connect() as db:
            row = db.execute("SELECT params FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            raise JobNotFound(f"no job {job_id!r}")
        return dict(json.loads(row["params"]))

    def start_job(self, job_id: str, pid: int) -> bool:
        """queued -> running; False when the job is no longer queued."""
        with self._write() as db:
            cur = db.execute(
                "UPDATE jobs SET state = 'running', stage = 'read', pid = ?, updated = ?"
                " WHERE id = ? AND state = 'queued'",
                (pid, time.time(), job_id),
            )
        return cur.rowcount == 1

    def report_progress(self, job_id: str, fraction: float, stage: str) -> None:
        with self._write() as db:
            db.execute(
                "UPDATE jobs SET progress = ?, stage = ?, updated = ?"
                " WHERE id = ? AND state = 'running'",
                (min(max(fraction, 0.0), 1.0), stage, time.time(), job_id),
            )

    def fail_job(self, job_id: str, message: str) -> bool:
        """Mark a job that has not finished failed; False when it had."""
        with self._write() as db:
            cur = db.execute(
                "UPDATE jobs SET state = 'failed', error = ?, updated = ?"
                " WHERE id = ? AND state IN ('queued', 'running')",
                (message, time.time(), job_id),
            )
        return cur.rowcount == 1

    def interrupt_unfinished(self) -> int:
        """Mark every queued or running job failed (at startup: their server is gone)."""
        with self._write() as db:
            cur = db.execute(
                "UPDATE jobs SET state = 'failed', error = ?, updated = ?"
                " WHERE state IN ('queued', 'running')",
                (INTERRUPTED, time.time()),
            )
        return cur.rowcount

    # datasets
    def commit_dataset(
        self, job_id: str, store: Store, container: Path, manifest: dict[str, Any]
    ) -> str | None:
        """Store ``container`` and make its dataset visible, atomically with the job's
        ``done``; None (and ``container`` removed) when the job is no longer running."""
        if isinstance(store, SharedStore):
            return self._commit_shared(job_id, store, container, manifest)
        dataset_id, now = new_id(), time.time()
        size = container.stat().st_size
        with self._write() as db:
            row = db.execute("SELECT state FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None or row["state"] != "running":
                container.unlink(missing_ok=True)
                return None
            key = store.put(container)
            db.execute(
                f"INSERT INTO datasets ({_DATASET_FIELDS}, manifest)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    dataset_id,
                    key,
                    str(manifest.get("name", "")),
                    str(manifest.get("kind", "")),
                    now,
                    size,
                    job_id,
                    json.dumps(manifest, separators=(",", ":")),
                ),
            )
            db.execute(
                "UPDATE jobs SET state = 'done', progress = 1, stage = 'done', dataset_id = ?,"
                " updated = ? WHERE id = ?",
                (dataset_id, now, job_id),
            )
        return dataset_id

    def _commit_shared(
        self, job_id: str, store: SharedStore, container: Path, manifest: dict[str, Any]
    ) -> str | None:
        """:meth:`commit_dataset` on a shared store: claim, container, record (each a
        network transfer, under no lock of the catalog), then the job's ``done`` and the
        cached row in one short write transaction. A job no longer running by then (the
        server stopped it meanwhile) takes its record and claim back."""
        if self.job(job_id)["state"] != "running":
            container.unlink(missing_ok=True)
            return None
        dataset_id, now = new_id(), time.time()
        size = container.stat().st_size
        key = sha256_file(container)
        row = {
            "id": dataset_id,
            "key": key,
            "name": str(manifest.get("name", "")),
            "kind": str(manifest.get("kind", "")),
            "created": now,
            "file_bytes": size,
            "job_id": job_id,
        }
        store.claim(key, dataset_id)
        try:
            store.put(container, key)
            store.put_record(dataset_id, {**row, "manifest": manifest})
        except BaseException:
            self._forget_shared(store, dataset_id, key)
            raise
        with self._write() as db:
            state = db.execute("SELECT state FROM jobs WHERE id = ?", (job_id,)).fetchone()
            running = state is not None and state["state"] == "running"
            if running:
                self._cache(db, {**row, "manifest": manifest})
                db.execute(
                    "UPDATE jobs SET state = 'done', progress = 1, stage = 'done',"
                    " dataset_id = ?, updated = ? WHERE id = ?",
                    (dataset_id, now, job_id),
                )
        if not running:
            self._forget_shared(store, dataset_id, key)
            return None
        return dataset_id

    @staticmethod
    def _forget_shared(store: SharedStore, dataset_id: str, key: str) -> None:
        """Take a dataset out of a shared store: its record, its claim, and the container
        once no dataset claims it."""
        store.delete_record(dataset_id)
        store.unclaim(key, dataset_id)
        if not store.claimed(key):
            store.delete(key)

    @staticmethod
    def _cache(db: sqlite3.Connection, record: dict[str, Any]) -> None:
        """Insert a shared store's dataset record as a row (a cache of it)."""
        db.execute(
            f"INSERT OR REPLACE INTO datasets ({_DATASET_FIELDS}, manifest)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (
                record["id"],
                record["key"],
                str(record.get("name", "")),
                str(record.get("kind", "")),
                float(record["created"]),
                int(record["file_bytes"]),
                record.get("job_id"),
                json.dumps(record["manifest"], separators=(",", ":")),
            ),
        )

    def _uncache(self, dataset_ids: Iterable[str]) -> None:
        with self._write() as db:
            db.executemany("DELETE FROM datasets WHERE id = ?", [(i,) for i in dataset_ids])

    def _sync(self, store: SharedStore) -> None:
        """Make the cached rows the shared store's records: fetch the records this server
        has not seen (another server's datasets), drop the rows whose record is gone (a
        dataset deleted on another server). Network reads first, then one short write."""
        there = store.record_ids()
        with self._connect() as db:
            here = {r["id"] for r in db.execute("SELECT id FROM datasets").fetchall()}
        fetched = [store.get_record(i) for i in sorted(there - here)]
        with self._write() as db:
            db.executemany("DELETE FROM datasets WHERE id = ?", [(i,) for i in here - there])
            for record in fetched:
                if record is not None:
                    self._cache(db, record)

    def dataset(self, dataset_id: str) -> dict[str, Any]:
        """The dataset row with its manifest (``manifest``: the JSON form). On a shared
        store the record decides: a dataset another server made is fetched (and cached),
        one deleted on another server is not found (its row dropped)."""
        with self._connect() as db:
            row = db.execute(
                f"SELECT {_DATASET_FIELDS}, manifest FROM datasets WHERE id = ?", (dataset_id,)
            ).fetchone()
        shared = self.shared
        if shared is not None and row is not None and not shared.has_record(dataset_id):
            self._uncache([dataset_id])
            row = None
        elif shared is not None and row is None:
            record = shared.get_record(dataset_id)
            if record is not None:
                with self._write() as db:
                    self._cache(db, record)
                return _row(record)
        if row is None:
            raise DatasetNotFound(f"no dataset {dataset_id!r}")
        out = dict(row)
        out["manifest"] = json.loads(out["manifest"])
        return out

    def datasets(self, limit: int, offset: int) -> tuple[list[dict[str, Any]], int]:
        """One page of datasets, oldest first, and the total count; each row with its
        manifest's ``summary`` (shape, channels, source dtype, levels, stats). On a shared
        store, of every server's datasets (the records, listed first)."""
        if self.shared is not None:
            self._sync(self.shared)
        with self._connect() as db:
            rows = db.execute(
                f"SELECT {_DATASET_FIELDS}, manifest FROM datasets"
                " ORDER BY created, id LIMIT ? OFFSET ?",
                (limit, offset),
            ).fetchall()
            total = db.execute("SELECT COUNT(*) FROM datasets").fetchone()[0]
        out = []
        for r in rows:
            row = dict(r)
            m = json.loads(row.pop("manifest"))
            keys = ("shape", "channels", "source_dtype", "levels", "stats")
            row["summary"] = {k: m.get(k) for k in keys}
            out.append(row)
        return out, int(total)

    def delete_dataset(self, dataset_id: str, store: Store) -> None:
        """Remove the dataset, then its file when no other dataset has the same content.
        The row goes first (committed): a crash before the file goes leaves a file that no
        dataset names (:meth:`sweep_orphans` removes it), never a dataset without its file.
        The file goes in a write transaction of its own that checks no dataset names it,
        so a dataset of the same content committed meanwhile keeps it."""
        if isinstance(store, SharedStore):  # for every server: the record goes first
            key = self.dataset(dataset_id)["key"]  # DatasetNotFound
            store.delete_record(dataset_id)
            self._uncache([dataset_id])
            store.unclaim(key, dataset_id)
            if not store.claimed(key):
                store.delete(key)
            return
        with self._write() as db:
            row = db.execute("SELECT key FROM datasets WHERE id = ?", (dataset_id,)).fetchone()
            if row is None:
                raise DatasetNotFound(f"no dataset {dataset_id!r}")
            db.execute("DELETE FROM datasets WHERE id = ?", (dataset_id,))
        self._drop_unnamed(store, [row["key"]])

    def _drop_unnamed(self, store: Store, keys: Iterable[str]) -> int:
        """Delete from ``store`` each of ``keys`` that no dataset names; how many. Holds
        the write lock, so no :meth:`commit_dataset` (which stores its file inside its
        transaction) runs between the check and the delete."""
        dropped = 0
        with self._write() as db:
            for key in keys:
                if db.execute("SELECT 1 FROM datasets WHERE key = ?", (key,)).fetchone() is None:
                    store.delete(key)
                    dropped += 1
        return dropped

    def sweep_orphans(self, store: Store) -> int:
        """Delete every stored container that no dataset names (what a crash between
        :meth:`commit_dataset`'s store and its commit, or inside :meth:`delete_dataset`,
        leaves); how many. A store that cannot list its keys is left as it is. A shared
        store (:class:`SharedStore`) is swept of claims and containers that no record
        accounts for and that are older than :attr:`grace_s` (younger ones may be another
        server's commit under way), and the cached rows follow its records."""
        if isinstance(store, SharedStore):
            swept = store.sweep(self.grace_s)
            self._sync(store)
            return swept
        if not isinstance(store, ListedStore):
            return 0
        return self._drop_unnamed(store, list(store.keys()))
