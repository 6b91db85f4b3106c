"""The server on an S3-compatible store: a real object store process (moto's server mode,
over HTTP on 127.0.0.1, started here), real ``wavetex serve`` processes on it.

The end-to-end checks of the local store (tests/server/test_service.py: upload, job,
manifest, blobs with Range/ETag/304, level prefixes, plans, concurrent reads) run again
against a server whose containers live in the bucket, as does a remote decode; two
server processes on one bucket serve the same dataset; the per-page checks hold for
objects (a corrupt page is refused, an object replaced under the server is not served).
"""

from __future__ import annotations

import hashlib
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.server import test_service as service
from tests.server.conftest import Server, encode_file, follow_job, png_bytes, start_server, upload
from wavetex.encoder.container import Container
from wavetex.encoder.errors import ContainerError, InputError

boto3 = pytest.importorskip("boto3")  # the s3 extra; CI installs it (and moto[server])
pytest.importorskip("moto.server")

BUCKET, PREFIX = "wavetex", "site"
CREDENTIALS = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
}
START_TIMEOUT = 30.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def object_store(log: Path) -> Iterator[str]:
    """moto's S3 server in a child process on 127.0.0.1, with the bucket; its URL."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with open(log, "wb") as out:
        process = subprocess.Popen(
            [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + START_TIMEOUT
        while True:
            assert process.poll() is None, log.read_text(errors="replace")
            assert time.monotonic() < deadline, "moto's server did not answer"
            try:
                httpx.get(f"{url}/moto-api/", timeout=1)
                break
            except httpx.TransportError:
                time.sleep(0.05)
        s3(url).create_bucket(Bucket=BUCKET)
        yield url
    finally:
        client = _CLIENTS.pop(url, None)
        if client is not None:
            client.close()
        process.terminate()
        process.wait(10)


@pytest.fixture(scope="module")
def credentials() -> Iterator[None]:
    """The AWS_* credentials, set for this module (the servers inherit them)."""
    with pytest.MonkeyPatch.context() as env:
        for name, value in CREDENTIALS.items():
            env.setenv(name, value)
        yield


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory: pytest.TempPathFactory, credentials: None) -> Iterator[str]:
    """The module's object store (:func:`object_store`)."""
    with object_store(tmp_path_factory.mktemp("moto") / "moto.log") as url:
        yield url


_CLIENTS: dict[str, Any] = {}


def s3(url: str) -> Any:
    """A boto3 client of the object store at ``url`` (the test's own view of the bucket;
    one per store, closed with it)."""
    if url not in _CLIENTS:
        _CLIENTS[url] = boto3.client("s3", endpoint_url=url, region_name="us-east-1")
    return _CLIENTS[url]


def stored_objects(url: str) -> dict[str, bytes]:
    """Every container object in the bucket, by its name."""
    client = s3(url)
    listed = client.list_objects_v2(Bucket=BUCKET, Prefix=f"{PREFIX}/containers/")
    return {
        o["Key"]: client.get_object(Bucket=BUCKET, Key=o["Key"])["Body"].read()
        for o in listed.get("Contents", [])
    }


def object_name(sha256: str) -> str:
    return f"{PREFIX}/containers/{sha256[:2]}/{sha256}.wct"


def remote_decode(url: str, level: int | None = None) -> np.ndarray:
    """``wavetex.decode`` of the dataset URL ``url`` (its remote container closed after)."""
    import wavetex
    from wavetex.encoder.cli import close_container

    remote = wavetex.open(url)
    try:
        return wavetex.decode(remote, level)
    finally:
        close_container(remote)


def s3_settings(url: str) -> dict[str, str]:
    return {"store": f"s3://{BUCKET}/{PREFIX}", "s3_endpoint_url": url}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The data directory (catalog, uploads) of the module's server."""
    return tmp_path_factory.mktemp("s3serve") / "data"


@pytest.fixture(scope="module")
def server(endpoint: str, data_dir: Path) -> Iterator[Server]:
    s = start_server(data_dir, max_upload_bytes="1000000", **s3_settings(endpoint))
    yield s
    s.stop()


@pytest.fixture(scope="module")
def client(server: Server) -> Iterator[httpx.Client]:
    with server.client() as c:
        yield c


@pytest.fixture(scope="module")
def image_id(client: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> str:
    rng = np.random.default_rng(7)
    pixels = (rng.random((40, 56, 3)) * 255).astype(np.uint8)
    return encode_file(client, png_bytes(tmp_path_factory.mktemp("png"), pixels), "photo.png")


def test_upload_job_manifest_and_blobs_come_from_the_bucket(
    server: Server, client: httpx.Client, endpoint: str, tmp_path: Path
) -> None:
    pixels = (np.random.default_rng(1).random((33, 47, 3)) * 255).astype(np.uint8)
    job = upload(client, png_bytes(tmp_path, pixels), "tile.png", target_psnr=35)
    final, _ = follow_job(client, job["id"])
    assert final["state"] == "done" and final["error"] is None, final
    info = client.get(f"/v1/datasets/{final['dataset_id']}").json()
    m = info["manifest"]
    assert (m["kind"], m["shape"], m["channels"]) == ("image", [33, 47], 3)
    objects = stored_objects(endpoint)
    raw = objects[object_name(info["sha256"])]  # stored in the bucket, by its content
    assert hashlib.sha256(raw).hexdigest() == info["sha256"] and len(raw) == info["file_bytes"]
    assert not list((server.data / "containers").rglob("*.wct"))  # nothing local
    assert not list((server.data / "tmp").iterdir())  # the job's file is gone
    container = Container.from_buffer(raw)
    for name, url in info["links"]["blobs"].items():
        r = client.get(url)
        assert r.status_code == 200 and r.content == bytes(container.blob_bytes(name))
        assert r.headers["etag"] == f'"{m["blobs"][name]["sha256"]}"'
        assert r.headers["cache-control"] == service.IMMUTABLE


def test_conditional_and_range_requests(client: httpx.Client, image_id: str) -> None:
    service.test_conditional_and_range_requests(client, image_id)


def test_level_prefix_is_the_clients_prefix(client: httpx.Client, image_id: str) -> None:
    service.test_level_prefix_is_the_clients_prefix(client, image_id)


def test_plans(client: httpx.Client, image_id: str) -> None:
    service.test_plan_levels_beyond_the_tree_are_clamped_to_it(client, image_id)


def test_concurrent_uploads_and_reads_lose_nothing(client: httpx.Client, image_id: str) -> None:
    service.test_concurrent_uploads_and_reads_lose_nothing(client, image_id)


def test_delete_removes_the_object(client: httpx.Client, endpoint: str, tmp_path: Path) -> None:
    pixels = (np.random.default_rng(5).random((24, 20, 3)) * 255).astype(np.uint8)
    dataset_id = encode_file(client, png_bytes(tmp_path, pixels), "gone.png")
    sha = client.get(f"/v1/datasets/{dataset_id}").json()["sha256"]
    assert object_name(sha) in stored_objects(endpoint)
    assert client.delete(f"/v1/datasets/{dataset_id}").status_code == 204
    assert object_name(sha) not in stored_objects(endpoint)
    assert client.get(f"/v1/datasets/{dataset_id}/blobs/base").status_code == 404


def test_remote_decode_equals_the_stored_files_decode(
    server: Server, client: httpx.Client, endpoint: str, image_id: str
) -> None:
    import wavetex

    sha = client.get(f"/v1/datasets/{image_id}").json()["sha256"]
    local = Container.from_buffer(stored_objects(endpoint)[object_name(sha)])
    for level in (1, None):
        np.testing.assert_array_equal(
            remote_decode(f"{server.url}/v1/datasets/{image_id}", level),
            wavetex.decode(local, level),
        )


def test_two_servers_on_one_bucket_serve_the_same_dataset(
    server: Server, client: httpx.Client, endpoint: str, tmp_path: Path, image_id: str
) -> None:
    """A second server process on the same bucket, with its own data directory (the
    bucket is all they share: tests/server/test_shared_store.py), answers every read of
    the dataset as the first does."""
    info = client.get(f"/v1/datasets/{image_id}").json()
    with (
        start_server(tmp_path / "other", **s3_settings(endpoint)) as other,
        other.client() as second,
    ):
        assert second.get(f"/v1/datasets/{image_id}").json() == info
        for url in info["links"]["blobs"].values():
            for headers in ({}, {"Range": "bytes=3-40"}):
                a, b = client.get(url, headers=headers), second.get(url, headers=headers)
                assert (a.status_code, a.content) == (b.status_code, b.content), url
                assert a.headers["etag"] == b.headers["etag"]
                again = second.get(url, headers={"If-None-Match": b.headers["etag"]})
                assert again.status_code == 304
        plan = f"/v1/datasets/{image_id}/plan"
        params = {"level": 3, "region": "0,0,0.5,0.5"}
        assert client.get(plan, params=params).json() == second.get(plan, params=params).json()
        np.testing.assert_array_equal(
            remote_decode(f"{other.url}/v1/datasets/{image_id}"),
            remote_decode(f"{server.url}/v1/datasets/{image_id}"),
        )


def test_a_bad_store_stops_the_server_with_one_line(endpoint: str, tmp_path: Path) -> None:
    for store, why in (
        (f"s3://no-such-bucket/{PREFIX}", "no such bucket"),
        ("s3:///x", "expected"),
    ):
        with pytest.raises(InputError, match="exited") as caught:
            start_server(tmp_path / "data", store=store, s3_endpoint_url=endpoint)
        assert why in str(caught.value) and "Traceback" not in str(caught.value)


# --- the store and its reads, without a server ------------------------------------------


@pytest.fixture
def store(endpoint: str) -> Iterator[Any]:
    from wavetex.server.s3store import S3Store

    made = S3Store(BUCKET, f"{PREFIX}-units", endpoint_url=endpoint)
    yield made
    made.client.close()


def encoded_file(tmp_path: Path, seed: int = 3) -> Path:
    from tests.encoder.strategies import make_data
    from wavetex.encoder.encoding import EncodeOptions, encode

    path = tmp_path / f"x{seed}.wct"
    data = make_data((64, 64), 3, "uint8", "noise", seed)
    encode(data, EncodeOptions(quant="u8")).write(path)
    return path


def test_store_put_is_content_addressed_and_pickles(store: Any, tmp_path: Path) -> None:
    import pickle

    path = encoded_file(tmp_path)
    raw = path.read_bytes()
    key = store.put(path)
    assert key == hashlib.sha256(raw).hexdigest() and not path.exists()
    again = tmp_path / "again.wct"
    again.write_bytes(raw)
    copy = pickle.loads(pickle.dumps(store))  # what an encoder process gets
    assert copy.put(again) == key and not again.exists()  # already there: only removed
    assert copy.exists(key) and not copy.exists("0" * 64)
    copy.client.close()
    with store.open(key) as f:
        f.seek(100)
        assert f.read(5000) == raw[100:5100]
    from wavetex.server.errors import NotFound

    with pytest.raises(NotFound):
        store.reader("0" * 64)
    store.delete(key)
    assert not store.exists(key)


def test_object_reads_are_checked_per_page_and_never_on_the_event_loop(
    store: Any, endpoint: str, tmp_path: Path
) -> None:
    """A corrupt page of an object is refused (other pages are served); the fast path's
    ``check=False`` never reads an object, even for checked pages."""
    from wavetex.server.blobs import (
        BlobRequest,
        CompressedAnswers,
        NotVerified,
        RangeContainer,
        Served,
        answer_blob,
    )

    path = encoded_file(tmp_path, 4)
    raw = bytearray(path.read_bytes())
    key = store.put(path)
    container = Container.from_buffer(bytes(raw))
    m = container.manifest
    name = max(m.blobs, key=lambda n: m.blobs[n].nbytes)
    spec, ps = m.blobs[name], m.page_size
    assert ps and spec.nbytes > 2 * ps
    raw[spec.offset + ps + 7] ^= 0xFF  # page 1 of the blob
    s3(endpoint).put_object(Bucket=BUCKET, Key=store.object_key(key), Body=bytes(raw))

    reader = store.reader(key)
    served = Served(
        RangeContainer.from_reader(reader), reader, reader.identity, compressed=CompressedAnswers()
    )
    first = BlobRequest(range=f"bytes=0-{ps - 1}")
    with pytest.raises(NotVerified):
        answer_blob(served, name, first, check=False)
    assert answer_blob(served, name, first).body == bytes(raw[spec.offset : spec.offset + ps])
    with pytest.raises(NotVerified):  # checked, but a read of the object all the same
        answer_blob(served, name, first, check=False)
    with pytest.raises(ContainerError, match="page 1 is corrupt"):
        answer_blob(served, name, BlobRequest(range=f"bytes={ps}-{ps + 9}"))
    with pytest.raises(ContainerError, match="page 1 is corrupt"):
        answer_blob(served, name, BlobRequest())
    zipped = BlobRequest(accept_encoding="gzip", levels=m.base_levels)
    answer_blob(served, "base", zipped)  # compressed in a worker thread, kept
    assert isinstance(answer_blob(served, "base", zipped, check=False).body, bytes)


def test_an_object_replaced_under_the_server_is_not_served(
    store: Any, endpoint: str, tmp_path: Path
) -> None:
    from wavetex.server.blobs import RangeContainer

    path = encoded_file(tmp_path, 5)
    raw = path.read_bytes()
    key = store.put(path)
    reader = store.reader(key)
    container = RangeContainer.from_reader(reader)
    assert bytes(container.blob_bytes("children")) == bytes(
        Container.from_buffer(raw).blob_bytes("children")
    )
    assert not reader.changed()
    other = bytearray(raw)
    other[-1] ^= 1  # the same size, another ETag
    s3(endpoint).put_object(Bucket=BUCKET, Key=store.object_key(key), Body=bytes(other))
    with pytest.raises(ContainerError, match="changed or went away"):
        reader.read(0, 64)
    assert reader.changed()
    with pytest.raises(ContainerError, match="sha256 mismatch"):
        RangeContainer.from_reader(store.reader(key)).blob_bytes(
            max(container.manifest.blobs, key=lambda n: container.manifest.blobs[n].offset)
        )


def test_an_unreachable_store_is_a_503(tmp_path: Path) -> None:
    from wavetex.server.s3store import S3Store, StoreUnavailable

    gone = S3Store(BUCKET, PREFIX, endpoint_url=f"http://127.0.0.1:{free_port()}")
    try:
        with pytest.raises(StoreUnavailable, match="did not answer"):
            gone.reader("0" * 64)
        with pytest.raises(InputError, match="Could not connect"):
            gone.check()
    finally:
        gone.client.close()


@pytest.mark.parametrize("opening", [64, 100, 1 << 16], ids=["header", "part", "all"])
def test_a_ranged_open_checks_header_and_manifest(
    store: Any, endpoint: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, opening: int
) -> None:
    """Whatever the first read holds (the header only, part of the manifest, all of it),
    the ranged open reads the rest and finds the manifest the file has; a changed
    manifest byte or a padding byte is refused."""
    from wavetex.server import blobs

    monkeypatch.setattr(blobs, "OPENING_BYTES", opening)
    path = encoded_file(tmp_path, 6)
    raw = path.read_bytes()
    key = store.put(path)
    local = Container.from_buffer(raw)
    opened = blobs.RangeContainer.from_reader(store.reader(key))
    assert opened.manifest == local.manifest
    first = min(s.offset for s in local.manifest.blobs.values())
    for at, why in ((80, "corrupt manifest"), (first - 1, "bytes between blobs")):
        bad = bytearray(raw)
        bad[at] ^= 1
        s3(endpoint).put_object(Bucket=BUCKET, Key=store.object_key(key), Body=bytes(bad))
        with pytest.raises(ContainerError, match=why):
            blobs.RangeContainer.from_reader(store.reader(key))


def test_the_compose_file_parses_and_its_servers_name_known_settings() -> None:
    """deploy/compose.yaml is YAML (a value with ': ' must be quoted), and every
    WAVETEX_* variable its servers set is a setting of the server."""
    yaml = pytest.importorskip("yaml")
    from wavetex.server.settings import Settings

    compose = yaml.safe_load((Path(__file__).parents[2] / "deploy/compose.yaml").read_text())
    services = compose["services"]
    assert {"server-s3", "server-s3-b", "minio", "bucket"} <= set(services)
    for name in ("server", "server-s3", "server-s3-b"):
        for variable in services[name]["environment"]:
            if variable.startswith("WAVETEX_"):
                field = variable.removeprefix("WAVETEX_").lower()
                assert field in Settings.model_fields, (name, variable)


def test_a_cold_range_of_an_object_is_one_range_get(store: Any, tmp_path: Path) -> None:
    """The check's read of a cold range is the answer's body (one GET, not two); a
    checked range is one GET; a whole blob larger than a read streams in reads of
    ``chunk`` bytes."""
    from wavetex.server.blobs import BlobRequest, RangeContainer, Served, answer_blob

    path = encoded_file(tmp_path, 7)
    raw = path.read_bytes()
    key = store.put(path)
    reader = store.reader(key)
    served = Served(RangeContainer.from_reader(reader), reader, reader.identity)
    m = served.manifest
    name = max(m.blobs, key=lambda n: m.blobs[n].nbytes)
    spec, ps = m.blobs[name], m.page_size
    reads: list[tuple[int, int]] = []
    read = reader.read

    def counted(start: int, end: int) -> bytes:
        reads.append((start, end))
        return read(start, end)

    reader.read = counted  # type: ignore[method-assign]
    request = BlobRequest(range=f"bytes={ps + 3}-{3 * ps + 10}")
    want = raw[spec.offset + ps + 3 : spec.offset + 3 * ps + 11]
    assert answer_blob(served, name, request).body == want
    assert reads == [(spec.offset + ps, spec.offset + 4 * ps)]  # pages 1..3, once
    assert answer_blob(served, name, request).body == want and len(reads) == 2
    reads.clear()
    reader.chunk = ps  # type: ignore[misc]
    answer = answer_blob(served, name, BlobRequest(), whole_limit=0)
    assert b"".join(answer.body) == raw[spec.offset : spec.offset + spec.nbytes]  # type: ignore[arg-type]
    assert all(end - start <= ps for start, end in reads)


def test_an_object_store_that_stops_answering_is_a_503_and_the_server_lives(
    credentials: None, tmp_path: Path
) -> None:
    with object_store(tmp_path / "moto.log") as url:
        s = start_server(tmp_path / "data", **s3_settings(url))
        try:
            with s.client() as c:
                pixels = (np.random.default_rng(9).random((20, 24, 3)) * 255).astype(np.uint8)
                dataset_id = encode_file(c, png_bytes(tmp_path, pixels), "down.png")
                blob = f"/v1/datasets/{dataset_id}/blobs/base"
                assert c.get(blob, headers={"Range": "bytes=0-9"}).status_code == 206
                moto = url  # stopped below, the server kept
        except BaseException:
            s.stop()
            raise
    try:
        with s.client() as c:
            r = c.get(blob, headers={"Range": "bytes=10-19"})
            assert r.status_code == 503 and r.headers["retry-after"], r.text
            error = r.json()["error"]
            assert error["type"] == "StoreUnavailable" and moto in error["message"]
            assert "\n" not in error["message"]
            assert c.get("/v1/health").status_code == 200
    finally:
        s.stop()
