"""Compressed answers made once (the audit: whole prefixes compressed again on every
request): a bounded LRU per file identity, blob, prefix and coding, against a real
uvicorn process, and as a unit."""

from __future__ import annotations

import gzip
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.server.conftest import Server, encode_file, png_bytes, start_server


@pytest.fixture(scope="module")
def own(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = start_server(tmp_path_factory.mktemp("compressed") / "data")
    yield s
    s.stop()


def _raw(client: httpx.Client, url: str) -> tuple[httpx.Response, bytes]:
    """A gzip answer and its body as sent (not inflated)."""
    with client.stream("GET", url, headers={"Accept-Encoding": "gzip"}) as r:
        return r, b"".join(r.iter_raw())


def test_a_compressed_prefix_is_made_once_and_never_outlives_its_file(own: Server, tmp_path: Path):
    pixels = (np.random.default_rng(8).random((48, 64, 3)) * 255).astype(np.uint8)
    with own.client() as client:
        dataset = encode_file(client, png_bytes(tmp_path, pixels), "z.png")
        info = client.get(f"/v1/datasets/{dataset}").json()
        m = info["manifest"]
        url = f"/v1/datasets/{dataset}/blobs/coeffs0?levels={m['levels']}"
        plain = client.get(url).content
        answers = [_raw(client, url) for _ in range(3)]
    for r, body in answers:  # whole, with a length: made once, then sent as kept
        assert r.status_code == 200 and r.headers["content-encoding"] == "gzip"
        assert r.headers["content-length"] == str(len(body))
        assert gzip.decompress(body) == plain
    assert len({body for _, body in answers}) == 1
    sha = info["sha256"]
    path = own.data / "containers" / sha[:2] / f"{sha}.wct"
    spec = m["blobs"]["coeffs0"]
    with open(path, "r+b") as f:  # the file changes: a kept answer must not be sent
        f.seek(spec["offset"] + 3)
        byte = f.read(1)
        f.seek(spec["offset"] + 3)
        f.write(bytes([byte[0] ^ 0x10]))
    with own.client() as client:
        r = client.get(url, headers={"Accept-Encoding": "gzip"})
    assert r.status_code >= 500 and r.headers["content-type"].startswith("application/json")


def test_the_lru_keeps_its_budget_and_makes_each_entry_once():
    from wavetex.server.blobs import CompressedAnswers

    cache = CompressedAnswers(budget=100)
    made: list[str] = []
    start = threading.Barrier(8)

    def make() -> bytes:
        made.append("x")
        return b"a" * 40

    def ask() -> None:
        start.wait(timeout=10)
        assert cache.get_or_make(("k",), make) == b"a" * 40

    threads = [threading.Thread(target=ask) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert made == ["x"]  # eight concurrent askers, one compression
    cache.get_or_make(("j",), lambda: b"b" * 40)
    cache.get(("k",))  # k is now the most recently used
    cache.get_or_make(("i",), lambda: b"c" * 40)  # 120 > 100: j goes
    assert cache.get(("j",)) is None and cache.get(("k",)) is not None
    assert cache.size == 80
    cache.get_or_make(("big",), lambda: b"d" * 101)  # larger than the budget: not kept
    assert cache.get(("big",)) is None and cache.size == 80
