"""End to end against a real uvicorn process: upload, encode, read, delete, refuse."""

from __future__ import annotations

import hashlib
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.server.conftest import (
    JOB_TIMEOUT,
    Server,
    encode_file,
    follow_job,
    npy_bytes,
    png_bytes,
    upload,
)
from wavetex.encoder.container import MANIFEST_HEADER, Container, manifest_sha256, parse_manifest

IMMUTABLE = "public, max-age=31536000, immutable"


def container_of(server: Server, sha256: str) -> Container:
    path = server.data / "containers" / sha256[:2] / f"{sha256}.wct"
    assert hashlib.sha256(path.read_bytes()).hexdigest() == sha256  # content-addressed
    return Container.open(path)


@pytest.fixture(scope="module")
def image_id(client: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> str:
    rng = np.random.default_rng(7)
    pixels = (rng.random((40, 56, 3)) * 255).astype(np.uint8)
    return encode_file(client, png_bytes(tmp_path_factory.mktemp("png"), pixels), "photo.png")


def test_png_upload_follows_progress_to_done_and_serves_the_container_bytes(
    server: Server, client: httpx.Client, tmp_path: Path
):
    pixels = (np.random.default_rng(1).random((33, 47, 3)) * 255).astype(np.uint8)
    job = upload(client, png_bytes(tmp_path, pixels), "tile.png", target_psnr=35)
    assert job["state"] in ("queued", "running") and job["filename"] == "tile.png"
    final, events = follow_job(client, job["id"])
    assert final["state"] == "done" and final["progress"] == 1.0 and final["error"] is None
    progress = [e["progress"] for e in events]
    assert progress == sorted(progress) and all(0 <= p <= 1 for p in progress)
    assert client.get(f"/v1/jobs/{job['id']}").json() == {
        k: v for k, v in final.items() if k != "event"
    }

    answer = client.get(f"/v1/datasets/{final['dataset_id']}")
    info = answer.json()
    m = info["manifest"]
    assert (m["kind"], m["name"], m["shape"], m["channels"]) == ("image", "tile", [33, 47], 3)
    assert m["selection"]["target"] == 35 and info["stats"]["psnr"] >= 35
    assert info["stats"]["file_bytes"] == info["file_bytes"]
    container = container_of(server, info["sha256"])
    pin = manifest_sha256(container.manifest.to_json())  # the file's, as wavetex info prints
    assert answer.headers[MANIFEST_HEADER] == pin == manifest_sha256(m)
    assert set(info["links"]["blobs"]) == set(m["blobs"]) == set(container.manifest.blobs)
    for name, url in info["links"]["blobs"].items():
        r = client.get(url)
        assert r.status_code == 200 and r.content == bytes(container.blob_bytes(name))
        assert r.headers["etag"] == f'"{m["blobs"][name]["sha256"]}"'
        assert r.headers["cache-control"] == IMMUTABLE
        assert r.headers["content-type"] == "application/octet-stream"


def test_npy_multipart_upload(client: httpx.Client):
    array = np.random.default_rng(2).random((20, 33), dtype=np.float32)
    r = client.post(
        "/v1/datasets", params={"lossless": True}, files={"file": ("field.npy", npy_bytes(array))}
    )
    assert r.status_code == 202, r.text
    job, _ = follow_job(client, r.json()["id"])
    assert job["state"] == "done", job
    m = client.get(f"/v1/datasets/{job['dataset_id']}").json()["manifest"]
    assert (m["kind"], m["name"], m["shape"], m["quant"]) == ("array", "field", [20, 33], "f32")
    assert m["stats"]["max_abs_error"] < 1e-6


def test_conditional_and_range_requests(client: httpx.Client, image_id: str):
    url = f"/v1/datasets/{image_id}/blobs/base"
    full = client.get(url)
    etag, size = full.headers["etag"], len(full.content)
    assert size > 40

    r = client.get(url, headers={"If-None-Match": f'"other", {etag}'})
    assert r.status_code == 304 and r.content == b"" and r.headers["etag"] == etag
    assert r.headers["cache-control"] == IMMUTABLE
    assert client.get(url, headers={"If-None-Match": '"other"'}).status_code == 200

    cases = {"bytes=10-19": (10, 20), "bytes=-7": (size - 7, size), f"bytes={size - 3}-": None}
    for header, span in cases.items():
        start, end = span or (size - 3, size)
        r = client.get(url, headers={"Range": header})
        assert r.status_code == 206 and r.content == full.content[start:end], header
        assert r.headers["content-range"] == f"bytes {start}-{end - 1}/{size}"
        assert r.headers["content-length"] == str(end - start)
    r = client.get(url, headers={"Range": f"bytes=0-{10 * size}"})
    assert r.status_code == 206 and r.content == full.content

    r = client.get(url, headers={"Range": f"bytes={size}-"})
    assert r.status_code == 416 and r.headers["content-range"] == f"bytes */{size}"
    assert r.json()["error"]["type"] == "RangeNotSatisfiable"
    for ignored in ("bytes=0-1,4-5", "items=0-1", "bytes=5-2"):  # answered whole
        r = client.get(url, headers={"Range": ignored})
        assert r.status_code == 200 and r.content == full.content, ignored
    r = client.get(url, headers={"Range": "bytes=0-3", "If-Range": '"stale"'})
    assert r.status_code == 200 and r.content == full.content
    r = client.get(url, headers={"Range": "bytes=0-3", "If-Range": etag})
    assert r.status_code == 206 and r.content == full.content[:4]


def test_level_prefix_is_the_clients_prefix(client: httpx.Client, image_id: str):
    from wavetex.encoder.plan import level_prefix

    info = client.get(f"/v1/datasets/{image_id}").json()
    m = parse_manifest(info["manifest"])
    assert m.levels - m.base_levels >= 2  # the test needs node levels
    for level in range(m.levels + 1):
        prefix = level_prefix(m, level)
        for name, url in info["links"]["blobs"].items():
            whole = client.get(url).content
            r = client.get(url, params={"levels": level})
            assert r.status_code == 200, r.text
            assert r.content == whole[: prefix.blobs[name]], (name, level)
            assert r.headers["etag"] == f'"{m.blobs[name].sha256}.levels-{level}"'
            assert r.headers["cache-control"] == IMMUTABLE
    url = info["links"]["blobs"]["base"]
    r = client.get(url, params={"levels": m.levels + 1})  # past the tree: every level
    assert r.status_code == 200 and r.headers["etag"].endswith(f'.levels-{m.levels}"')
    r = client.get(url, params={"levels": 0}, headers={"Range": "bytes=0-3"})
    assert r.status_code == 206 and r.headers["content-range"].endswith(
        f"/{level_prefix(m, 0).blobs['base']}"
    )


def test_list_pages_and_delete(server: Server, client: httpx.Client):
    content = npy_bytes(np.arange(64, dtype=np.uint8).reshape(8, 8))
    a, b = (encode_file(client, content, "same.npy") for _ in range(2))
    info_a = client.get(f"/v1/datasets/{a}").json()
    stored = server.data / "containers" / info_a["sha256"][:2] / f"{info_a['sha256']}.wct"
    assert stored.is_file()

    total = client.get("/v1/datasets").json()["total"]
    seen = []
    for offset in range(0, total, 2):
        page = client.get("/v1/datasets", params={"limit": 2, "offset": offset}).json()
        assert page["total"] == total and len(page["items"]) == min(2, total - offset)
        assert all("manifest" not in item for item in page["items"])
        seen += [item["id"] for item in page["items"]]
    assert len(seen) == len(set(seen)) == total and {a, b} <= set(seen)

    assert client.delete(f"/v1/datasets/{a}").status_code == 204
    assert client.get(f"/v1/datasets/{a}").status_code == 404
    assert client.get(f"/v1/datasets/{a}/blobs/base").status_code == 404
    r = client.delete(f"/v1/datasets/{a}")
    assert r.status_code == 404 and r.json()["error"]["type"] == "DatasetNotFound"
    assert not stored.exists()  # (the stats differ, so the two files do too)
    assert client.get(f"/v1/datasets/{b}/blobs/base").status_code == 200
    assert client.get("/v1/datasets").json()["total"] == total - 1
    assert client.delete(f"/v1/datasets/{b}").status_code == 204
    assert client.get("/v1/datasets").json()["total"] == total - 2


def test_unreadable_file_fails_the_job_with_one_line(server: Server, client: httpx.Client):
    job, _ = follow_job(client, upload(client, b"not a png at all", "broken.png")["id"])
    assert job["state"] == "failed" and job["dataset_id"] is None
    message = job["error"]
    assert message.startswith("broken.png: ") and "\n" not in message, message
    assert str(server.data) not in message
    # an encoder error is one line too (NaN no longer is one: issue 12 makes it nodata)
    array = npy_bytes(np.arange(20, dtype=np.float32).reshape(4, 5))
    job, _ = follow_job(client, upload(client, array, "a.npy", target_ratio=1e6)["id"])
    assert job["state"] == "failed" and "not reachable" in job["error"], job
    assert "\n" not in job["error"]
    holes = npy_bytes(np.full((4, 4), np.nan, np.float32))
    job, _ = follow_job(client, upload(client, holes, "holes.npy")["id"])
    assert job["state"] == "done", job  # all void: nodata, decoded as NaN


@pytest.mark.parametrize(
    "params",
    [
        {"quant": "u4"},
        {"kind": "movie"},
        {"threshold": 1, "target_psnr": 30},
        {"lossless": True, "target_ratio": 4},
        {"target_ratio": -1},
        {"base_levels": "many"},
        {"max_width": 1000},
        {"shape": "4,4"},
        {"shape": "4;4", "dtype": "uint8"},
        {"shape": "4,4", "dtype": "nonsense"},
        {"shape": "100000,2", "dtype": "uint8"},
        {"channels_last": "maybe"},
    ],
)
def test_bad_parameters_are_422(client: httpx.Client, params: dict):
    r = client.post("/v1/datasets", params=params, content=b"\0" * 16)
    assert r.status_code == 422, (params, r.text)
    error = r.json()["error"]
    assert set(error) == {"type", "message"} and error["message"]


def test_bad_query_on_reads_is_422(client: httpx.Client):
    for params in ({"limit": 0}, {"limit": 5000}, {"offset": -1}, {"limit": "ten"}):
        r = client.get("/v1/datasets", params=params)
        assert r.status_code == 422 and r.json()["error"]["type"] == "ValidationError"


def test_too_large_uploads_are_413(client: httpx.Client):
    body = b"\0" * 1_000_001
    r = client.post("/v1/datasets", params={"filename": "big.npy"}, content=body)
    assert r.status_code == 413 and r.json()["error"]["type"] == "PayloadTooLarge"

    def chunks():  # no Content-Length: counted while streaming
        for _ in range(16):
            yield b"\0" * 65536

    r = client.post("/v1/datasets", params={"filename": "big.npy"}, content=chunks())
    assert r.status_code == 413
    files = {"file": ("big.npy", body)}
    assert client.post("/v1/datasets", files=files).status_code == 413


def test_ids_and_names_are_validated(server: Server, client: httpx.Client, image_id: str):
    for path in (
        "/v1/datasets/..%2F..%2Fcatalog.sqlite3",
        "/v1/datasets/%2e%2e",
        "/v1/datasets/ABCDEF",
        f"/v1/datasets/{image_id}/blobs/..%2F..%2Fcatalog.sqlite3",
        f"/v1/datasets/{image_id}/blobs/%2e%2e",
        f"/v1/datasets/{image_id}/blobs/base.wct",
        "/v1/jobs/..%2Fx",
        "/v1/datasets/null",  # a job's dataset_id before it is done, as a link follows it
    ):
        r = client.get(path)  # an id or name of the wrong form names nothing: 404
        assert r.status_code == 404, (path, r.status_code)
        assert r.json()["error"]["type"] in ("NotFound", "HTTPError"), (path, r.text)
    r = client.get("/v1/datasets/null")
    assert r.json()["error"]["message"].startswith("nothing at /v1/datasets/null: "), r.text
    missing = "0" * 32
    for path, kind in (
        (f"/v1/datasets/{missing}", "DatasetNotFound"),
        (f"/v1/jobs/{missing}", "JobNotFound"),
        (f"/v1/datasets/{image_id}/blobs/coeffs9", "BlobNotFound"),
    ):
        r = client.get(path)
        assert r.status_code == 404 and r.json()["error"]["type"] == kind
    # a client-side name never leaves the upload folder
    content = npy_bytes(np.ones((4, 4), np.uint8))
    job, _ = follow_job(client, upload(client, content, "../../../escape.npy")["id"])
    assert job["state"] == "done" and job["filename"] == "escape.npy"
    # only ever inside its own upload folder, which goes once the job has ended (the job
    # is done in the catalog a moment before its runner removes the folder)
    uploads = server.data / "uploads"
    deadline = time.monotonic() + JOB_TIMEOUT
    while found := list(server.data.parent.rglob("escape.npy")):
        assert all(p.parent.parent == uploads for p in found), found
        assert time.monotonic() < deadline, f"still there: {found}"
        time.sleep(0.05)


def test_writes_need_the_token_when_one_is_configured(tmp_path: Path):
    from tests.server.conftest import TOKEN, start_server

    s = start_server(tmp_path / "data", token=TOKEN)
    try:
        content = npy_bytes(np.ones((4, 4), np.uint8))
        wrong_token = "not-the-s3cret"
        with s.client() as anon, s.client(wrong_token) as wrong, s.client(TOKEN) as owner:
            messages = []
            for c in (anon, wrong):
                r = c.post("/v1/datasets", params={"filename": "a.npy"}, content=content)
                assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
                assert r.json()["error"]["type"] == "Unauthorized"
                assert wrong_token not in r.text and TOKEN not in r.text
                messages.append(r.json()["error"]["message"])
            assert "Bearer TOKEN" in messages[0] and "no Authorization" in messages[0]
            assert messages[1] == "the bearer token is wrong"
            dataset = encode_file(owner, content, "a.npy")
            assert anon.get(f"/v1/datasets/{dataset}").status_code == 200  # reads are public
            assert anon.get(f"/v1/datasets/{dataset}/blobs/base").status_code == 200
            assert anon.delete(f"/v1/datasets/{dataset}").status_code == 401
            assert owner.delete(f"/v1/datasets/{dataset}").status_code == 204
    finally:
        s.stop()
    assert "writes need 'Authorization: Bearer" in s.log.read_text()


def test_a_failed_job_is_logged_by_the_server(server: Server, client: httpx.Client):
    job, _ = follow_job(client, upload(client, b"not an image at all", "junk.png")["id"])
    assert job["state"] == "failed" and job["error"]
    reason = " ".join(job["error"].split())
    line = f"job {job['id']} (junk.png) failed: {reason}"
    deadline = time.monotonic() + JOB_TIMEOUT  # the log line follows the catalog's state
    while line not in server.log.read_text(errors="replace"):
        assert time.monotonic() < deadline, f"no log line {line!r}"
        time.sleep(0.05)


def test_concurrent_uploads_and_reads_lose_nothing(client: httpx.Client, image_id: str):
    base = client.get(f"/v1/datasets/{image_id}/blobs/base").content
    arrays = [np.random.default_rng(100 + i).random((16, 24), np.float32) for i in range(8)]

    def read(i: int) -> bool:
        r = client.get(f"/v1/datasets/{image_id}/blobs/base", headers={"Range": f"bytes={i}-"})
        return r.status_code == 206 and r.content == base[i:]

    with ThreadPoolExecutor(8) as pool:
        jobs = [
            pool.submit(upload, client, npy_bytes(a), f"c{i}.npy") for i, a in enumerate(arrays)
        ]
        reads = [pool.submit(read, i) for i in range(50)]
        finals = list(pool.map(lambda f: follow_job(client, f.result()["id"])[0], jobs))
        assert all(r.result() for r in reads)
    assert [j["state"] for j in finals] == ["done"] * 8, finals
    page = client.get("/v1/datasets", params={"limit": 1000}).json()
    listed = {item["id"]: item for item in page["items"]}
    for i, job in enumerate(finals):
        info = client.get(f"/v1/datasets/{job['dataset_id']}").json()
        assert info["manifest"]["name"] == f"c{i}" and job["dataset_id"] in listed


def test_plan_levels_beyond_the_tree_are_clamped_to_it(client: httpx.Client, image_id: str):
    """``level`` (and ``full``) up to the document's 64 are schema-valid: beyond the
    dataset's height the plan is that of its top level (every level), not a 422."""
    url = f"/v1/datasets/{image_id}/plan"
    top = client.get(f"/v1/datasets/{image_id}").json()["manifest"]["levels"]
    assert top < 64
    whole = client.get(url, params={"level": top})
    assert whole.status_code == 200, whole.text
    assert client.get(url, params={"level": 64}).json() == whole.json()
    region = {"region": "0,0,0.5,0.5"}
    clamped = client.get(url, params={"level": 64, "full": 64, **region})
    assert clamped.status_code == 200, clamped.text
    assert clamped.json() == client.get(url, params={"level": top, "full": top, **region}).json()
    assert clamped.json()["full_level"] == top
    # what the document refuses still is a 422: a region that is not four unit numbers
    for bad in ("0,0,1", "0,0,2,1", "a,b,c,d", "0,0,1,1,"):
        assert client.get(url, params={"level": 1, "region": bad}).status_code == 422, bad
