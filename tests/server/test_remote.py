"""Streaming against a real server: plans, compressed transfer, and ``wavetex render URL``
fetching only a view's bytes into its cache and rendering what the local file renders;
``wavetex upload`` and ``wavetex ls``."""

from __future__ import annotations

import gzip
import re
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.server.conftest import Server, encode_file, npy_bytes, png_bytes
from wavetex.client.api import ls_main, upload_main
from wavetex.client.cli import render_main
from wavetex.encoder.container import Container, parse_manifest
from wavetex.encoder.errors import InputError
from wavetex.encoder.plan import full_bytes, level_prefix, quad_box, region_plan


def _stored(server: Server, client: httpx.Client, dataset_id: str) -> Container:
    sha = client.get(f"/v1/datasets/{dataset_id}").json()["sha256"]
    return Container.open(server.data / "containers" / sha[:2] / f"{sha}.wct")


@pytest.fixture(scope="module")
def photo(client: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> str:
    """A 96 x 128 RGB image, smooth with noisy quarters: deep subtrees in parts."""
    y, x = np.meshgrid(np.linspace(0, 4, 96), np.linspace(0, 4, 128), indexing="ij")
    pixels = np.stack([np.sin(x + y + c) for c in range(3)], -1) * 0.4 + 0.5
    rng = np.random.default_rng(11)
    pixels[:48, :64] += 0.2 * rng.random((48, 64, 3))
    pixels[48:, 64:] += 0.2 * rng.random((48, 64, 3))
    content = png_bytes(
        tmp_path_factory.mktemp("photo"), (np.clip(pixels, 0, 1) * 255).astype(np.uint8)
    )
    return encode_file(client, content, "photo.png", target_ratio=4, base_levels=2)


def test_plan_without_a_region_is_the_level_prefix(client: httpx.Client, photo: str):
    m = parse_manifest(client.get(f"/v1/datasets/{photo}").json()["manifest"])
    for level in range(m.levels + 1):
        plan = client.get(f"/v1/datasets/{photo}/plan", params={"level": level}).json()
        prefix = level_prefix(m, level)
        assert plan["bytes"] == plan["prefix_bytes"] == prefix.nbytes
        assert plan["full_bytes"] == full_bytes(m)
        for name, blob in plan["blobs"].items():
            assert blob["size"] == prefix.blobs[name]
            assert blob["ranges"] == ([[0, blob["size"]]] if blob["size"] else [])
            assert blob["etag"] == f'"{m.blobs[name].sha256}"'


def test_plan_with_a_region_is_the_region_plan(server: Server, client: httpx.Client, photo: str):
    container = _stored(server, client, photo)
    m = container.manifest
    region = (0.1, 0.55, 0.3, 0.8)
    for level in (m.base_levels, m.levels - 1, m.levels):
        for full, gap in ((None, 4096), (m.base_levels + 1, 0)):
            params = {"level": level, "region": ",".join(map(str, region)), "gap": gap}
            if full is not None and full <= level:
                params["full"] = full
            plan = client.get(f"/v1/datasets/{photo}/plan", params=params).json()
            want = region_plan(container, level, quad_box(2, region), params.get("full"), gap)
            assert plan["bytes"] == want.nbytes < full_bytes(m)
            assert {n: [tuple(r) for r in b["ranges"]] for n, b in plan["blobs"].items()} == {
                n: want.ranges.get(n, []) for n in plan["blobs"]
            }


@pytest.mark.parametrize(
    "params",
    [
        {"level": 99},
        {"level": -1},
        {"level": 3, "region": "0,0,1"},
        {"level": 3, "region": "0,0,2,1"},
        {"level": 3, "region": "0.5,0,0.4,1"},
        {"level": 3, "region": "a,b,c,d"},
        {"level": 3, "region": "0,0,1,1", "leading": "0.5"},
        {"level": 3, "full": 2},
        {},
    ],
)
def test_bad_plans_are_422(client: httpx.Client, photo: str, params: dict):
    r = client.get(f"/v1/datasets/{photo}/plan", params=params)
    assert r.status_code == 422, r.text
    assert r.json()["error"]["message"]


@pytest.mark.parametrize("coding", ["zstd", "gzip"])
def test_whole_blobs_are_compressed_where_accepted(client: httpx.Client, photo: str, coding: str):
    import zstandard

    url = f"/v1/datasets/{photo}/blobs/coeffs0"
    plain = client.get(url)
    sha = plain.headers["etag"].strip('"')
    for params in ({}, {"levels": 4}):
        r = client.get(url, params=params, headers={"Accept-Encoding": coding})
        raw = r.content  # decoded by httpx
        assert r.status_code == 200 and r.headers["content-encoding"] == coding
        assert "Accept-Encoding" in r.headers["vary"].split(", ")  # Origin too: CORS
        assert r.headers["etag"].endswith(f'+{coding}"') and sha in r.headers["etag"]
        want = client.get(url, params=params).content
        assert raw == want  # (the size gain: wavetex.bench.service)
        again = client.get(
            url,
            params=params,
            headers={"Accept-Encoding": coding, "If-None-Match": r.headers["etag"]},
        )
        assert again.status_code == 304
    with httpx.stream("GET", f"{client.base_url}{url}", headers={"Accept-Encoding": coding}) as r:
        body = b"".join(r.iter_raw())
    decoded = (
        zstandard.ZstdDecompressor().decompressobj().decompress(body)
        if coding == "zstd"
        else gzip.decompress(body)
    )
    assert decoded == plain.content
    r = client.get(url, headers={"Accept-Encoding": coding, "Range": "bytes=0-99"})
    assert r.status_code == 206 and "content-encoding" not in r.headers and len(r.content) == 100
    r = client.get(url, headers={"Accept-Encoding": f"{coding};q=0"})
    assert "content-encoding" not in r.headers and r.content == plain.content


def _fetched(out: str) -> tuple[int, int, int]:
    """(fetched, file bytes, cached) from ``wavetex render URL``'s summary."""
    found = re.search(r"fetched (\d+) of (\d+) bytes .* (\d+) bytes from the cache", out)
    assert found, out
    return int(found[1]), int(found[2]), int(found[3])


@pytest.mark.gl
def test_render_from_the_server_fetches_the_view_and_renders_the_local_frame(
    server: Server,
    client: httpx.Client,
    photo: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    gl_session: object,
):
    monkeypatch.setenv("WAVETEX_CACHE_DIR", str(tmp_path / "cache"))
    container = _stored(server, client, photo)
    m = container.manifest
    url = f"{server.url}/v1/datasets/{photo}"
    region = "0.1,0.55,0.3,0.8"
    cases = {
        "region": ["--region", region, "--width", "52", "--height", "48", "--filter", "linear"],
        "again": ["--region", region, "--width", "52", "--height", "48", "--filter", "linear"],
        "overview": ["--width", "32"],
        "finest": [],
    }
    seen = {}
    for case, extra in cases.items():
        frames = []
        for source in (url, str(container.path)):
            out = tmp_path / f"{case}-{len(frames)}"
            args = [source, "-o", f"{out}.png", "--float", f"{out}.npy", "--frames", "1"]
            assert render_main([*args, *extra]) == 0
            frames.append(np.load(f"{out}.npy"))
            if source == url:
                seen[case] = _fetched(capsys.readouterr().out)
        assert np.array_equal(frames[0], frames[1]), case
    fetched, file_bytes, _ = seen["region"]
    assert file_bytes == container.path.stat().st_size
    level = m.levels  # 52 x 48 pixels over 25.6 x 24 texels: the finest level
    assert 0 < fetched < 0.6 * level_prefix(m, level).nbytes
    assert seen["again"][0] == 0 and seen["again"][2] > 0  # all from the cache
    assert seen["overview"][0] < level_prefix(m, m.levels).nbytes


@pytest.mark.gl
def test_terrain_from_the_server_is_the_local_terrain(
    server: Server,
    client: httpx.Client,
    photo: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    gl_session: object,
):
    monkeypatch.setenv("WAVETEX_CACHE_DIR", str(tmp_path / "cache"))
    local = _stored(server, client, photo).path
    outs = []
    for source in (f"{server.url}/v1/datasets/{photo}", str(local)):
        out = tmp_path / f"terrain-{len(outs)}.png"
        args = ["--scene", "terrain", "--width", "160", "--height", "120", "--frames", "1"]
        assert render_main([source, "-o", str(out), *args]) == 0
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    assert _fetched(capsys.readouterr().out)[0] > 0


def test_upload_and_ls_commands(
    server: Server,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
):
    path = tmp_path / "ramp.npy"
    path.write_bytes(npy_bytes(np.arange(24 * 40, dtype=np.uint16).reshape(24, 40)))
    monkeypatch.setenv("WAVETEX_SERVER", server.url)
    assert upload_main([str(path), "--lossless", "--quiet"]) == 0
    dataset_url = capsys.readouterr().out.strip()
    assert dataset_url.startswith(f"{server.url}/v1/datasets/")
    info = httpx.get(dataset_url).json()
    assert info["manifest"]["shape"] == [24, 40] and info["manifest"]["quant"] == "f32"
    assert ls_main(["--limit", "1000"]) == 0
    out = capsys.readouterr()
    assert dataset_url in out.out and "ramp" in out.out and "datasets" in out.err

    assert upload_main([str(tmp_path / "missing.npy"), "--quiet"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert upload_main([str(path), "--quiet", "--target-ratio", "-3"]) == 2
    assert "HTTP 422" in capsys.readouterr().err
    assert upload_main([str(path), "--quiet", "--server", "http://127.0.0.1:9"]) == 2
    assert "cannot reach" in capsys.readouterr().err


def test_info_and_decode_read_a_dataset_url(
    server: Server,
    client: httpx.Client,
    photo: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
):
    import json

    from wavetex.encoder.cli import decode_main, info_main
    from wavetex.encoder.decoder import decode

    monkeypatch.setenv("WAVETEX_CACHE_DIR", str(tmp_path / "cache"))
    url = f"{server.url}/v1/datasets/{photo}"
    local = _stored(server, client, photo)
    assert info_main([url, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["node_count"] == local.manifest.node_count
    out = tmp_path / "photo.npy"
    assert decode_main([url, "-o", str(out), "--level", "5"]) == 0
    np.testing.assert_array_equal(np.load(out), decode(local, 5))


def test_upload_takes_the_encode_input_syntax(
    server: Server,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
):
    from tests.encoder.test_readers import dense_weights, write_nbrdf_zip

    path = write_nbrdf_zip(
        tmp_path / "toy_nbrdf.zip", {"a": dense_weights(1), "b": dense_weights(2)}
    )
    monkeypatch.setenv("WAVETEX_SERVER", server.url)
    assert upload_main([f"{path}#b", "--quiet", "--target-ratio", "50"]) == 0
    info = httpx.get(capsys.readouterr().out.strip()).json()
    assert info["manifest"]["extra"]["material"] == "b"  # not the first material, "a"
    assert upload_main([f"{path}#b", "--material", "a", "--quiet"]) == 2
    assert "contradicts" in capsys.readouterr().err
    assert upload_main(["analytic:ward", "--quiet"]) == 2
    assert "no file to upload" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit:  # a usage error, as argparse reports it
        upload_main([str(path), "--lossless", "--target-ratio", "3"])
    assert exit.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("wavetex: error: upload: ") and "\n" not in err


def test_ls_shows_shape_and_stats_and_prints_json(
    server: Server,
    client: httpx.Client,
    photo: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
):
    import json

    monkeypatch.setenv("WAVETEX_SERVER", server.url)
    stats = client.get(f"/v1/datasets/{photo}").json()["stats"]
    assert ls_main(["--limit", "1000", "--json"]) == 0
    page = json.loads(capsys.readouterr().out)
    record = next(r for r in page["items"] if r["url"].endswith(photo))
    assert record["shape"] == [96, 128] and record["channels"] == 3
    assert record["ratio"] == pytest.approx(stats["ratio"]) and record["psnr"] == stats["psnr"]
    assert page["total"] >= len(page["items"]) >= 1
    assert ls_main(["--limit", "1000"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.split()[0].endswith(photo))
    assert "image 96x128x3" in line and "nan" not in line and "x?" not in line


def test_a_failed_open_closes_its_connection(server: Server, monkeypatch: pytest.MonkeyPatch):
    """A 404 (or any failure) in RemoteContainer.open is a user error and leaks no client."""
    from wavetex.client.remote import RemoteContainer

    clients: list[httpx.Client] = []
    real = httpx.Client

    def recording(*args: Any, **kwargs: Any) -> httpx.Client:
        clients.append(real(*args, **kwargs))
        return clients[-1]

    monkeypatch.setattr(httpx, "Client", recording)
    with pytest.raises(InputError, match="HTTP 404"):
        RemoteContainer.open(f"{server.url}/v1/datasets/{'0' * 32}")
    assert len(clients) == 1 and clients[0].is_closed


def test_the_public_decode_and_sample_of_a_url_close_their_connection(
    server: Server, photo: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
):
    """``wavetex.decode(URL)`` and ``wavetex.sample(URL, ...)`` open a remote container and
    close it when done (a leaked client is a ResourceWarning at garbage collection)."""
    import wavetex

    clients: list[httpx.Client] = []
    real = httpx.Client

    def recording(*args: Any, **kwargs: Any) -> httpx.Client:
        clients.append(real(*args, **kwargs))
        return clients[-1]

    monkeypatch.setenv("WAVETEX_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(httpx, "Client", recording)
    url = f"{server.url}/v1/datasets/{photo}"
    image = wavetex.decode(url, level=2)
    values = wavetex.sample(url, [[0.5, 0.5]], level=2)
    assert image.ndim == 3 and values.shape == (1, image.shape[-1])
    assert len(clients) == 2 and all(c.is_closed for c in clients)
