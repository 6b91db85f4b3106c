"""Limits of a real server on the work and the resources requests may take: plans (audit
D8), stalled connections (slowloris), the disk budget of uploads, multipart streamed
straight into the upload folder."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import selectors
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.server.conftest import Server, encode_file, follow_job, npy_bytes, start_server
from wavetex.encoder.container import Container
from wavetex.encoder.plan import level_prefix

SIDE = 2048  # a full-region plan at the finest level walks ~1.4 M nodes (~0.2 s)
ROUNDS = 5  # bursts of concurrent plans tried until one is refused


def _image(side: int) -> np.ndarray:
    rng = np.random.default_rng(8)
    return rng.standard_normal((side, side)).astype(np.float32)


@pytest.fixture(scope="module")
def one_plan(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, str]]:
    """A server computing at most one plan at a time, with no node cap, and a dataset
    whose full-region plans take a while."""
    server = start_server(
        tmp_path_factory.mktemp("plans") / "data",
        max_upload_bytes=str(64 << 20),
        max_plans="1",
        max_plan_nodes=str(1 << 40),
        access_log="false",
    )
    try:
        with server.client() as c:
            yield server, encode_file(c, npy_bytes(_image(SIDE)), "noise.npy", lossless="true")
    finally:
        server.stop()


def _burst(server: Server, path: str, params: dict[str, object], n: int) -> list[httpx.Response]:
    """``n`` GETs of ``path`` sent at once (each thread its own connection)."""
    answers: list[httpx.Response] = []
    start = threading.Barrier(n)

    def ask() -> None:
        with server.client() as c:
            start.wait()
            answers.append(c.get(path, params=params))  # list.append is atomic

    threads = [threading.Thread(target=ask) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return answers


def test_plans_in_flight_are_bounded(one_plan: tuple[Server, str]):
    server, dataset = one_plan
    with server.client() as c:
        levels = c.get(f"/v1/datasets/{dataset}").json()["manifest"]["levels"]
    params = {"level": levels, "region": "0,0,1,1"}
    burst = 6
    refused: list[httpx.Response] = []
    for _ in range(ROUNDS):
        answers = _burst(server, f"/v1/datasets/{dataset}/plan", params, burst)
        assert {r.status_code for r in answers} <= {200, 503}, [r.text for r in answers]
        assert any(r.status_code == 200 for r in answers)
        refused = [r for r in answers if r.status_code == 503]
        if refused:
            break
    assert refused, f"{ROUNDS} bursts of {burst} concurrent plans: none refused"
    for r in refused:
        assert r.headers["retry-after"] == "1"
        assert "WAVETEX_MAX_PLANS" in r.json()["error"]["message"]
    with server.client() as c:  # the slots were given back
        assert c.get(f"/v1/datasets/{dataset}/plan", params=params).status_code == 200


def test_a_region_plan_beyond_the_node_cap_is_the_level_prefix(tmp_path: Path):
    server = start_server(tmp_path / "data", max_plan_nodes="5000", access_log="false")
    try:
        with server.client() as c:
            dataset = encode_file(c, npy_bytes(_image(256)), "noise.npy")
            stored = c.get(f"/v1/datasets/{dataset}").json()["sha256"]
            container = Container.open(server.data / "containers" / stored[:2] / f"{stored}.wct")
            m = container.manifest
            top = m.levels
            full = c.get(f"/v1/datasets/{dataset}/plan", params={"level": top, "region": "0,0,1,1"})
            assert full.status_code == 200, full.text
            plan = full.json()
            prefix = level_prefix(m, top)
            assert plan["full_level"] == top and plan["bytes"] == prefix.nbytes
            assert {n: b["ranges"] for n, b in plan["blobs"].items()} == {
                n: [[0, size]] if size else [] for n, size in prefix.blobs.items()
            }
            # a small region stays under the cap: a region plan, fewer bytes
            small = c.get(
                f"/v1/datasets/{dataset}/plan", params={"level": top, "region": "0,0,0.05,0.05"}
            ).json()
            assert small["full_level"] == m.base_levels and small["bytes"] < prefix.nbytes
    finally:
        server.stop()


STALLED_HEADERS = 40  # connections that never finish their request headers
STALLED_BODIES = 20  # uploads whose body stops after a few bytes
STALL_TIMEOUT = 1.0  # WAVETEX_HEADER_TIMEOUT_S and WAVETEX_BODY_TIMEOUT_S of the server
CLOSE_SLACK = 10.0  # seconds beyond the timeout a loaded host may take to close them all


def _read_until_closed(socks: list[socket.socket], deadline: float) -> dict[socket.socket, bytes]:
    """What each socket received until the server closed it (those still open at
    ``deadline`` are left out)."""
    got = {s: b"" for s in socks}
    closed: dict[socket.socket, bytes] = {}
    with selectors.DefaultSelector() as sel:
        for s in socks:
            sel.register(s, selectors.EVENT_READ)
        while got and time.monotonic() < deadline:
            for key, _ in sel.select(max(deadline - time.monotonic(), 0)):
                s = key.fileobj
                assert isinstance(s, socket.socket)
                try:
                    chunk = s.recv(65536)
                except ConnectionResetError:
                    chunk = b""
                if chunk:
                    got[s] += chunk
                else:
                    sel.unregister(s)
                    closed[s] = got.pop(s)
    return closed


def test_stalled_headers_and_bodies_are_closed_in_time(tmp_path: Path):
    server = start_server(
        tmp_path / "data",
        header_timeout_s=str(STALL_TIMEOUT),
        body_timeout_s=str(STALL_TIMEOUT),
        access_log="false",
    )
    socks: list[socket.socket] = []
    try:
        host = f"127.0.0.1:{server.port}"
        for _ in range(STALLED_HEADERS):
            s = socket.create_connection(("127.0.0.1", server.port))
            s.sendall(f"GET /v1/health HTTP/1.1\r\nHost: {host}\r\nX-Slow: ".encode())
            socks.append(s)
        bodies = []
        for _ in range(STALLED_BODIES):
            s = socket.create_connection(("127.0.0.1", server.port))
            s.sendall(
                f"POST /v1/datasets?filename=slow.npy HTTP/1.1\r\nHost: {host}\r\n"
                "Content-Type: application/octet-stream\r\nContent-Length: 100000\r\n\r\n".encode()
                + b"\x93NUMPY"
            )
            socks.append(s)
            bodies.append(s)
        started = time.monotonic()
        with server.client() as c:  # served while they stall
            assert c.get("/v1/health").status_code == 200
        closed = _read_until_closed(socks, started + STALL_TIMEOUT + CLOSE_SLACK)
        took = time.monotonic() - started
        assert len(closed) == len(socks), (
            f"{len(socks) - len(closed)} of {len(socks)} stalled connections still open"
            f" after {took:.1f} s"
        )
        for s in bodies:
            assert closed[s].startswith(b"HTTP/1.1 408"), closed[s][:200]
            assert b"WAVETEX_BODY_TIMEOUT_S" in closed[s]
            assert b'"type":"BodyTimedOut"' in closed[s]  # the documented 408 (ErrorBody)
            assert b"connection: close" in closed[s].lower()
        for s in socks[:STALLED_HEADERS]:
            assert closed[s] == b"" or closed[s].startswith(b"HTTP/1.1 408"), closed[s][:200]
        assert not any((server.data / "uploads").iterdir())  # the partial uploads are gone
        with server.client() as c:  # and their queue places given back
            eye = npy_bytes(np.eye(4, dtype=np.float32))
            r = c.post("/v1/datasets", params={"filename": "eye.npy"}, content=eye)
            assert r.status_code == 202, r.text
    finally:
        for s in socks:
            s.close()
        server.stop()


def test_oversized_headers_are_refused(tmp_path: Path):
    server = start_server(tmp_path / "data", access_log="false")
    try:
        with socket.create_connection(("127.0.0.1", server.port)) as s:
            s.sendall(f"GET /v1/health HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n".encode())
            line = b"X-Big: " + b"a" * 1000 + b"\r\n"
            with contextlib.suppress(OSError):  # the server may close while this sends
                for _ in range(2000):  # 2 MB of headers, no end
                    s.sendall(line)
            closed = _read_until_closed([s], time.monotonic() + CLOSE_SLACK)
            assert s in closed, "the connection is still open"
            assert closed[s].startswith(b"HTTP/1.1 431"), closed[s][:200]
        with server.client() as c:
            assert c.get("/v1/health").status_code == 200
    finally:
        server.stop()


def test_a_refused_body_still_arriving_is_not_counted_as_headers(tmp_path: Path):
    """A 413 answered from the Content-Length while the body is still on its way: the
    rest of that body is the old request's, not the next request's headers (it once drew
    a 431 and a closed connection once 64 KiB of it had come after the answer)."""
    server = start_server(tmp_path / "data", max_upload_bytes="100000", access_log="false")
    try:
        host = f"127.0.0.1:{server.port}"
        with socket.create_connection(("127.0.0.1", server.port)) as s:
            size = 1_000_000
            s.sendall(
                f"POST /v1/datasets?filename=big.npy HTTP/1.1\r\nHost: {host}\r\n"
                f"Content-Type: application/octet-stream\r\nContent-Length: {size}\r\n\r\n".encode()
            )
            status, body = _http_answer(s)
            assert status == 413, body
            with contextlib.suppress(OSError):  # the server may close: that is allowed
                s.sendall(b"\0" * size)  # the refused body arrives after its answer
                s.sendall(f"GET /v1/health HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())
            s.settimeout(CLOSE_SLACK)
            answer = b""
            with contextlib.suppress(OSError):
                while b"\r\n\r\n" not in answer and (chunk := s.recv(65536)):
                    answer += chunk
            # the connection kept (the health answer) or closed after the 413, never a 431
            assert answer == b"" or answer.startswith(b"HTTP/1.1 200"), answer[:200]
    finally:
        server.stop()


DISK_BUDGET = 1_000_000  # WAVETEX_MAX_UPLOAD_DISK_BYTES of the budget test's server
SEEN_TIMEOUT = 30.0  # seconds to wait for the server to show it received an upload's start


def _wait_for(seen: Callable[[], bool], what: str) -> None:
    """Poll ``seen`` (a state on disk or in /proc) until it holds, for a bounded time."""
    deadline = time.monotonic() + SEEN_TIMEOUT
    while not seen():
        assert time.monotonic() < deadline, f"the server did not show {what}"
        time.sleep(0.01)


def _http_answer(sock: socket.socket) -> tuple[int, bytes]:
    """The status and body of one HTTP/1.1 answer read from ``sock`` (Content-Length)."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        assert chunk, f"connection closed mid-answer: {data[:200]!r}"
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    fields = dict(line.lower().split(": ", 1) for line in lines[1:])
    while len(body) < int(fields["content-length"]):
        chunk = sock.recv(65536)
        assert chunk, "connection closed mid-answer"
        body += chunk
    return int(lines[0].split()[1]), body


def test_uploads_beyond_the_disk_budget_are_refused_before_they_are_stored(tmp_path: Path):
    server = start_server(
        tmp_path / "data",
        max_upload_bytes="10000000",
        max_upload_disk_bytes=str(DISK_BUDGET),
        access_log="false",
    )
    uploads = server.data / "uploads"
    body = npy_bytes(np.zeros((375, 400), np.float32))  # 600128 bytes: two pass the budget
    try:
        with server.client() as c:
            big = c.post("/v1/datasets", params={"filename": "a.npy"}, content=body * 2)
            assert big.status_code == 413, big.text
            assert "WAVETEX_MAX_UPLOAD_DISK_BYTES" in big.json()["error"]["message"]
            assert not any(uploads.iterdir())

            def chunked() -> Iterator[bytes]:  # no Content-Length: counted as it arrives
                for _ in range(4):
                    yield body[:400_000]

            r = c.post("/v1/datasets", params={"filename": "a.npy"}, content=chunked())
            assert r.status_code == 413 and "WAVETEX_MAX_UPLOAD_DISK_BYTES" in r.text
            assert not any(uploads.iterdir())

            # a slow upload holds its declared bytes: a second one does not fit meanwhile
            with socket.create_connection(("127.0.0.1", server.port)) as slow:
                slow.sendall(
                    f"POST /v1/datasets?filename=a.npy HTTP/1.1\r\nHost: 127.0.0.1:{server.port}"
                    f"\r\nContent-Length: {len(body)}\r\n\r\n".encode()
                    + body[:1000]
                )
                _wait_for(lambda: any(uploads.iterdir()), "the slow upload's folder")
                second = c.post("/v1/datasets", params={"filename": "b.npy"}, content=body)
                # the budget is taken (507, transient), not the upload too large (413)
                assert second.status_code == 507, second.text
                assert second.json()["error"]["type"] == "UploadBudgetFull"
                assert "try again later" in second.json()["error"]["message"]
                slow.sendall(body[1000:])
                status, answer = _http_answer(slow)
                assert status == 202, answer[:200]
                job_id = json.loads(answer)["id"]
            follow_job(c, job_id)
            # when the job ends, its folder is removed and its bytes given back in one step
            _wait_for(lambda: not any(uploads.iterdir()), "the finished job's folder removed")
            assert (
                c.post("/v1/datasets", params={"filename": "b.npy"}, content=body).status_code
                == 202
            )
    finally:
        server.stop()


def _files_under(pid: int, folder: Path) -> list[str]:
    """The files process ``pid`` has open under ``folder`` (also unnamed, O_TMPFILE, ones)."""
    out = []
    fds = Path(f"/proc/{pid}/fd")
    for fd in fds.iterdir():
        with contextlib.suppress(OSError):
            target = os.readlink(fd)
            if target.startswith(str(folder)):
                out.append(target)
    return out


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc")
def test_multipart_uploads_stream_into_the_upload_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmpdir))
    server = start_server(tmp_path / "data", max_upload_bytes=str(64 << 20), access_log="false")
    try:
        with server.client() as c:
            dataset = encode_file(c, npy_bytes(_image(1024)), "noise.npy", lossless="true")
            sha = c.get(f"/v1/datasets/{dataset}").json()["sha256"]
        wct = (server.data / "containers" / sha[:2] / f"{sha}.wct").read_bytes()
        assert len(wct) > 3 << 20  # past Starlette's 1 MB spool
        assert server.process is not None
        pid, uploads = server.process.pid, server.data / "uploads"
        boundary = "wavetex-test-boundary"
        head = (
            f'--{boundary}\r\nContent-Disposition: form-data; name="note"\r\n\r\nhello\r\n'
            f'--{boundary}\r\nContent-Disposition: form-data; name="file";'
            f' filename="copy.wct"\r\nContent-Type: application/octet-stream\r\n\r\n'
        ).encode()
        half = len(wct) // 2

        def body() -> Iterator[bytes]:
            yield head
            for lo in range(0, half, 1 << 16):
                yield wct[lo : min(lo + (1 << 16), half)]

            def received() -> bool:
                files = list(uploads.glob("*/copy.wct"))
                return bool(files) and files[0].stat().st_size >= half - (1 << 17)

            _wait_for(received, "the first half of the file in the upload folder")
            assert _files_under(pid, tmpdir) == []  # nothing spooled to the temp dir
            yield wct[half:]
            yield f"\r\n--{boundary}--\r\n".encode()

        with server.client() as c:
            r = c.post(
                "/v1/datasets",
                content=body(),
                headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
            )
            assert r.status_code == 202, r.text
            job, _ = follow_job(c, r.json()["id"])
            assert job["state"] == "done", job
            assert job["filename"] == "copy.wct"
            info = c.get(f"/v1/datasets/{job['dataset_id']}").json()
            assert info["sha256"] == hashlib.sha256(wct).hexdigest()  # the bytes, unchanged
        assert _files_under(pid, tmpdir) == []
    finally:
        server.stop()
