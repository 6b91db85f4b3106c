"""Guards on writes against a real server: cross-site and rebound requests in the no-token
loopback mode (audit D12), the queue limit under concurrent slow uploads (D9), declared
shapes checked before decoding (D4)."""

from __future__ import annotations

import contextlib
import io
import json
import socket
import struct
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.server.conftest import TOKEN, Server, follow_job, npy_bytes, start_server, upload

MEMORY = 1 << 30  # bytes of address space for an encoder (WAVETEX_JOB_MEMORY_BYTES)
BODY = npy_bytes(np.eye(4, dtype=np.float32))


def _post(server: Server, headers: dict[str, str], token: str | None = None) -> tuple[int, str]:
    with server.client(token) as c:
        r = c.post(
            "/v1/datasets",
            params={"filename": "eye.npy"},
            content=BODY,
            headers={"Content-Type": "text/plain", **headers},
        )
        return r.status_code, r.json()["error"]["type"] if r.status_code >= 400 else ""


@pytest.mark.parametrize(
    "headers",
    [
        {"Origin": "https://evil.example"},
        {"Origin": "null"},
        {"Origin": "http://127.0.0.1:1"},  # another local service's page
        {"Origin": "http://127.0.0.1.evil.example:{port}"},
        {"Host": "attacker.example"},  # DNS rebinding: a foreign name resolved to loopback
        {"Host": "attacker.example:{port}"},
        {"Host": "127.0.0.1:{port}", "Origin": "http://attacker.example:{port}"},
    ],
)
def test_cross_site_and_rebound_writes_are_refused_without_token(
    server: Server, headers: dict[str, str]
):
    headers = {k: v.format(port=server.port) for k, v in headers.items()}
    assert _post(server, headers) == (403, "WritesDisabled")
    with server.client() as c:
        r = c.delete("/v1/datasets/" + "0" * 32, headers=headers)
        assert r.status_code == 403 and r.json()["error"]["type"] == "WritesDisabled"


@pytest.mark.parametrize(
    "headers",
    [
        {},
        {"Origin": "http://127.0.0.1:{port}"},
        {"Origin": "http://localhost:{port}", "Host": "localhost:{port}"},
        {"Host": "127.0.0.7:{port}"},
        {"Host": "[::1]:{port}", "Origin": "http://[::1]:{port}"},
    ],
)
def test_loopback_writes_are_accepted_without_token(server: Server, headers: dict[str, str]):
    headers = {k: v.format(port=server.port) for k, v in headers.items()}
    assert _post(server, headers) == (202, "")


def test_with_a_token_a_foreign_origin_still_needs_the_token(tmp_path: Path):
    server = start_server(tmp_path / "data", token=TOKEN)
    try:
        foreign = {"Origin": "https://evil.example"}
        assert _post(server, foreign) == (401, "Unauthorized")
        assert _post(server, foreign, TOKEN) == (202, "")
    finally:
        server.stop()


def _slow_upload(
    port: int, body: bytes, halfway: threading.Barrier, go: threading.Event
) -> tuple[int, dict[str, Any]]:
    """POST ``body`` over a raw socket, pausing after its first half until ``go``; the
    answer's status (0: no answer) and JSON body."""
    head = (
        f"POST /v1/datasets?filename=eye.npy HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
        f"Content-Type: application/octet-stream\r\nContent-Length: {len(body)}\r\n"
        "Connection: close\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
        s.sendall(head + body[: len(body) // 2])
        halfway.wait(30)
        go.wait(30)
        with contextlib.suppress(OSError):  # a refused upload may be closed already
            s.sendall(body[len(body) // 2 :])
        answer = b""
        with contextlib.suppress(OSError):
            while chunk := s.recv(65536):
                answer += chunk
    if not answer.startswith(b"HTTP/1.1 "):
        return 0, {}
    return int(answer.split(b" ", 2)[1]), json.loads(answer.partition(b"\r\n\r\n")[2])


def test_concurrent_slow_uploads_cannot_overrun_the_queue_limit(tmp_path: Path):
    data, n = tmp_path / "data", 6
    server = start_server(data, max_concurrent_jobs="1", max_queued_jobs="2")
    try:
        halfway, go = threading.Barrier(n + 1), threading.Event()
        with ThreadPoolExecutor(n) as pool:
            answers = [pool.submit(_slow_upload, server.port, BODY, halfway, go) for _ in range(n)]
            halfway.wait(30)  # every upload has sent its headers and half its body
            time.sleep(0.5)
            go.set()
            results = [a.result(60) for a in answers]
        statuses = sorted(status for status, _ in results)
        assert statuses == [202] * 2 + [503] * (n - 2), results
        assert all(
            "WAVETEX_MAX_QUEUED_JOBS" in body["error"]["message"]
            for status, body in results
            if status == 503
        )
        with server.client() as c:
            for _, body in (r for r in results if r[0] == 202):
                assert follow_job(c, body["id"])[0]["state"] == "done"
            for _ in range(3):  # the places were given back: uploads are accepted again
                job = upload(c, BODY, "again.npy")
                assert follow_job(c, job["id"])[0]["state"] == "done"
    finally:
        server.stop()
    assert not list((data / "uploads").iterdir())


def test_wavetex_upload_to_a_full_queue_says_busy_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
):
    """A full queue is 503 with Retry-After (a load refusal: the same upload may succeed
    later), and ``wavetex upload`` prints it as one line, even with a body it never read."""
    from wavetex.client.api import upload_main

    server = start_server(tmp_path / "data", max_concurrent_jobs="1", max_queued_jobs="1")
    path = tmp_path / "big.npy"
    path.write_bytes(npy_bytes(np.zeros((1024, 1024), np.float32)))  # 4 MiB
    monkeypatch.delenv("WAVETEX_TOKEN", raising=False)
    try:
        head = (
            f"POST /v1/datasets?filename=held.npy HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
            f"Content-Length: {len(BODY)}\r\nConnection: close\r\n\r\n"
        ).encode()
        with socket.create_connection(("127.0.0.1", server.port), timeout=30) as held:
            held.sendall(head + BODY[:10])  # holds the one place, mid-body
            with server.client() as c:
                deadline = time.monotonic() + 30
                while not any((server.data / "uploads").iterdir()):
                    assert time.monotonic() < deadline, "the held upload never started"
                    time.sleep(0.02)
                r = c.post("/v1/datasets", params={"filename": "x.npy"}, content=BODY)
                assert r.status_code == 503 and r.headers["retry-after"] == "5", r.text
                assert r.json()["error"]["type"] == "ServiceBusy"
            capsys.readouterr()
            assert upload_main([str(path), "--quiet", "--server", server.url]) == 2
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and "Traceback" not in err, err
            assert "HTTP 503" in err and "WAVETEX_MAX_QUEUED_JOBS" in err, err
            assert "retry after 5 s" in err, err  # its Retry-After
            held.sendall(BODY[10:])
            status = held.recv(65536).split(b" ", 2)[1]
            assert status == b"202"
    finally:
        server.stop()


def _png_declaring(width: int, height: int) -> bytes:
    """A small 1-bit grey PNG whose header declares ``width`` x ``height`` (a bomb)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    rows = zlib.compress(b"\0" * (1 + (width + 7) // 8) * 16)  # a few rows only
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", rows) + chunk(b"IEND", b"")


def _nii_declaring(shape: tuple[int, int, int]) -> bytes:
    import nibabel

    header = nibabel.Nifti1Header()
    header.set_data_shape(shape)
    header.set_data_dtype(np.uint8)
    header["vox_offset"] = 352
    return header.binaryblock + b"\0" * 4 + b"\0" * 4096


def _npy_declaring(shape: tuple[int, int]) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f4", "fortran_order": False, "shape": shape}
    )
    return buf.getvalue() + b"\0" * 4096


@pytest.mark.parametrize(
    ("filename", "content"),
    [
        ("bomb.png", _png_declaring(20000, 20000)),
        ("bomb.nii", _nii_declaring((2000, 2000, 2000))),
        ("bomb.npy", _npy_declaring((30000, 30000))),
    ],
    ids=["png", "nii", "npy"],
)
def test_declared_shapes_beyond_the_limits_fail_before_decoding(
    tmp_path: Path, filename: str, content: bytes
):
    """The shape a header declares is checked before any decode (audit D4): a small file
    that would decode to a huge array fails with the limit, not after allocating it."""
    server = start_server(tmp_path / "data", max_samples="1000000")
    try:
        with server.client() as c:
            job, _ = follow_job(c, upload(c, content, filename)["id"])
        assert job["state"] == "failed", job
        assert "exceed this server's 1000000" in job["error"], job["error"]
    finally:
        server.stop()


def _png_of_zeros(width: int, height: int) -> bytes:
    """A valid 1-bit grey PNG of ``width`` x ``height`` zeros: small, but large decoded."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + data))
        return struct.pack(">I", len(data)) + kind + data + crc

    rows = zlib.compress(b"\0" * (1 + (width + 7) // 8) * height, 9)
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", rows) + chunk(b"IEND", b"")


def test_an_encoder_beyond_its_memory_limit_fails_out_of_memory(tmp_path: Path):
    """WAVETEX_JOB_MEMORY_BYTES limits each encoder's address space (audit D4): a job that
    needs more fails "out of memory", and a small job still completes."""
    server = start_server(tmp_path / "data", job_memory_bytes=str(MEMORY))
    try:
        with server.client() as c:
            job, _ = follow_job(c, upload(c, _png_of_zeros(8192, 8192), "zeros.png")["id"])
            assert job["state"] == "failed" and "out of memory" in job["error"], job
            job, _ = follow_job(c, upload(c, BODY, "small.npy")["id"])
            assert job["state"] == "done", job
    finally:
        server.stop()


def test_reads_are_open_to_other_origins_and_writes_are_not(tmp_path: Path):
    """CORS (audit D12, deliberately): a page of any origin may read (the dataset answer,
    a blob through the fast path, with ETag, Content-Range and the manifest's sha256
    exposed, and a Range preflight); a write is never offered to another origin, token
    or not; WAVETEX_CORS_ORIGINS narrows the readers."""
    page = {"Origin": "https://viewer.example"}
    s = start_server(tmp_path / "open")
    try:
        with s.client() as c:
            dataset = follow_job(c, upload(c, BODY, "eye.npy")["id"])[0]["dataset_id"]
            answer = c.get(f"/v1/datasets/{dataset}", headers=page)
            assert answer.status_code == 200
            assert answer.headers["access-control-allow-origin"] == "*"
            exposed = answer.headers["access-control-expose-headers"].lower()
            assert {"etag", "content-range", "x-wavetex-manifest-sha256"} <= set(
                exposed.replace(" ", "").split(",")
            )
            blob = next(iter(answer.json()["manifest"]["blobs"]))
            part = c.get(
                f"/v1/datasets/{dataset}/blobs/{blob}", headers={**page, "Range": "bytes=0-3"}
            )
            assert part.status_code == 206 and part.headers["access-control-allow-origin"] == "*"
            asked = {
                "Access-Control-Request-Method": "GET",
                "Access-Control-Request-Headers": "range",
            }
            pre = c.options(f"/v1/datasets/{dataset}/blobs/{blob}", headers={**page, **asked})
            assert pre.status_code == 200 and "GET" in pre.headers["access-control-allow-methods"]
            for method in ("POST", "DELETE"):
                asked = {"Access-Control-Request-Method": method,
                         "Access-Control-Request-Headers": "authorization"}  # fmt: skip
                pre = c.options("/v1/datasets", headers={**page, **asked})
                assert pre.status_code == 400, (method, pre.status_code)  # a browser stops here
                assert method not in pre.headers.get("access-control-allow-methods", "")
            assert _post(s, page) == (403, "WritesDisabled")  # a simple POST: no CORS needed
    finally:
        s.stop()
    s = start_server(tmp_path / "narrow", cors_origins="https://viewer.example")
    try:
        with s.client() as c:
            ok = c.get("/v1/datasets", headers=page)
            other = c.get("/v1/datasets", headers={"Origin": "https://else.example"})
        assert ok.headers["access-control-allow-origin"] == "https://viewer.example"
        assert "access-control-allow-origin" not in other.headers
    finally:
        s.stop()
