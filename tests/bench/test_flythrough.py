"""The fly-through benchmark's quick version: a paged zoom from the whole image to single
texels from a real loopback server, every frame converged within the budget, checked
frames equal to the unpaged render."""

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np
import pytest

from wavetex.bench.flythrough import cold_close_up, fly, summary, table
from wavetex.bench.stream import upload
from wavetex.client.api import LocalServer
from wavetex.encoder.encoding import EncodeOptions, encode


@pytest.mark.gl
def test_quick_flythrough(gl: object, tmp_path: Path):
    data = np.random.default_rng(2).random((256, 256, 3)).astype(np.float32)
    path = tmp_path / "noise.wct"
    encode(data, EncodeOptions(threshold=0.02, quant="f16", base_levels=3)).write(str(path))
    from wavetex.encoder.container import Container

    local = Container.open(str(path))
    budget = 192 << 10  # below the level prefix (~0.4 MB): paged, and evicting
    with (
        LocalServer(tmp_path / "server").start() as server,
        httpx.Client(base_url=server.url, timeout=60) as http,
    ):
        url = f"{server.url}/v1/datasets/{upload(http, path)}"
        rows = fly("noise", local, url, (64, 48), 6, budget, 64, tmp_path / "cache")
        cold = cold_close_up(local, url, (64, 48), budget, 64, tmp_path / "cold")
    assert [r["frame"] for r in rows] == list(range(6))
    assert all(r["converged"] and r["resident_bytes"] <= budget for r in rows)
    assert rows[0]["level"] < rows[-1]["level"] == local.manifest.levels
    assert rows[0]["fetched_bytes"] > 0 and rows[0]["requests"] > 0
    base = local.manifest.blobs["base"].nbytes  # fetched when the paged textures are made
    assert rows[0]["open_fetched_bytes"] == base and "open_fetched_bytes" not in rows[1]
    s = summary(rows, budget)
    assert s["matches_unpaged"] and s["all_converged"] and s["frames"] == 6
    assert cold["fetched_bytes"] > cold["base_fetched_bytes"] == base
    assert cold["resident_page_bytes"] > 0
    assert s["fetched_bytes"] == base + sum(r["fetched_bytes"] for r in rows)
    s["cold_close_up"] = cold
    assert table([s]).count("\n") == 3
