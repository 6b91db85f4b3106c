"""The fault suite: a real ``wavetex serve`` killed, its encoder killed, its files damaged,
its disk full, and what must hold after each: nothing acknowledged is lost (every 202 has a
job that ends done or failed with a reason), nothing is left half written (no file in
``uploads``/``tmp``, no container without its dataset nor a dataset without its file),
nothing is served that fails its sha256, and the process lives where it should.

(tests/server/test_restart.py covers a kill during one encode and the killed encoder of a
lone job; tests/server/test_read_faults.py the read path on one damaged file. These add the
concurrent and mixed cases.)
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import sqlite3
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.server.conftest import (
    Server,
    encode_file,
    follow_job,
    npy_bytes,
    start_server,
    upload,
)
from tests.server.test_read_faults import is_json_error, new_dataset, stored

pytestmark = pytest.mark.faults

WAIT = 30.0  # seconds: the most any awaited state may take on a loaded host
POLL = 0.02


def wait_for(what: str, ready: Any, timeout: float = WAIT) -> Any:
    """Poll ``ready()`` until it returns a true value (bounded by ``timeout``)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = ready()
        if value:
            return value
        time.sleep(POLL)
    raise AssertionError(f"timed out waiting for {what}")


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (children, their children, ...), from /proc."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            parents[int(stat.parent.name)] = int(fields[1])
    out: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - out
        out |= frontier
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def verify_served(client: httpx.Client, dataset_id: str) -> None:
    """Every blob of the dataset is served whole with the sha256 its manifest states."""
    info = client.get(f"/v1/datasets/{dataset_id}")
    assert info.status_code == 200, info.text
    blobs = info.json()["manifest"]["blobs"]
    assert blobs
    for name, spec in blobs.items():
        r = client.get(f"/v1/datasets/{dataset_id}/blobs/{name}")
        assert r.status_code == 200, (name, r.status_code, r.text[:200])
        assert hashlib.sha256(r.content).hexdigest() == spec["sha256"], name


def assert_no_orphans(data: Path) -> None:
    """Nothing half written: no upload or temporary file, and the stored containers are
    exactly the files of the catalog's datasets."""
    assert not list((data / "uploads").rglob("*")), list((data / "uploads").rglob("*"))
    assert not list((data / "tmp").rglob("*")), list((data / "tmp").rglob("*"))
    with sqlite3.connect(data / "catalog.sqlite3") as db:
        keys = {row[0] for row in db.execute("SELECT key FROM datasets")}
    files = {p.stem for p in (data / "containers").rglob("*.wct")}
    assert files == keys, (files - keys, keys - files)


def rng_array(seed: int, shape: tuple[int, ...]) -> np.ndarray:
    return np.random.default_rng(seed).random(shape, np.float32)


class HeldBody:
    """An upload body that sends ``head`` then waits (bounded) until released: an upload
    in flight, part of its bytes on the server's disk."""

    def __init__(self, head: bytes, tail: bytes) -> None:
        self.head, self.tail = head, tail
        self.released = threading.Event()

    def __iter__(self) -> Iterator[bytes]:
        yield self.head
        self.released.wait(WAIT)
        yield self.tail


def post_in_thread(url: str, body: HeldBody, out: list[Any]) -> threading.Thread:
    def run() -> None:
        try:
            with httpx.Client(timeout=WAIT) as c:
                out.append(
                    c.post(f"{url}/v1/datasets", params={"filename": "held.npy"}, content=body)
                )
        except httpx.HTTPError as exc:
            out.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def upload_bytes_on_disk(data: Path) -> int:
    return sum(p.stat().st_size for p in (data / "uploads").rglob("*") if p.is_file())


def test_kill_9_during_uploads_and_an_encode_loses_nothing_acknowledged(tmp_path: Path):
    data = tmp_path / "data"
    first = start_server(data, max_upload_bytes="60000000", max_concurrent_jobs="1")
    assert first.process is not None
    try:
        with first.client() as c:
            kept = [
                encode_file(c, npy_bytes(rng_array(1, (40, 56))), "kept1.npy"),
                encode_file(c, npy_bytes(rng_array(2, (24, 24, 24))), "kept2.npy"),
            ]
            running = upload(c, npy_bytes(rng_array(3, (3000, 3000))), "big.npy")  # seconds
            queued = [
                upload(c, npy_bytes(rng_array(4 + i, (32, 32))), f"q{i}.npy") for i in range(3)
            ]
            acknowledged = [running["id"], *(job["id"] for job in queued)]
            wait_for(
                "the big job to run",
                lambda: c.get(f"/v1/jobs/{running['id']}").json()["state"] == "running",
            )
            body = npy_bytes(rng_array(9, (512, 512)))
            held = HeldBody(body[: 1 << 16], body[1 << 16 :])
            answers: list[Any] = []
            thread = post_in_thread(first.url, held, answers)
            wait_for(
                "the held upload's first bytes on disk",
                lambda: upload_bytes_on_disk(data) >= 1 << 16,
            )
        helpers = descendants(first.process.pid)  # the fork server, the encoder, the tracker
        assert helpers
        first.process.send_signal(signal.SIGKILL)
        first.process.wait(WAIT)
        held.released.set()
        thread.join(WAIT)
        assert answers and not isinstance(answers[0], httpx.Response), answers  # never a 202
        wait_for("the server's processes to follow it", lambda: not any(map(alive, helpers)))
    finally:
        first.stop(signal.SIGKILL)

    second = start_server(data)
    try:
        with second.client() as c:
            jobs = [c.get(f"/v1/jobs/{job_id}").json() for job_id in acknowledged]
            for job in jobs:  # every acknowledged upload: done, or failed with a reason
                assert job["state"] in ("done", "failed"), job
                assert job["state"] == "done" or (job["error"] and job["dataset_id"] is None), job
            made = [job["dataset_id"] for job in jobs if job["state"] == "done"]
            listed = [item["id"] for item in c.get("/v1/datasets").json()["items"]]
            assert sorted(listed) == sorted(kept + made)
            for dataset_id in listed:
                verify_served(c, dataset_id)
            verify_served(c, encode_file(c, npy_bytes(rng_array(10, (16, 16))), "after.npy"))
    finally:
        second.stop()
    assert_no_orphans(data)


def test_kill_9_of_an_encoder_fails_its_job_only_and_the_server_serves(tmp_path: Path):
    data = tmp_path / "data"
    server = start_server(data, max_upload_bytes="60000000", max_concurrent_jobs="2")
    assert server.process is not None
    try:
        with server.client() as c:
            kept = encode_file(c, npy_bytes(rng_array(20, (40, 40))), "kept.npy")
            before = descendants(server.process.pid)
            doomed = upload(c, npy_bytes(rng_array(21, (3000, 3000))), "doomed.npy")
            wait_for(
                "the job to run",
                lambda: c.get(f"/v1/jobs/{doomed['id']}").json()["state"] == "running",
            )
            encoder = wait_for(
                "a new encoder process", lambda: descendants(server.process.pid) - before
            )
            assert len(encoder) == 1, encoder
            other = upload(c, npy_bytes(rng_array(22, (48, 48))), "other.npy")  # runs beside it
            os.kill(encoder.pop(), signal.SIGKILL)
            last, events = follow_job(c, doomed["id"])
            assert last["event"] == "failed" and last["dataset_id"] is None, last
            assert last["error"] == "the encoder process died (killed by signal 9)", last
            finished, _ = follow_job(c, other["id"])
            assert finished["state"] == "done", finished
            assert server.process.poll() is None
            for dataset_id in (kept, finished["dataset_id"]):
                verify_served(c, dataset_id)
            assert c.get("/v1/datasets").json()["total"] == 2
    finally:
        server.stop()
    assert_no_orphans(data)


def test_damaged_files_fail_their_dataset_only(tmp_path: Path):
    """A container truncated and another's blob corrupted, both while served: 5xx JSON for
    those two, every byte of a third still served verified, the process alive."""
    data = tmp_path / "data"
    server = start_server(data, max_upload_bytes="4000000")
    assert server.process is not None
    try:
        with server.client() as c:
            truncated, corrupted, intact = (new_dataset(c, tmp_path, 30 + i) for i in range(3))
            for dataset_id in (truncated, corrupted, intact):
                verify_served(c, dataset_id)  # open and verified in the server now
            path = stored(server, c, truncated)
            os.truncate(path, path.stat().st_size // 2)
            info = c.get(f"/v1/datasets/{corrupted}").json()
            name = max(
                info["manifest"]["blobs"], key=lambda n: info["manifest"]["blobs"][n]["nbytes"]
            )
            spec = info["manifest"]["blobs"][name]
            with open(stored(server, c, corrupted), "r+b") as f:
                f.seek(spec["offset"] + spec["nbytes"] // 2)
                chunk = f.read(16)
                f.seek(spec["offset"] + spec["nbytes"] // 2)
                f.write(bytes(b ^ 0xFF for b in chunk))
            for url in (
                f"/v1/datasets/{truncated}/blobs/{name}",
                f"/v1/datasets/{truncated}/plan?level=1",
                f"/v1/datasets/{corrupted}/blobs/{name}",
            ):
                for headers in ({}, {"Accept-Encoding": "gzip"}):
                    r = c.get(url, headers=headers)
                    assert is_json_error(r, 500, 600), (url, r.status_code, r.text[:200])
            verify_served(c, intact)
            assert c.get(f"/v1/datasets/{intact}/plan?level=1").status_code == 200
            assert c.get("/v1/datasets").json()["total"] == 3
            assert server.process.poll() is None
    finally:
        server.stop()


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 24 MiB tmpfs (a disk that fills), mounted for the test; needs root (CI is). Where
    it cannot be mounted the test is skipped, with the reason (a failure in CI:
    tests/conftest.py)."""
    if os.geteuid() != 0:
        pytest.skip("a size-limited tmpfs needs root to mount (CI runs as root)")
    if shutil.which("mount") is None:
        pytest.skip("no mount command (util-linux)")
    disk = tmp_path / "disk"
    disk.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=24m,mode=0700", "wavetex-test", str(disk)],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        pytest.skip(f"the kernel refused a tmpfs mount: {done.stderr.strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True, check=False)


def fill(disk: Path, leave: int) -> Path:
    """Write a ballast file so that about ``leave`` bytes of ``disk`` stay free."""
    free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
    ballast = disk / "ballast"
    with open(ballast, "wb") as f:
        remaining = max(free - leave, 0)
        while remaining > 0:
            n = min(remaining, 1 << 20)
            f.write(b"\0" * n)
            remaining -= n
    return ballast


@pytest.mark.parametrize(
    "form, spare",
    [("raw", -3 << 20), ("multipart", -3 << 20), ("raw", 8 << 10)],
    ids=["raw-body", "multipart-body", "catalog"],  # catalog: the body fits, its job does not
)
def test_a_full_disk_fails_the_upload_with_a_507_and_leaves_nothing(
    small_disk: Path, form: str, spare: int
):
    """``spare``: the bytes free beyond the upload's size."""
    data = small_disk / "data"
    log = small_disk.with_name(f"serve-{form}-{spare}.log")  # off the full disk
    server = Server(data, log=log, max_upload_bytes="60000000").start(WAIT)
    assert isinstance(server, Server) and server.process is not None
    try:
        with server.client() as c:
            earlier = encode_file(c, npy_bytes(rng_array(40, (40, 40))), "earlier.npy")
            body = npy_bytes(rng_array(41, (1024, 1024)))  # 4 MiB
            ballast = fill(small_disk, len(body) + spare)
            if form == "raw":
                r = c.post("/v1/datasets", params={"filename": "full.npy"}, content=body)
            else:
                r = c.post("/v1/datasets", files={"file": ("full.npy", body)})
            assert is_json_error(r, 507, 508), (r.status_code, r.text[:300])
            assert r.json()["error"]["type"] == "InsufficientStorage"
            message = r.json()["error"]["message"]
            assert message.startswith("the server") and "nothing was stored" in message
            # the body may be half read: the connection is not reused for the next request
            assert r.headers["connection"] == "close"
            assert not list((data / "uploads").rglob("*"))  # nothing half written
            assert server.process.poll() is None
            assert c.get("/v1/health").status_code == 200
            verify_served(c, earlier)
            ballast.unlink()  # space freed: the same upload goes through
            verify_served(c, encode_file(c, body, "after.npy"))
    finally:
        server.stop()
    assert_no_orphans(data)
    logged = server.log.read_text(errors="replace")
    assert "No space left on device" in logged or "disk I/O error" in logged


def test_a_full_disk_during_an_encode_fails_the_job_with_the_reason(small_disk: Path):
    data = small_disk / "data"
    server = Server(data, log=small_disk.with_name("serve-encode.log"), max_upload_bytes="60000000")
    server.start(WAIT)
    assert server.process is not None
    try:
        with server.client() as c:
            body = npy_bytes(rng_array(42, (512, 512)))  # 1 MiB: its container does not fit
            ballast = fill(small_disk, len(body) + (300 << 10))
            last, _ = follow_job(c, upload(c, body, "full.npy", lossless="true")["id"])
            assert last["state"] == "failed" and "No space left on device" in last["error"], last
            assert last["error"].startswith("the server's disk is full"), last
            assert not list((data / "tmp").iterdir())  # the half-written container is gone
            assert server.process.poll() is None
            ballast.unlink()
            verify_served(c, encode_file(c, body, "after.npy", lossless="true"))
    finally:
        server.stop()
    assert_no_orphans(data)
    assert "Traceback" not in server.log.read_text(errors="replace")  # a full disk, no bug


def test_the_orphan_check_finds_an_orphan_and_a_missing_file(tmp_path: Path):
    from wavetex.server.catalog import Catalog

    data = tmp_path / "data"
    for folder in ("uploads", "tmp", "containers/ab"):
        (data / folder).mkdir(parents=True)
    Catalog(data / "catalog.sqlite3")
    assert_no_orphans(data)
    orphan = data / "containers" / "ab" / f"ab{'0' * 62}.wct"
    orphan.write_bytes(b"x")
    with pytest.raises(AssertionError):
        assert_no_orphans(data)
    orphan.unlink()
    (data / "uploads" / "half").write_bytes(b"x")
    with pytest.raises(AssertionError):
        assert_no_orphans(data)


class Crash(BaseException):
    """The process dies here (kill -9): nothing after it runs, the open transaction is lost."""


class CrashingStore:
    """The data dir's store, whose ``put`` or ``delete`` does its work and then dies: the
    state a kill -9 right after the file operation leaves."""

    def __init__(self, data: Path, when: str) -> None:
        from wavetex.server.storage import LocalStore

        self.store, self.when = LocalStore(data), when

    def put(self, source: Path) -> str:
        key = self.store.put(source)
        if self.when == "put":
            raise Crash
        return key

    def delete(self, key: str) -> None:
        self.store.delete(key)
        if self.when == "delete":
            raise Crash

    def open(self, key: str) -> Any:
        return self.store.open(key)

    def exists(self, key: str) -> bool:
        return self.store.exists(key)


def crashed_data_dir(tmp_path: Path, when: str) -> tuple[Path, list[str]]:
    """A data dir with two datasets, then a crash in the middle of a commit (``put``: a
    new container moved into the store, its dataset row not committed) or of a delete
    (``delete``: the second dataset's file removed, the row's deletion not committed)."""
    from wavetex.server.catalog import Catalog

    data = tmp_path / "data"
    with start_server(data) as server, server.client() as c:  # type: ignore[attr-defined]
        ids = [
            encode_file(c, npy_bytes(rng_array(50 + i, (32, 40))), f"d{i}.npy") for i in range(2)
        ]
    catalog, store = Catalog(data / "catalog.sqlite3"), CrashingStore(data, when)
    with pytest.raises(Crash):
        if when == "put":
            job_id = "f" * 32
            catalog.create_job(job_id, "new.npy", {})
            assert catalog.start_job(job_id, os.getpid())
            (data / "tmp" / "new.wct").write_bytes(b"a container, written and verified")
            catalog.commit_dataset(job_id, store, data / "tmp" / "new.wct", {"name": "new"})
        else:
            catalog.delete_dataset(ids[1], store)
    return data, ids


def test_a_crash_between_storing_a_container_and_its_commit_leaves_no_orphan(tmp_path: Path):
    data, ids = crashed_data_dir(tmp_path, "put")
    with start_server(data) as server, server.client() as c:  # type: ignore[attr-defined]
        assert sorted(item["id"] for item in c.get("/v1/datasets").json()["items"]) == sorted(ids)
        for dataset_id in ids:
            verify_served(c, dataset_id)
    assert_no_orphans(data)


def test_a_crash_in_a_delete_leaves_no_dataset_without_its_file(tmp_path: Path):
    data, ids = crashed_data_dir(tmp_path, "delete")
    with start_server(data) as server, server.client() as c:  # type: ignore[attr-defined]
        listed = [item["id"] for item in c.get("/v1/datasets").json()["items"]]
        assert ids[0] in listed
        for dataset_id in listed:  # the deleted one is gone or whole, never listed and lost
            verify_served(c, dataset_id)
    assert_no_orphans(data)
