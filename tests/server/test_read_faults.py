"""The read path under bad input and under a faulty disk, against a real uvicorn process:
every bad parameter or header is a 4xx JSON error (never a plain-text 500), a container
truncated or corrupted on disk while served is a 5xx JSON error for that dataset (logged),
never the death of the process nor bytes that fail their sha256."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.server.conftest import Server, encode_file, npy_bytes, png_bytes, start_server


@pytest.fixture(scope="module")
def faulty(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A server of its own: these tests damage its stored files."""
    s = start_server(tmp_path_factory.mktemp("faults") / "data", max_upload_bytes="4000000")
    yield s
    s.stop()


@pytest.fixture(scope="module")
def fclient(faulty: Server) -> Iterator[httpx.Client]:
    with faulty.client() as c:
        yield c


def stored(server: Server, client: httpx.Client, dataset_id: str) -> Path:
    sha = client.get(f"/v1/datasets/{dataset_id}").json()["sha256"]
    return server.data / "containers" / sha[:2] / f"{sha}.wct"


def new_dataset(client: httpx.Client, tmp: Path, seed: int) -> str:
    pixels = (np.random.default_rng(seed).random((48, 64, 3)) * 255).astype(np.uint8)
    return encode_file(client, png_bytes(tmp, pixels), f"fault{seed}.png")


@pytest.fixture(scope="module")
def good_id(fclient: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> str:
    """A dataset no test damages."""
    return new_dataset(fclient, tmp_path_factory.mktemp("good"), 1)


def is_json_error(r: httpx.Response, low: int, high: int) -> bool:
    return (
        low <= r.status_code < high
        and r.headers["content-type"].startswith("application/json")
        and "error" in r.json()
    )


BAD_LEVELS = ["%C2%B2", "%D9%A3", "9" * 5000, "-1", "65", "1e2", "%20"]


@pytest.mark.parametrize(
    "levels", BAD_LEVELS, ids=["sup2", "arabic3", "5000", "neg", "65", "e", "sp"]
)
@pytest.mark.parametrize("encoding", ["identity", "gzip"])  # the fast path, then the route
def test_a_bad_levels_is_the_same_422_json_on_the_fast_path_and_the_route(
    fclient: httpx.Client, good_id: str, levels: str, encoding: str
):
    dataset_id = good_id
    r = fclient.get(
        f"/v1/datasets/{dataset_id}/blobs/base?levels={levels}",
        headers={"Accept-Encoding": encoding},
    )
    assert is_json_error(r, 422, 423), (r.status_code, r.text[:200])


@pytest.mark.parametrize("encoding", ["identity", "gzip"])  # the fast path, then the route
def test_levels_past_the_tree_are_the_whole_tree(
    fclient: httpx.Client, good_id: str, encoding: str
):
    """``?levels=d`` for d > h (schema-valid up to 64) is levels 0..h: the same bytes and
    ETag as ``?levels=h``, not a 422 (schemathesis's positive check)."""
    h = fclient.get(f"/v1/datasets/{good_id}").json()["manifest"]["levels"]
    url = f"/v1/datasets/{good_id}/blobs/coeffs0"
    got = [fclient.get(url, params={"levels": d}, headers={"Accept-Encoding": encoding})
           for d in (h, h + 1, 64)]  # fmt: skip
    assert all(r.status_code == 200 for r in got), [r.text[:200] for r in got]
    assert len({r.headers["etag"] for r in got}) == 1 and len({r.content for r in got}) == 1


@pytest.mark.parametrize(
    "header",
    [
        b"bytes=\xb2-5",
        b"bytes=0-\xb9",
        b"bytes=-\xb3",
        b"bytes=" + b"7" * 5000 + b"-",
        b"bytes=0-" + b"7" * 5000,
        b"bytes=-" + b"7" * 5000,
    ],
    ids=["sup-start", "sup-end", "sup-suffix", "long-start", "long-end", "long-suffix"],
)
def test_a_bad_range_is_ignored_never_a_500(fclient: httpx.Client, good_id: str, header: bytes):
    dataset_id = good_id
    url = f"/v1/datasets/{dataset_id}/blobs/base"
    whole = fclient.get(url)
    r = fclient.get(url, headers=[(b"Range", header)])
    assert r.status_code == 200 and r.content == whole.content, r.text[:200]


@pytest.mark.parametrize("offset", ["99999999999999999999", str(1 << 63), "-1", "x"])
def test_a_list_offset_out_of_range_is_a_422_json(fclient: httpx.Client, offset: str):
    r = fclient.get(f"/v1/datasets?offset={offset}")
    assert is_json_error(r, 422, 423), (r.status_code, r.text[:200])


def test_a_container_truncated_while_served_is_a_500_and_the_server_lives(
    faulty: Server, fclient: httpx.Client, tmp_path: Path
):
    dataset_id = new_dataset(fclient, tmp_path, 2)
    url = f"/v1/datasets/{dataset_id}/blobs/coeffs0"
    hot = fclient.get(url, headers={"Range": "bytes=0-99"})
    assert hot.status_code == 206  # open (memory-mapped) in the server now
    path = stored(faulty, fclient, dataset_id)
    os.truncate(path, path.stat().st_size // 2)
    for headers in ({"Range": "bytes=0-99"}, {}, {"Accept-Encoding": "gzip"}):
        r = fclient.get(url, headers=headers)
        assert is_json_error(r, 500, 600), (r.status_code, r.text[:200])
    plan = fclient.get(f"/v1/datasets/{dataset_id}/plan?level=1")
    assert is_json_error(plan, 500, 600), (plan.status_code, plan.text[:200])
    assert faulty.process is not None and faulty.process.poll() is None
    assert fclient.get("/v1/health").status_code == 200
    assert "changed on disk" in faulty.log.read_text(errors="replace")


@pytest.mark.parametrize("served_first", [True, False], ids=["hot", "cold"])
def test_a_blob_corrupted_on_disk_is_refused_with_a_500(
    faulty: Server, fclient: httpx.Client, tmp_path: Path, served_first: bool
):
    rng = np.random.default_rng(3 + served_first)
    dataset_id = encode_file(
        fclient, npy_bytes(rng.random((96, 80)).astype(np.float32)), f"c{served_first}.npy"
    )
    info = fclient.get(f"/v1/datasets/{dataset_id}").json()
    name = max(info["manifest"]["blobs"], key=lambda n: info["manifest"]["blobs"][n]["nbytes"])
    spec = info["manifest"]["blobs"][name]
    url = f"/v1/datasets/{dataset_id}/blobs/{name}"
    if served_first:
        good = fclient.get(url)
        assert good.status_code == 200
        assert hashlib.sha256(good.content).hexdigest() == spec["sha256"]
    path = stored(faulty, fclient, dataset_id)
    with open(path, "r+b") as f:  # flip 64 bytes inside the blob
        at = spec["offset"] + spec["nbytes"] // 2 - 32
        f.seek(at)
        flipped = bytes(b ^ 0xFF for b in f.read(64))
        f.seek(at)
        f.write(flipped)
    middle = at - spec["offset"]  # a Range over the flipped bytes
    for headers in ({}, {"Range": f"bytes={middle}-{middle + 99}"}, {"Accept-Encoding": "gzip"}):
        r = fclient.get(url, headers=headers)
        assert is_json_error(r, 500, 600), (r.status_code, r.headers.get("etag"))
        assert flipped not in r.content
    assert fclient.get("/v1/health").status_code == 200
    assert f"blob {name} page" in faulty.log.read_text(errors="replace")


def _pages_of_largest_blob(client: httpx.Client, dataset_id: str) -> tuple[str, dict, int]:
    m = client.get(f"/v1/datasets/{dataset_id}").json()["manifest"]
    name = max(m["blobs"], key=lambda n: m["blobs"][n]["nbytes"])
    return name, m["blobs"][name], m["page_size"]


def test_a_corrupt_page_refuses_the_requests_that_cover_it_only(
    faulty: Server, fclient: httpx.Client, tmp_path: Path
):
    """D6 per page (format version 4): one byte changed on disk in page k of a blob; a
    request covering page k is a 500 JSON (the byte never sent, one log line however many
    requests), one covering only other pages is a 206 whose bytes match their digests."""
    from wavetex.encoder.container import BlobSpec

    dataset_id = new_dataset(fclient, tmp_path, 5)
    name, spec, ps = _pages_of_largest_blob(fclient, dataset_id)
    pages = -(-spec["nbytes"] // ps)
    assert pages >= 3, (spec["nbytes"], ps)
    url = f"/v1/datasets/{dataset_id}/blobs/{name}"
    k = pages // 2
    path = stored(faulty, fclient, dataset_id)
    with open(path, "r+b") as f:
        f.seek(spec["offset"] + k * ps + 7)
        byte = f.read(1)
        f.seek(spec["offset"] + k * ps + 7)
        f.write(bytes([byte[0] ^ 0x5A]))
    covering = [
        {"Range": f"bytes={k * ps}-{k * ps + 10}"},
        {"Range": f"bytes={(k - 1) * ps}-{k * ps}"},  # ends on page k's first byte
        {},
        {"Accept-Encoding": "gzip"},
    ]
    for headers in covering * 2:
        r = fclient.get(url, headers=headers)
        assert is_json_error(r, 500, 600), (headers, r.status_code)
    check = BlobSpec(**{**spec, "level_ranges": ()})
    for first, last in ((0, k), (k + 1, pages)):  # every page but k, as two ranges
        lo, hi = first * ps, min(last * ps, spec["nbytes"])
        r = fclient.get(url, headers={"Range": f"bytes={lo}-{hi - 1}"})
        assert r.status_code == 206 and len(r.content) == hi - lo, (first, r.status_code)
        assert check.check_pages(first, r.content, ps) is None
    log = faulty.log.read_text(errors="replace")
    assert log.count(f"blob {name} page {k} is corrupt") == 1, log[-2000:]
    assert fclient.get("/v1/health").status_code == 200


def test_a_version_3_blob_is_still_checked_whole(
    faulty: Server, fclient: httpx.Client, tmp_path: Path
):
    """Without page digests (version 3) a blob is checked against its sha256 before its
    first byte is served: a Range far from the damage is refused too."""
    from tests.client.test_untrusted_server import _legacy

    dataset_id = new_dataset(fclient, tmp_path, 6)
    raw = stored(faulty, fclient, dataset_id).read_bytes()
    legacy_id = encode_file(fclient, _legacy(raw), "v3.wct")
    info = fclient.get(f"/v1/datasets/{legacy_id}").json()["manifest"]
    assert info["version"] == 3 and "page_size" not in info
    name = max(info["blobs"], key=lambda n: info["blobs"][n]["nbytes"])
    spec = info["blobs"][name]
    path = stored(faulty, fclient, legacy_id)
    with open(path, "r+b") as f:
        f.seek(spec["offset"] + spec["nbytes"] - 1)
        byte = f.read(1)
        f.seek(spec["offset"] + spec["nbytes"] - 1)
        f.write(bytes([byte[0] ^ 1]))
    r = fclient.get(f"/v1/datasets/{legacy_id}/blobs/{name}", headers={"Range": "bytes=0-9"})
    assert is_json_error(r, 500, 600), r.status_code
    assert "sha256 mismatch" in faulty.log.read_text(errors="replace")


def test_the_fast_path_never_reads_to_check(tmp_path: Path):
    """The event loop's answers (answer_blob with check=False) are made only from bytes
    already checked: a cold page raises NotVerified (the route then checks it in a worker
    thread), a checked one is answered."""
    import mmap

    from tests.encoder.strategies import make_data
    from wavetex.encoder.container import Container
    from wavetex.encoder.encoding import EncodeOptions, encode
    from wavetex.server.blobs import (
        BlobRequest,
        CompressedAnswers,
        NotVerified,
        Served,
        answer_blob,
        file_identity,
    )

    path = tmp_path / "x.wct"
    encode(make_data((64, 64), 3, "uint8", "noise", 3), EncodeOptions(quant="u8")).write(path)
    f = open(path, "rb")
    try:
        served = Served(
            Container.from_buffer(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ), path),
            f,
            file_identity(f),
            compressed=CompressedAnswers(),
        )
        name = max(served.manifest.blobs, key=lambda n: served.manifest.blobs[n].nbytes)
        ranged = BlobRequest(range="bytes=0-99")
        with pytest.raises(NotVerified):
            answer_blob(served, name, ranged, check=False)
        assert answer_blob(served, name, ranged).status == 206  # checks page 0
        assert answer_blob(served, name, ranged, check=False).status == 206
        with pytest.raises(NotVerified):  # the rest of the blob is still cold
            answer_blob(served, name, BlobRequest(), check=False)
        zipped = BlobRequest(accept_encoding="gzip")
        assert answer_blob(served, name, BlobRequest()).status == 200  # checks every page
        with pytest.raises(NotVerified):  # checked, but not compressed yet
            answer_blob(served, name, zipped, check=False)
        assert isinstance(answer_blob(served, name, zipped).body, bytes)  # compressed, kept
        assert isinstance(answer_blob(served, name, zipped, check=False).body, bytes)
    finally:
        f.close()


def test_head_answers_every_get_route_with_the_get_headers_and_no_body(
    fclient: httpx.Client, good_id: str
):
    job_id = "0" * 32  # no such job: the 404 of both
    urls = [
        "/v1/health",
        "/v1/datasets",
        f"/v1/datasets/{good_id}",
        f"/v1/datasets/{good_id}/blobs/base",
        f"/v1/datasets/{good_id}/blobs/base?levels=0",
        f"/v1/datasets/{good_id}/plan?level=0",
        f"/v1/jobs/{job_id}",
    ]
    for url in urls:
        got, head = fclient.get(url), fclient.head(url)
        assert head.status_code == got.status_code, url
        assert head.content == b"", url
        for name in ("content-type", "content-length", "etag"):
            assert head.headers.get(name) == got.headers.get(name), (url, name)
    ranged = fclient.head(f"/v1/datasets/{good_id}/blobs/base", headers={"Range": "bytes=0-9"})
    assert ranged.status_code == 206 and ranged.headers["content-length"] == "10"


@pytest.mark.parametrize(
    ("method", "path", "allow"),
    [
        ("PUT", "/v1/datasets", "GET, HEAD, POST"),
        ("PATCH", "/v1/datasets/{id}", "GET, HEAD, DELETE"),
        ("POST", "/v1/datasets/{id}/blobs/base", "GET, HEAD"),
        ("DELETE", "/v1/health", "GET, HEAD"),
        ("POST", "/v1/jobs/{id}/events", "GET, HEAD"),
    ],
)
def test_a_405_is_json_and_its_allow_lists_every_method_of_the_path(
    fclient: httpx.Client, good_id: str, method: str, path: str, allow: str
):
    r = fclient.request(method, path.format(id=good_id))
    assert is_json_error(r, 405, 406), (r.status_code, r.text[:200])
    assert r.headers["allow"] == allow
