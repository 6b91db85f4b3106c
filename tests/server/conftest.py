"""A real ``wavetex serve`` process on 127.0.0.1 per fixture, with a temporary data dir."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from wavetex.client.api import LocalServer

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

START_TIMEOUT = 30.0
JOB_TIMEOUT = 60.0
TOKEN = "s3cret-token"


class Server(LocalServer):
    """A started ``wavetex serve`` (:class:`wavetex.client.api.LocalServer`)."""

    def client(self, token: str | None = None) -> httpx.Client:
        """A client that asks for uncompressed answers (compression: test_remote.py)."""
        headers = {"Accept-Encoding": "identity"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        return httpx.Client(base_url=self.url, headers=headers, timeout=JOB_TIMEOUT)


def start_server(data: Path, **env: str) -> Server:
    """Start ``wavetex serve`` on a free loopback port and wait until it answers."""
    server = Server(data, **env)
    server.start(START_TIMEOUT)
    return server


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = start_server(
        tmp_path_factory.mktemp("serve") / "data",
        max_upload_bytes="1000000",
        max_concurrent_jobs="2",
    )
    yield s
    s.stop()


@pytest.fixture(scope="module")
def client(server: Server) -> Iterator[httpx.Client]:
    with server.client() as c:
        yield c


def follow_job(client: httpx.Client, job_id: str) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Follow ``/v1/jobs/ID/events`` to the end: (last job JSON, every event as seen)."""
    events: list[dict[str, Any]] = []
    deadline = time.monotonic() + JOB_TIMEOUT
    with client.stream("GET", f"/v1/jobs/{job_id}/events") as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        kind = None
        for line in r.iter_lines():
            assert time.monotonic() < deadline, "job did not finish in time"
            if line.startswith("event: "):
                kind = line[7:]
            elif line.startswith("data: "):
                events.append({"event": kind, **json.loads(line[6:])})
    assert events and events[-1]["event"] in ("done", "failed"), events
    return events[-1], events


def upload(client: httpx.Client, content: bytes, filename: str, **params: Any) -> dict[str, Any]:
    r = client.post("/v1/datasets", params={"filename": filename, **params}, content=content)
    assert r.status_code == 202, r.text
    return dict(r.json())


def encode_file(client: httpx.Client, content: bytes, filename: str, **params: Any) -> str:
    """Upload, follow the job to done, return the dataset id."""
    job, _ = follow_job(client, upload(client, content, filename, **params)["id"])
    assert job["state"] == "done", job
    return str(job["dataset_id"])


def npy_bytes(array: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def png_bytes(tmp: Path, pixels: np.ndarray) -> bytes:
    """``pixels`` (H, W, C) uint8 written as a PNG by OpenImageIO."""
    import OpenImageIO as oiio

    path = tmp / "image.png"
    h, w, c = pixels.shape
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), oiio.ImageSpec(w, h, c, oiio.UINT8))
    assert out.write_image(np.ascontiguousarray(pixels))
    out.close()
    return path.read_bytes()
