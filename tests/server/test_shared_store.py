"""Several servers on one S3 store (issue 14; DESIGN "Past one machine": blobs immutable
and content-addressed, stateless servers on several machines).

Each server has its own data directory (catalog, uploads, jobs); the bucket is all they
share: a dataset one server encodes is served by the other, a dataset deleted on one is
gone for both, starting a server neither clears nor interrupts another's work, the
catalog's write lock is never held across a transfer to the bucket, and objects that no
dataset record accounts for are swept once older than the grace period.

Real things: moto's S3 server as a child process on 127.0.0.1 (tests/server/
test_s3_store.py's fixture) and real ``wavetex serve`` processes.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.server.conftest import Server, encode_file, follow_job, png_bytes, start_server, upload
from tests.server.test_s3_store import (
    BUCKET,
    CREDENTIALS,
    PREFIX,
    object_name,
    object_store,
    s3,
    s3_settings,
)
from wavetex.encoder.errors import InputError

pytest.importorskip("boto3")  # the s3 extra; CI installs it (and moto[server])


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """This module's object store (moto's server, its bucket made), with the AWS_*
    credentials set for the servers to inherit."""
    with pytest.MonkeyPatch.context() as env:
        for name, value in CREDENTIALS.items():
            env.setenv(name, value)
        with object_store(tmp_path_factory.mktemp("moto") / "moto.log") as url:
            yield url


def _names(url: str, under: str) -> set[str]:
    """Every object name in the bucket under ``PREFIX/under``."""
    pages = (
        s3(url).get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=f"{PREFIX}/{under}")
    )
    return {o["Key"] for page in pages for o in page.get("Contents", [])}


@pytest.fixture(scope="module")
def pair(
    tmp_path_factory: pytest.TempPathFactory,
    endpoint: str,
) -> Iterator[tuple[Server, Server]]:
    """Two servers, each with its own data directory, on one bucket."""
    root = tmp_path_factory.mktemp("pair")
    first = start_server(root / "a", **s3_settings(endpoint))
    second = start_server(root / "b", **s3_settings(endpoint))
    yield first, second
    first.stop()
    second.stop()


def _image(tmp: Path, seed: int, shape: tuple[int, int] = (30, 44)) -> bytes:
    pixels = (np.random.default_rng(seed).random((*shape, 3)) * 255).astype(np.uint8)
    return png_bytes(tmp, pixels)


def test_a_second_server_serves_what_the_first_encoded(
    pair: tuple[Server, Server], tmp_path: Path
) -> None:
    a, b = pair
    with a.client() as ca, b.client() as cb:
        made = encode_file(ca, _image(tmp_path, 1), "one.png")
        info = ca.get(f"/v1/datasets/{made}").json()
        there = cb.get(f"/v1/datasets/{made}")
        assert there.status_code == 200, there.text
        assert there.json()["manifest"] == info["manifest"]
        assert there.json()["sha256"] == info["sha256"]
        assert made in {d["id"] for d in cb.get("/v1/datasets").json()["items"]}
        for name, url in info["links"]["blobs"].items():
            for headers in ({}, {"Range": "bytes=2-50"}):
                x, y = ca.get(url, headers=headers), cb.get(url, headers=headers)
                assert (x.status_code, x.content) == (y.status_code, y.content), name
                assert x.headers["etag"] == y.headers["etag"]
        other = encode_file(cb, _image(tmp_path, 2), "two.png")  # and the other way round
        assert {made, other} <= {d["id"] for d in ca.get("/v1/datasets").json()["items"]}
        assert ca.get(f"/v1/datasets/{other}").status_code == 200
    assert not list((a.data / "containers").rglob("*.wct"))  # nothing local
    assert not list((b.data / "containers").rglob("*.wct"))


def test_a_dataset_deleted_on_one_server_is_gone_for_both(
    pair: tuple[Server, Server],
    endpoint: str,
    tmp_path: Path,
) -> None:
    """Deleted on the first server after the second has served (and cached) it: the
    second answers 404 and lists it no more; its record, claim and object are gone. A
    dataset of the same bytes on the other server keeps the object."""
    from tests.server.test_s3_store import encoded_file

    a, b = pair
    body = encoded_file(tmp_path, 8).read_bytes()  # a container: stored as it is
    with a.client() as ca, b.client() as cb:
        gone = encode_file(ca, body, "gone.wct")
        kept = encode_file(cb, body, "same.wct")  # the same content: one object, two claims
        sha = ca.get(f"/v1/datasets/{gone}").json()["sha256"]
        assert cb.get(f"/v1/datasets/{gone}").status_code == 200  # B has seen it
        assert cb.get(f"/v1/datasets/{kept}").json()["sha256"] == sha
        assert ca.delete(f"/v1/datasets/{gone}").status_code == 204
        assert cb.get(f"/v1/datasets/{gone}").status_code == 404
        assert ca.get(f"/v1/datasets/{gone}").status_code == 404
        assert gone not in {d["id"] for d in cb.get("/v1/datasets").json()["items"]}
        assert object_name(sha) in _names(endpoint, "containers/")  # still claimed by B's
        assert f"{PREFIX}/datasets/{gone}.json" not in _names(endpoint, "datasets/")
        blob = cb.get(f"/v1/datasets/{kept}").json()["links"]["blobs"]["base"]
        assert ca.get(blob).status_code == 200
        assert cb.delete(f"/v1/datasets/{kept}").status_code == 204
        assert object_name(sha) not in _names(endpoint, "containers/")  # no claim left
        assert not any(sha in n for n in _names(endpoint, "claims/"))
        assert ca.get(f"/v1/datasets/{kept}").status_code == 404


def _wait_running(data: Path, job_id: str) -> int:
    """The encoder process id of ``job_id`` once it runs (read from its catalog)."""
    deadline = time.monotonic() + 30
    with contextlib.closing(sqlite3.connect(data / "catalog.sqlite3")) as db:
        while time.monotonic() < deadline:
            row = db.execute("SELECT state, pid FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row and row[0] == "running":
                return int(row[1])
            assert row is None or row[0] == "queued", row
            time.sleep(0.02)
    raise AssertionError("the job never ran")


def _stop_outside_a_write(pid: int, catalog: Path) -> None:
    """SIGSTOP the encoder ``pid`` at a moment it holds no write lock of ``catalog`` (it
    writes its progress; stopped inside such a write it would hold every other writer),
    trying again at most 100 times."""
    for _ in range(100):
        os.kill(pid, signal.SIGSTOP)
        with contextlib.closing(sqlite3.connect(catalog, timeout=0)) as db:
            try:
                db.execute("BEGIN IMMEDIATE")
                db.execute("ROLLBACK")
                return
            except sqlite3.OperationalError:  # locked: by the stopped encoder
                pass
        os.kill(pid, signal.SIGCONT)
    raise AssertionError("the encoder held the catalog's write lock every time")


def test_starting_a_server_neither_clears_nor_interrupts_another(
    endpoint: str,
    tmp_path: Path,
) -> None:
    """While the first server's job runs (its encoder stopped, so it is mid-job for sure),
    a server started on the same data directory is refused in one line, and one started
    on its own data directory and the same bucket (its startup sweeps the bucket) leaves
    the job alone: the job ends done and its dataset is served by both."""
    first = start_server(tmp_path / "a", **s3_settings(endpoint))
    pid = 0
    try:
        with first.client() as c:
            job = upload(c, _image(tmp_path, 4), "slow.png")["id"]
            pid = _wait_running(first.data, job)
            _stop_outside_a_write(pid, first.data / "catalog.sqlite3")
            with pytest.raises(InputError, match="exited") as refused:
                start_server(first.data, **s3_settings(endpoint))
            assert "another wavetex serve uses this data directory" in str(refused.value)
            assert "Traceback" not in str(refused.value)
            assert list((first.data / "uploads").iterdir())  # the upload is still there
            with start_server(tmp_path / "b", **s3_settings(endpoint)) as second:
                os.kill(pid, signal.SIGCONT)
                final, _ = follow_job(c, job)
                assert final["state"] == "done", final
                with second.client() as c2:  # type: ignore[attr-defined]
                    assert c2.get(f"/v1/datasets/{final['dataset_id']}").status_code == 200
    finally:
        if pid:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        first.stop()


def test_orphans_are_swept_once_older_than_the_grace_period(
    endpoint: str,
    tmp_path: Path,
) -> None:
    """A container no dataset claims and a claim without a record (what a crash leaves):
    a server's startup sweep keeps them while younger than WAVETEX_STORE_GRACE_S (a
    commit may be under way) and removes them beyond; a dataset's objects stay."""
    client = s3(endpoint)
    orphan = hashlib.sha256(b"orphan").hexdigest()
    client.put_object(Bucket=BUCKET, Key=object_name(orphan), Body=b"orphan")
    stale = f"{PREFIX}/claims/{'1' * 64}/{'2' * 32}"
    client.put_object(Bucket=BUCKET, Key=stale, Body=b"")
    with start_server(tmp_path / "a", **s3_settings(endpoint)) as first:
        with first.client() as c:  # type: ignore[attr-defined]
            kept = encode_file(c, _image(tmp_path, 5), "kept.png")
            sha = c.get(f"/v1/datasets/{kept}").json()["sha256"]
    assert object_name(orphan) in _names(endpoint, "containers/")  # young: kept
    assert stale in _names(endpoint, "claims/")
    with start_server(tmp_path / "b", store_grace_s="0", **s3_settings(endpoint)) as second:
        with second.client() as c:  # type: ignore[attr-defined]
            assert c.get(f"/v1/datasets/{kept}").status_code == 200
    containers = _names(endpoint, "containers/")
    assert object_name(orphan) not in containers and stale not in _names(endpoint, "claims/")
    assert object_name(sha) in containers  # claimed, with its record


def test_no_write_lock_is_held_across_a_transfer(endpoint: str, tmp_path: Path) -> None:
    """While the container goes up to the bucket, another process can take the catalog's
    write lock at once (before: the upload ran inside the commit's write transaction)."""
    from tests.server.test_s3_store import encoded_file
    from wavetex.server.catalog import Catalog
    from wavetex.server.s3store import S3Store

    seen: list[bool] = []
    catalog_path = tmp_path / "catalog.sqlite3"

    class Watched(S3Store):
        def put(self, source: Path, key: str | None = None) -> str:
            with contextlib.closing(sqlite3.connect(catalog_path, timeout=0)) as db:
                try:
                    db.execute("BEGIN IMMEDIATE")
                    db.execute("ROLLBACK")
                    seen.append(True)
                except sqlite3.OperationalError:  # database is locked
                    seen.append(False)
            return super().put(source, key)

    store = Watched(BUCKET, f"{PREFIX}-lock", endpoint_url=endpoint)
    catalog = Catalog(catalog_path)
    catalog.share(store, 3600)
    catalog.create_job("a" * 32, "x.npy", {})
    assert catalog.start_job("a" * 32, os.getpid())
    path = encoded_file(tmp_path)
    from wavetex.encoder.container import Container

    manifest = Container.open(path).manifest.to_json()
    dataset = catalog.commit_dataset("a" * 32, store, path, manifest)
    assert seen == [True]
    assert dataset is not None and catalog.job("a" * 32)["state"] == "done"
    assert store.get_record(dataset) is not None
    store.client.close()
