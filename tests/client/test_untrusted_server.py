"""The render client against a server it must not trust: a tampering proxy on 127.0.0.1
in front of a real ``wavetex serve`` rewrites plans (D10), answers blob requests with
bodies that are too long or inflate far beyond what was asked for (D1), and changes blob
bytes, with or without a manifest forged to match them (D2: nothing unverified enters
the cache, and the cache entry is keyed by what was verified)."""

from __future__ import annotations

import hashlib
import http.server
import json
import struct
import threading
import tracemalloc
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.encoder.strategies import make_data
from tests.server.conftest import Server, encode_file, start_server
from wavetex.client.remote import RemoteContainer
from wavetex.encoder.cli import main as wavetex_main
from wavetex.encoder.container import HEADER, Container, manifest_sha256, page_digests
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.errors import ContainerError, InputError
from wavetex.encoder.plan import View

BOMB_INPUT = 2 << 30  # the gzip body inflates to 2 GiB (about 2 MB on the wire)


class Proxy(http.server.ThreadingHTTPServer):
    """Forwards GETs to ``upstream``; ``mode`` says what to tamper with."""

    daemon_threads = True

    def __init__(self, upstream: str) -> None:
        super().__init__(("127.0.0.1", 0), Handler)
        self.upstream = upstream
        self.mode = "pass"
        self.plan_edit: Any = None
        self.served = 0  # body bytes written by the tampering answers
        self.bomb = b""
        self.forged: dict[str, bytes] = {}  # mode "forge": blob -> bytes served instead
        self.claim: str | None = None  # a manifest sha256 the dataset answer claims
        self.busy = 0  # plan requests still to answer 503 with Retry-After: 0
        self.plans = 0  # plan requests seen

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"


class Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server: Proxy

    def log_message(self, *args: object) -> None:
        pass

    def do_GET(self) -> None:
        proxy = self.server
        if "/plan" in self.path:
            proxy.plans += 1
            if proxy.busy > 0:  # as a server at WAVETEX_MAX_PLANS answers
                proxy.busy -= 1
                busy = b'{"error": {"type": "ServiceBusy", "message": "every plan slot is taken"}}'
                self.send_response(503)
                self.send_header("Retry-After", "0")
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(busy)))
                self.end_headers()
                self.wfile.write(busy)
                return
        headers = {"Accept-Encoding": "identity"}
        if "Range" in self.headers:
            headers["Range"] = self.headers["Range"]
        up = httpx.get(proxy.upstream + self.path, headers=headers, timeout=30)
        body = up.content
        if "/plan" in self.path and proxy.plan_edit is not None:
            plan = up.json()
            proxy.plan_edit(plan)
            body = json.dumps(plan).encode()
        etag = up.headers.get("etag")
        if proxy.mode == "forge":
            body, etag = self._forged(proxy, body, etag)
        if proxy.mode == "flip" and "/blobs/" in self.path and body:
            body = bytes([body[0] ^ 1]) + body[1:]  # one bit of every blob answer
        if proxy.mode == "endless-json" and "/blobs/" not in self.path:
            self._tampered(proxy, up.headers.get("etag", '""'), up.status_code)
            return
        if "/blobs/" in self.path and proxy.mode not in ("pass", "forge", "flip"):
            self._tampered(proxy, up.headers["etag"], up.status_code)
            return
        self.send_response(up.status_code)
        for key in ("content-type", "content-range"):
            if key in up.headers:
                self.send_header(key, up.headers[key])
        if etag is not None:
            self.send_header("ETag", etag)
        if proxy.claim is not None and "/blobs/" not in self.path:
            self.send_header("X-Wavetex-Manifest-Sha256", proxy.claim)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def _forged(self, proxy: Proxy, body: bytes, etag: str | None) -> tuple[bytes, str | None]:
        """The forged blobs' bytes (a prefix or a Range of them) under their own sha256,
        and a manifest naming their sha256 and page digests: consistent hashes, other
        data."""
        name = self.path.split("/blobs/")[1].split("?")[0] if "/blobs/" in self.path else None
        if name in proxy.forged:
            forged = proxy.forged[name]
            sha = hashlib.sha256(forged).hexdigest()
            if "Range" in self.headers:
                a, b = self.headers["Range"].removeprefix("bytes=").split("-")
                body = forged[int(a) : int(b) + 1]
            else:
                body = forged[: len(body)]
            return body, f'"{sha}{(etag or chr(34))[65:]}'
        if name is not None or "/plan" in self.path:
            return body, etag
        raw = json.loads(body)
        m = raw["manifest"]
        for blob, forged in proxy.forged.items():
            spec = m["blobs"][blob]
            spec["sha256"] = hashlib.sha256(forged).hexdigest()
            spec["pages"] = page_digests(forged, m["page_size"])
        return json.dumps(raw).encode(), etag

    def _tampered(self, proxy: Proxy, etag: str, status: int) -> None:
        self.send_response(status)
        self.send_header("ETag", etag)
        self.send_header("Connection", "close")
        if proxy.mode == "bomb":  # gzip, chunked: no length to refuse it by
            self.send_header("Content-Encoding", "gzip")
            chunks: Iterator[bytes] = (
                proxy.bomb[i : i + 65536] for i in range(0, len(proxy.bomb), 65536)
            )
        elif proxy.mode in ("endless", "endless-json"):  # chunked, far longer than asked
            chunks = (bytes(65536) for _ in range(3200))  # 200 MiB
        else:  # "long-length": announces 1 TB
            self.send_header("Content-Length", str(10**12))
            chunks = (bytes(65536) for _ in range(3200))
        if proxy.mode != "long-length":
            self.send_header("Transfer-Encoding", "chunked")
        self.end_headers()
        try:
            for chunk in chunks:
                if proxy.mode == "long-length":
                    self.wfile.write(chunk)
                else:
                    self.wfile.write(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                proxy.served += len(chunk)
            if proxy.mode != "long-length":
                self.wfile.write(b"0\r\n\r\n")
        except (BrokenPipeError, ConnectionResetError):
            pass


@pytest.fixture(scope="module")
def upstream(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, str]]:
    server = start_server(tmp_path_factory.mktemp("serve") / "data")
    data = make_data((96, 128), 3, "uint8", "smooth", 7)
    path = tmp_path_factory.mktemp("wct") / "photo.wct"
    encode(data, EncodeOptions(target_psnr=45, quant="u8", base_levels=2)).write(str(path))
    with server.client() as client:
        dataset = encode_file(client, path.read_bytes(), "photo.wct")
    yield server, dataset
    server.stop()


@pytest.fixture
def proxy(upstream: tuple[Server, str]) -> Iterator[Proxy]:
    p = Proxy(upstream[0].url)
    thread = threading.Thread(target=p.serve_forever, daemon=True)
    thread.start()
    yield p
    p.shutdown()
    p.server_close()


def _open(proxy: Proxy, upstream: tuple[Server, str], cache: Path) -> RemoteContainer:
    return RemoteContainer.open(f"{proxy.url}/v1/datasets/{upstream[1]}", cache)


def _cache_bytes(cache: Path) -> int:
    return sum(p.stat().st_size for p in cache.rglob("*") if p.is_file())


REGION = View(region=(0.0, 0.0, 0.4, 0.4))


def test_the_untampered_proxy_renders(proxy, upstream, tmp_path):
    c = _open(proxy, upstream, tmp_path)
    try:
        c.require(c.manifest.levels, REGION)
        assert c.stats.requests > 0
    finally:
        c.close()


def test_an_endless_json_answer_is_refused(proxy, upstream, tmp_path, monkeypatch):
    """D1: the dataset's (manifest) answer is read streaming, under a cap, too."""
    monkeypatch.setattr("wavetex.client.remote.MAX_JSON_BYTES", 1 << 20)
    proxy.mode = "endless-json"
    with pytest.raises(InputError, match="longer than"):
        _open(proxy, upstream, tmp_path)
    assert proxy.served < 64 << 20


def test_a_served_tree_with_wrong_ranks_is_refused(proxy, upstream, tmp_path):
    """D7 for the render client: once the child words are whole (sha256 and page digests
    matching the manifest the server sent), their structure is checked as every reader
    checks it."""
    base = f"{upstream[0].url}/v1/datasets/{upstream[1]}"
    manifest = httpx.get(base).json()["manifest"]
    words = np.frombuffer(
        httpx.get(f"{base}/blobs/children", headers={"Accept-Encoding": "identity"}).content,
        "<u4",
    ).reshape(-1, 2)
    n = -(-manifest["inner_node_count"] // 32)
    assert n >= 2
    bad = words.copy()
    bad[1:n, 1] += 3
    proxy.forged = {"children": bad.tobytes()}
    proxy.mode = "forge"
    c = _open(proxy, upstream, tmp_path)
    try:
        with pytest.raises(ContainerError, match="ranks") as info:
            c.require(c.manifest.levels)
        assert "\n" not in str(info.value)
    finally:
        c.close()


def _huge_end(plan: dict) -> None:
    plan["blobs"]["coeffs0"]["ranges"].append([10**13 - 10, 10**13])


def _negative(plan: dict) -> None:
    plan["blobs"]["base"]["ranges"] = [[-100, 50]]


def _dropped(plan: dict) -> None:
    for blob in plan["blobs"].values():
        blob["ranges"] = []


def _reversed(plan: dict) -> None:
    ranges = plan["blobs"]["coeffs0"]["ranges"]
    ranges.insert(0, ranges[-1])


def _too_many(plan: dict) -> None:
    plan["blobs"]["coeffs0"]["ranges"] = [[i, i + 1] for i in range(0, 2 << 21, 2)]


@pytest.mark.parametrize("edit", [_huge_end, _negative, _dropped, _reversed, _too_many])
def test_a_tampered_plan_is_refused_before_anything_is_cached(proxy, upstream, tmp_path, edit):
    """D10: each range of a plan must lie within its blob's level prefix, in order, and a
    plan that leaves out what every frame reads is refused: nothing is fetched, no cache
    file grows beyond its blob, and no frame is drawn with data missing."""
    c = _open(proxy, upstream, tmp_path)
    blob_bytes = sum(s.nbytes for s in c.manifest.blobs.values())
    proxy.plan_edit = edit
    try:
        with pytest.raises(InputError, match="plan") as info:
            c.require(c.manifest.levels, REGION)
        assert "\n" not in str(info.value)
        assert c.stats.requests == 0
    finally:
        c.close()
    assert _cache_bytes(tmp_path) <= blob_bytes + 4096 * len(c.manifest.blobs)


def test_a_busy_plan_is_asked_again_after_retry_after(proxy, upstream, tmp_path):
    """A server at its plan limit answers 503 with Retry-After: the client waits and asks
    again, a bounded number of times, then says the server is busy in one line."""
    from wavetex.client.remote import BUSY_RETRIES

    c = _open(proxy, upstream, tmp_path)
    try:
        proxy.busy = BUSY_RETRIES
        c.require(c.manifest.levels, REGION)  # the last try is answered
        assert proxy.plans == BUSY_RETRIES + 1 and c.stats.requests > 0
        proxy.busy, proxy.plans = BUSY_RETRIES + 1, 0
        with pytest.raises(InputError, match="HTTP 503 every plan slot is taken") as info:
            c.require(c.manifest.levels, View(region=(0.5, 0.5, 0.9, 0.9)))
        assert proxy.plans == BUSY_RETRIES + 1 and "\n" not in str(info.value)
    finally:
        c.close()


@pytest.mark.parametrize("mode", ["bomb", "endless", "long-length"])
def test_a_blob_answer_past_the_expected_length_is_refused(proxy, upstream, tmp_path, mode):
    """D1: bodies are read streaming with the expected length as a hard cap on the wire
    and the inflated bytes: a gzip body inflating to 2 GiB, an endless chunked body and a
    Content-Length of 1 TB all fail with one line, having read little and held little."""
    if mode == "bomb":
        z = zlib.compressobj(9, zlib.DEFLATED, 31)
        zeros = bytes(1 << 20)
        proxy.bomb = b"".join(z.compress(zeros) for _ in range(BOMB_INPUT >> 20)) + z.flush()
        assert len(proxy.bomb) < 3 << 20
    c = _open(proxy, upstream, tmp_path)
    proxy.mode = mode
    tracemalloc.start()
    try:
        with pytest.raises(InputError) as info:
            c.require(c.manifest.levels)  # the whole prefix: one GET ?levels= per blob
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
        c.close()
    message = str(info.value)
    assert "\n" not in message
    assert "expected" in message or "announces" in message, message
    assert peak < 200 << 20, peak  # far below the 2 GiB / 200 MiB / 1 TB offered
    if mode == "endless":
        assert proxy.served < 64 << 20  # it stopped reading (the rest never left)
    assert np.isfinite(peak)


def _legacy(raw: bytes) -> bytes:
    """A version 3 file of the same blobs: the manifest without page size and digests
    (space-padded to its length), the header's version and manifest hash rewritten."""
    size = struct.unpack_from("<Q", raw, 24)[0]
    m = json.loads(raw[HEADER.size : HEADER.size + size])
    m = {k: v for k, v in m.items() if k != "page_size"} | {"version": 3}
    for spec in m["blobs"].values():
        del spec["pages"]
    text = json.dumps(m, separators=(",", ":")).encode()
    text += b" " * (size - len(text))
    out = bytearray(raw)
    out[HEADER.size : HEADER.size + size] = text
    struct.pack_into("<I", out, 8, 3)
    out[32:64] = hashlib.sha256(text).digest()
    return bytes(out)


@pytest.fixture(scope="module")
def legacy(upstream: tuple[Server, str], tmp_path_factory: pytest.TempPathFactory) -> str:
    """The upstream photo as a version 3 dataset (no page digests) on the same server."""
    server, dataset = upstream
    with server.client() as client:
        return encode_file(client, _legacy(_stored(upstream).path.read_bytes()), "v3.wct")


def _stored(upstream: tuple[Server, str], dataset: str | None = None) -> Container:
    server, photo = upstream
    sha = httpx.get(f"{server.url}/v1/datasets/{dataset or photo}").json()["sha256"]
    return Container.open(server.data / "containers" / sha[:2] / f"{sha}.wct")


def _decode(
    url: str, cache: Path, out: Path, monkeypatch, capsys, *options: str
) -> tuple[int, str]:
    """``wavetex decode URL -o OUT.npy [options]`` with ``cache`` as the cache dir: (rc,
    stderr)."""
    monkeypatch.setenv("WAVETEX_CACHE_DIR", str(cache))
    capsys.readouterr()
    rc = wavetex_main(["decode", url, "-o", str(out), *options])
    return rc, capsys.readouterr().err


def _recorded(cache: Path) -> list:
    """Every range the cache's indexes record."""
    return [r for p in cache.rglob("*.json") for r in json.loads(p.read_text())]


def test_changed_blob_bytes_are_refused_and_never_cached(
    proxy, upstream, tmp_path, monkeypatch, capsys
):
    """D2, the audit's scenario: a decode through a proxy that changes a bit of every blob
    answer fails with one line naming the page, and records nothing; then the legitimate
    server with the same cache dir fetches what it needs, and the result equals a
    fresh-cache result exactly."""
    server, dataset = upstream
    cache = tmp_path / "cache"
    proxy.mode = "flip"
    rc, err = _decode(
        f"{proxy.url}/v1/datasets/{dataset}", cache, tmp_path / "p.npy", monkeypatch, capsys
    )
    assert rc == 2 and err.count("\n") == 1, err
    assert "does not match its digest" in err and "page 0" in err and proxy.url in err, err
    assert _recorded(cache) == []
    legit = f"{server.url}/v1/datasets/{dataset}"
    c = RemoteContainer.open(legit, cache)
    try:
        c.require(c.manifest.levels)
        assert c.stats.requests > 0 and c.stats.cached_bytes == 0
    finally:
        c.close()
    rc, err = _decode(legit, cache, tmp_path / "a.npy", monkeypatch, capsys)
    assert rc == 0, err
    rc, err = _decode(legit, tmp_path / "fresh", tmp_path / "b.npy", monkeypatch, capsys)
    assert rc == 0, err
    assert np.array_equal(np.load(tmp_path / "a.npy"), np.load(tmp_path / "b.npy"))


def test_a_region_fetch_checks_every_page(proxy, upstream, tmp_path):
    """D2 for Range requests: a view's ranges are widened to whole pages, each checked on
    arrival; what the legitimate server then sends equals the file's bytes."""
    server, dataset = upstream
    proxy.mode = "flip"
    c = _open(proxy, upstream, tmp_path)
    try:
        with pytest.raises(ContainerError, match="blob .* page .* does not match") as info:
            c.require(c.manifest.levels, REGION)
        assert "\n" not in str(info.value)
    finally:
        c.close()
    assert _recorded(tmp_path) == []
    stored = _stored(upstream)
    c = RemoteContainer.open(f"{server.url}/v1/datasets/{dataset}", tmp_path)
    try:
        c.require(c.manifest.levels, REGION)
        assert c.stats.requests > 0
        ps = c.manifest.page_size
        for name, cache in c.blobs.items():
            for a, b in cache.have():
                assert a % ps == 0 and (b % ps == 0 or b == cache.spec.nbytes)
                assert bytes(cache.view()[a:b]) == bytes(stored.blob_bytes(name)[a:b])
    finally:
        c.close()


def test_a_forged_manifest_lands_in_another_cache_entry(
    proxy, upstream, tmp_path, monkeypatch, capsys
):
    """D2: a proxy serving other bytes under a manifest forged to match them (sha256 and
    page digests) cannot poison the entry of the legitimate blob: the cache is keyed by
    what was verified. A pinned manifest sha256 refuses the forgery at once."""
    server, dataset = upstream
    stored = _stored(upstream)
    rng = np.random.default_rng(5)
    proxy.forged = {
        name: rng.integers(0, 256, stored.manifest.blobs[name].nbytes, np.uint8).tobytes()
        for name in stored.manifest.blobs
        if name.startswith("coeffs")
    }
    proxy.mode = "forge"
    cache = tmp_path / "cache"
    rc, err = _decode(
        f"{proxy.url}/v1/datasets/{dataset}", cache, tmp_path / "p.npy", monkeypatch, capsys
    )
    assert rc == 0, err  # consistent hashes: nothing tells this client the data is wrong
    legit = f"{server.url}/v1/datasets/{dataset}"
    c = RemoteContainer.open(legit, cache)
    try:
        assert c.manifest_sha256 == manifest_sha256(stored.manifest.to_json())
        c.require(c.manifest.levels)
        fetched = {name for name in proxy.forged if c.blobs[name].have()}
        assert c.stats.requests >= len(proxy.forged) and fetched == set(proxy.forged)
        pinned = c.manifest_sha256
    finally:
        c.close()
    rc, err = _decode(legit, cache, tmp_path / "a.npy", monkeypatch, capsys)
    assert rc == 0, err
    rc, err = _decode(legit, tmp_path / "fresh", tmp_path / "b.npy", monkeypatch, capsys)
    assert np.array_equal(np.load(tmp_path / "a.npy"), np.load(tmp_path / "b.npy"))
    assert not np.array_equal(np.load(tmp_path / "p.npy"), np.load(tmp_path / "b.npy"))
    with pytest.raises(ContainerError, match="the pinned manifest sha256") as info:
        RemoteContainer.open(f"{proxy.url}/v1/datasets/{dataset}", cache, manifest_sha256=pinned)
    assert "\n" not in str(info.value)
    forged = f"{proxy.url}/v1/datasets/{dataset}"  # the command line's pin: the same refusal
    rc, err = _decode(forged, cache, tmp_path / "q.npy", monkeypatch, capsys,
                      "--manifest-sha256", pinned)  # fmt: skip
    assert rc == 2 and "the pinned manifest sha256" in err and err.count("\n") == 1
    assert not (tmp_path / "q.npy").exists()
    rc, err = _decode(legit, cache, tmp_path / "c.npy", monkeypatch, capsys,
                      "--manifest-sha256", pinned.upper())  # fmt: skip
    assert rc == 0, err


def test_a_server_claim_of_the_manifest_sha256_is_checked(proxy, upstream, tmp_path):
    """The manifest answer's claim of its sha256 (X-Wavetex-Manifest-Sha256) must be the
    sha256 of the manifest it carries."""
    proxy.claim = "0" * 64
    with pytest.raises(ContainerError, match="server's manifest sha256"):
        _open(proxy, upstream, tmp_path)
    proxy.claim = manifest_sha256(_stored(upstream).manifest.to_json())
    _open(proxy, upstream, tmp_path).close()


def test_a_page_damaged_in_the_cache_is_fetched_again(upstream, tmp_path):
    """A cached page is checked again when a process first reads it: one changed on the
    local disk is dropped from the index and fetched again, the result the file's bytes."""
    server, dataset = upstream
    url = f"{server.url}/v1/datasets/{dataset}"
    stored = _stored(upstream)
    c = RemoteContainer.open(url, tmp_path)
    try:
        c.require(c.manifest.levels)
        cache = c.blobs["coeffs0"]
        path = cache.path
    finally:
        c.close()
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x40
    path.write_bytes(bytes(raw))
    c = RemoteContainer.open(url, tmp_path)
    try:
        c.require(c.manifest.levels)
        assert c.stats.requests == 1  # the damaged page, nothing else
        assert c.stats.fetched_bytes <= c.manifest.page_size
        assert bytes(c.blob_bytes("coeffs0")) == bytes(stored.blob_bytes("coeffs0"))
    finally:
        c.close()


def test_a_version_3_dataset_caches_only_whole_verified_blobs(proxy, upstream, legacy, tmp_path):
    """Without page digests (version 3) no partial bytes enter the shared cache: the blobs
    a view needs are fetched whole and checked against their sha256 before they are kept."""
    server, _ = upstream
    proxy.mode = "flip"
    c = RemoteContainer.open(f"{proxy.url}/v1/datasets/{legacy}", tmp_path)
    try:
        assert c.manifest.version == 3
        with pytest.raises(ContainerError, match="does not match its sha256") as info:
            c.require(c.manifest.levels, REGION)
        assert "\n" not in str(info.value)
    finally:
        c.close()
    assert _recorded(tmp_path) == []
    c = RemoteContainer.open(f"{server.url}/v1/datasets/{legacy}", tmp_path)
    try:
        c.require(c.manifest.levels, REGION)
        for name, cache in c.blobs.items():
            assert cache.have() in ([], [(0, cache.spec.nbytes)]), name
        assert c.stats.fetched_bytes == sum(
            cache.spec.nbytes for cache in c.blobs.values() if cache.have()
        )
    finally:
        c.close()


class ListHandler(http.server.BaseHTTPRequestHandler):
    """A server whose one dataset has a name with terminal escapes and spoofed lines."""

    protocol_version = "HTTP/1.1"
    NAME = "\x1b[2J\x1b[31mPWNED\n/v1/datasets/0000  fake.png  image 1x1x3\u202e\r"

    def log_message(self, *args: object) -> None:
        pass

    def do_GET(self) -> None:
        item = {"id": "ab\x1bcd", "name": self.NAME, "kind": "image\n", "file_bytes": 7}
        body = json.dumps({"items": [item], "total": 1}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


def test_ls_escapes_what_the_server_names(capsys):
    """D13: ``wavetex ls`` shows control characters of the server's names as escapes:
    one line per dataset, no terminal escape reaches the terminal."""
    from wavetex.client.api import ls_main

    fake = http.server.ThreadingHTTPServer(("127.0.0.1", 0), ListHandler)
    thread = threading.Thread(target=fake.serve_forever, daemon=True)
    thread.start()
    try:
        assert ls_main(["--server", f"http://127.0.0.1:{fake.server_address[1]}"]) == 0
    finally:
        fake.shutdown()
        fake.server_close()
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert len(lines) == 1, out
    assert not any(ord(ch) < 32 or 0x7F <= ord(ch) < 0xA0 or ch == "\u202e" for ch in out[:-1])
    assert r"\x1b[2J\x1b[31mPWNED\n/v1/datasets/0000" in lines[0]
    assert r"\u202e\r" in lines[0] and r"/v1/datasets/ab\x1bcd" in lines[0]
    assert r"image\n" in lines[0]
