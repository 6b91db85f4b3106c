"""Limits of a real server on the work one request may cause: plans (audit D8)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.server.conftest import Server, encode_file, npy_bytes, start_server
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
