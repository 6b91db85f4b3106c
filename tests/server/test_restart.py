"""A killed or stopped server: on restart every dataset stays, the job it ran has failed."""

from __future__ import annotations

import contextlib
import os
import signal
import sqlite3
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.server.conftest import encode_file, npy_bytes, start_server, upload

EXIT_TIMEOUT = 10.0


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _wait_running(data: Path, job_id: str) -> int:
    """The encoder process id of ``job_id`` once it runs (read from the catalog)."""
    deadline = time.monotonic() + 30
    with sqlite3.connect(data / "catalog.sqlite3") as db:
        while time.monotonic() < deadline:
            row = db.execute("SELECT state, pid FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row and row[0] == "running":
                return int(row[1])
            assert row is None or row[0] == "queued", row
            time.sleep(0.02)
    raise AssertionError("the job never ran")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["kill", "term"])
def test_restart_keeps_datasets_and_fails_the_interrupted_job(tmp_path: Path, sig: int):
    data = tmp_path / "data"
    first = start_server(data, max_upload_bytes="50000000")
    try:
        helpers = _children(first.process.pid)  # the fork server and resource tracker
        with first.client() as c:
            kept = encode_file(c, npy_bytes(np.eye(16, dtype=np.float32)), "kept.npy")
            big = np.random.default_rng(3).random((3000, 3000), np.float32)  # seconds to encode
            job = upload(c, npy_bytes(big), "big.npy")
        worker = _wait_running(data, job["id"])
    finally:
        first.stop(sig)
    deadline = time.monotonic() + EXIT_TIMEOUT  # the encoder and fork server follow it
    while any(map(_alive, [worker, *helpers])) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(map(_alive, [worker, *helpers])), "processes outlived a killed server"

    second = start_server(data)
    try:
        with second.client() as c:
            state = c.get(f"/v1/jobs/{job['id']}").json()
            assert state["state"] == "failed" and state["error"].startswith("interrupted")
            assert state["dataset_id"] is None
            page = c.get("/v1/datasets").json()
            assert [item["id"] for item in page["items"]] == [kept]
            assert c.get(f"/v1/datasets/{kept}/blobs/base").status_code == 200
    finally:
        second.stop()
    assert not list((data / "tmp").iterdir()) and not list((data / "uploads").iterdir())
    assert os.path.exists(data / "catalog.sqlite3")


def test_a_killed_encoder_fails_its_job_and_leaves_nothing(tmp_path: Path):
    """The encoder process dies (out of memory, killed) while the server lives on."""
    data = tmp_path / "data"
    server = start_server(data, max_upload_bytes="50000000")
    try:
        with server.client() as c:
            big = np.random.default_rng(4).random((3000, 3000), np.float32)
            job = upload(c, npy_bytes(big), "big.npy")
            os.kill(_wait_running(data, job["id"]), signal.SIGKILL)
            deadline = time.monotonic() + EXIT_TIMEOUT
            while c.get(f"/v1/jobs/{job['id']}").json()["state"] != "failed":
                assert time.monotonic() < deadline, "the job did not fail"
                time.sleep(0.05)
            state = c.get(f"/v1/jobs/{job['id']}").json()
            assert state["error"] == "the encoder process died (killed by signal 9)"
            assert state["dataset_id"] is None and c.get("/v1/datasets").json()["total"] == 0
            after = encode_file(c, npy_bytes(np.eye(8, dtype=np.float32)), "after.npy")
            assert c.get(f"/v1/datasets/{after}").status_code == 200  # still serving
    finally:
        server.stop()
    assert not list((data / "tmp").iterdir()) and not list((data / "uploads").iterdir())
    assert len(list((data / "containers").rglob("*.wct"))) == 1


def test_uploads_beyond_the_job_limit_are_503_and_lose_nothing(tmp_path: Path):
    data = tmp_path / "data"
    server = start_server(
        data, max_upload_bytes="50000000", max_concurrent_jobs="1", max_queued_jobs="1"
    )
    try:
        with server.client() as c:
            big = np.random.default_rng(5).random((2000, 2000), np.float32)
            job = upload(c, npy_bytes(big), "big.npy")
            r = c.post("/v1/datasets", params={"filename": "x.npy"}, content=npy_bytes(big))
            assert r.status_code == 503, r.text  # busy: the same request may succeed later
            assert r.json()["error"]["type"] == "ServiceBusy"
            assert "WAVETEX_MAX_QUEUED_JOBS" in r.json()["error"]["message"]
            assert r.headers["retry-after"] == "5"
            deadline = time.monotonic() + 60
            while c.get(f"/v1/jobs/{job['id']}").json()["state"] not in ("done", "failed"):
                assert time.monotonic() < deadline
                time.sleep(0.1)
            assert c.get(f"/v1/jobs/{job['id']}").json()["state"] == "done"
            assert encode_file(c, npy_bytes(np.eye(8, dtype=np.float32)), "after.npy")
    finally:
        server.stop()
    assert not list((data / "uploads").iterdir())


def test_running_jobs_hold_no_thread_that_requests_need(tmp_path: Path):
    """More jobs run than the request threads (WAVETEX_THREADS=2, 4 encoders held stopped):
    an upload and a job's event stream still answer (audit D5)."""
    data, n = tmp_path / "data", 4
    server = start_server(
        data, max_upload_bytes="50000000", max_concurrent_jobs=str(n), threads="2"
    )
    stopped: list[int] = []
    try:
        with server.client() as c:
            big = npy_bytes(np.random.default_rng(7).random((1500, 1500), np.float32))
            c.timeout = httpx.Timeout(20.0)  # a starved server would hang the 3rd upload
            jobs = []
            for i in range(n):  # each held as soon as it runs
                jobs.append(upload(c, big, f"big{i}.npy")["id"])
                pid = _wait_running(data, jobs[-1])
                os.kill(pid, signal.SIGSTOP)
                stopped.append(pid)
            t0 = time.monotonic()
            r = c.post("/v1/datasets", params={"filename": "x.npy"}, content=b"x" * 100)
            assert r.status_code == 202, r.text
            with c.stream("GET", f"/v1/jobs/{jobs[0]}/events") as events:
                assert events.status_code == 200
                assert next(events.iter_lines()).startswith(("event:", ":"))
            assert time.monotonic() - t0 < 10
    finally:
        for pid in stopped:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
                os.kill(pid, signal.SIGCONT)
        server.stop()


def test_encoder_processes_run_under_the_memory_limit(tmp_path: Path):
    """WAVETEX_JOB_MEMORY_BYTES becomes each encoder's RLIMIT_AS (audit D4)."""
    data, memory = tmp_path / "data", 1 << 30
    server = start_server(data, max_upload_bytes="50000000", job_memory_bytes=str(memory))
    pid = 0
    try:
        with server.client() as c:
            big = npy_bytes(np.random.default_rng(7).random((1500, 1500), np.float32))
            pid = _wait_running(data, upload(c, big, "big.npy")["id"])
            os.kill(pid, signal.SIGSTOP)
            limits = Path(f"/proc/{pid}/limits").read_text().splitlines()
            line = next(x for x in limits if x.startswith("Max address space"))
            assert line.split()[3:5] == [str(memory), str(memory)], line
    finally:
        if pid:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
                os.kill(pid, signal.SIGCONT)
        server.stop()


def test_sweep_removes_only_containers_no_dataset_names(tmp_path: Path):
    from wavetex.server.catalog import Catalog
    from wavetex.server.storage import LocalStore

    catalog, store = Catalog(tmp_path / "catalog.sqlite3"), LocalStore(tmp_path)
    keys = []
    for i in range(3):
        job = f"{i:032x}"
        catalog.create_job(job, "a.npy", {})
        assert catalog.start_job(job, os.getpid())
        (tmp_path / "c.wct").write_bytes(b"container %d" % (i % 2))  # 0 and 2: one content
        catalog.commit_dataset(job, store, tmp_path / "c.wct", {"name": str(i)})
    rows, _ = catalog.datasets(10, 0)
    keys = [r["key"] for r in rows]
    assert keys[0] == keys[2] != keys[1] and sorted(store.keys()) == sorted(set(keys))
    orphan = tmp_path / "o.wct"
    orphan.write_bytes(b"stored, never committed")
    lost = store.put(orphan)
    assert catalog.sweep_orphans(store) == 1 and not store.exists(lost)
    assert catalog.sweep_orphans(store) == 0 and all(store.exists(k) for k in keys)
    catalog.delete_dataset(rows[0]["id"], store)  # its content is another dataset's too
    assert store.exists(keys[0])
    catalog.delete_dataset(rows[2]["id"], store)
    assert not store.exists(keys[0]) and store.exists(keys[1])

    class Unlisted:  # a store that cannot list its keys is left alone
        def delete(self, key: str) -> None:
            raise AssertionError("deleted from a store it could not list")

    assert catalog.sweep_orphans(Unlisted()) == 0  # type: ignore[arg-type]
