"""The render client against a server it must not trust: a tampering proxy on 127.0.0.1
in front of a real ``wavetex serve`` rewrites plans (D10) and answers blob requests with
bodies that are too long or inflate far beyond what was asked for (D1)."""

from __future__ import annotations

import hashlib
import http.server
import json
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
        self.children = b""
        self.children_sha = ""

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
        headers = {"Accept-Encoding": "identity"}
        if "Range" in self.headers:
            headers["Range"] = self.headers["Range"]
        up = httpx.get(proxy.upstream + self.path, headers=headers, timeout=30)
        body = up.content
        if "/plan" in self.path and proxy.plan_edit is not None:
            plan = up.json()
            proxy.plan_edit(plan)
            body = json.dumps(plan).encode()
        if proxy.mode == "bad-tree":
            body = self._bad_tree(proxy, up, body)
        if proxy.mode == "endless-json" and "/blobs/" not in self.path:
            self._tampered(proxy, up.headers.get("etag", '""'), up.status_code)
            return
        if "/blobs/" in self.path and proxy.mode not in ("pass", "bad-tree"):
            self._tampered(proxy, up.headers["etag"], up.status_code)
            return
        self.send_response(up.status_code)
        for key in ("content-type", "etag", "content-range"):
            if key in up.headers:
                value = up.headers[key]
                if key == "etag" and proxy.mode == "bad-tree" and "/blobs/children" in self.path:
                    value = f'"{proxy.children_sha}"'
                self.send_header(key, value)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def _bad_tree(self, proxy: Proxy, up: httpx.Response, body: bytes) -> bytes:
        """Child words with shifted ranks, their sha256 in the manifest: consistent hashes,
        a wrong tree."""
        if "/blobs/children" in self.path:
            if "Range" in self.headers:
                a, b = self.headers["Range"].removeprefix("bytes=").split("-")
                return proxy.children[int(a) : int(b) + 1]
            return proxy.children[: len(body)]
        if "/blobs/" in self.path or "/plan" in self.path:
            return body
        raw = json.loads(body)
        raw["manifest"]["blobs"]["children"]["sha256"] = proxy.children_sha
        return json.dumps(raw).encode()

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
    """D7 for the render client: once the child words are whole (sha256 matching the
    manifest the server sent), their structure is checked as every reader checks it."""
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
    proxy.children = bad.tobytes()
    proxy.children_sha = hashlib.sha256(proxy.children).hexdigest()
    proxy.mode = "bad-tree"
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
