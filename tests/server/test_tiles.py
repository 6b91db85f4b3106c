"""XYZ tiles and TileJSON from a real server: the reference decoder's level values through
the display mapping, immutable answers, HEAD and 304, one-line 404/422s, and a Leaflet
page in headless Chromium that shows the tiles (its canvas readback equals the PNGs)."""

from __future__ import annotations

import io
import os
import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

import wavetex
from tests.encoder.strategies import make_data
from tests.server.conftest import Server, encode_file, npy_bytes, png_bytes
from wavetex.encoder.container import Manifest
from wavetex.encoder.display import display_for, to_pixels
from wavetex.server.tiles import TILE

ROOT = Path(__file__).resolve().parents[2]
NODE_MODULES = Path(
    os.environ.get("WAVETEX_NODE_MODULES", ROOT / ".venv" / "node" / "node_modules")
)
CHROMIUM = os.environ.get("WAVETEX_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


@pytest.fixture(scope="module")
def photo(server: Server, client: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> str:
    pixels = make_data((300, 700), 3, "uint8", "smooth", 4)
    return encode_file(client, png_bytes(tmp_path_factory.mktemp("t"), pixels), "photo.png")


@pytest.fixture(scope="module")
def dem(client: httpx.Client) -> str:
    heights = make_data((200, 330), 1, "int16", "smooth", 6)
    return encode_file(client, npy_bytes(heights[..., 0]), "dem.npy", kind="image")


def manifest_of(url: str) -> Manifest:
    container = wavetex.open(url)
    try:
        return container.manifest
    finally:
        container.close()


def expected_tile(url: str, z: int, x: int, y: int) -> np.ndarray:
    """What tile z/x/y must show: decode(level=z) cut to the tile, through the dataset's
    display (transparent past the edge)."""
    m = manifest_of(url)
    level = wavetex.decode(url, level=z)
    part = level[y * TILE : (y + 1) * TILE, x * TILE : (x + 1) * TILE]
    display = display_for(m.kind, m.source_dtype, m.stats, transform=m.transform)
    out = np.zeros((TILE, TILE, 4), np.uint8)
    out[: part.shape[0], : part.shape[1]] = to_pixels(part, display)
    return out


def pixels_of(body: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(body)).convert("RGBA"))


@pytest.mark.parametrize("which", ["photo", "dem"])
def test_tiles_are_the_decoded_level_through_the_display(server, client, request, which):
    dataset_id = request.getfixturevalue(which)
    doc = client.get(f"/v1/datasets/{dataset_id}/tiles.json")
    assert doc.status_code == 200, doc.text
    tj = doc.json()
    m = manifest_of(f"{server.url}/v1/datasets/{dataset_id}")
    assert (tj["tilejson"], tj["minzoom"], tj["maxzoom"], tj["tileSize"]) == (
        "3.0.0", 0, m.levels, TILE,
    )  # fmt: skip
    assert tj["tiles"][0] == f"{server.url}/v1/datasets/{dataset_id}/tiles/{{z}}/{{x}}/{{y}}.png"
    url = f"{server.url}/v1/datasets/{dataset_id}"
    rows, cols = m.shape
    # z 0 first: its reader, the first this dataset gets, walks no node level (z <= b)
    assert m.base_levels > 0
    zs = [(m.levels, 0, 0), (m.levels, cols // TILE, rows // TILE), (m.levels - 2, 0, 0)]
    for z, x, y in [(0, 0, 0), (m.base_levels, 0, 0), *zs]:
        r = client.get(f"/v1/datasets/{dataset_id}/tiles/{z}/{x}/{y}.png")
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        got, want = pixels_of(r.content), expected_tile(url, z, x, y)
        # sample's walk and decode's dense levels agree to float32 rounding, so a value on
        # an 8-bit rounding edge may land one step apart
        diff = np.abs(got.astype(int) - want.astype(int))
        assert diff.max() <= 1 and (diff == 0).mean() >= 0.999, (z, x, y, diff.max())
        assert (got[..., 3] == want[..., 3]).all()  # the edge: transparent exactly
    webp = client.get(f"/v1/datasets/{dataset_id}/tiles/{m.levels}/0/0.webp")
    assert webp.status_code == 200 and webp.headers["content-type"] == "image/webp"
    np.testing.assert_array_equal(
        pixels_of(webp.content),
        pixels_of(client.get(f"/v1/datasets/{dataset_id}/tiles/{m.levels}/0/0.png").content),
    )  # fmt: skip  (lossless WebP)


def test_tiles_are_immutable_with_strong_etags_head_and_304(client, photo):
    path = f"/v1/datasets/{photo}/tiles/1/0/0.png"
    r = client.get(path)
    etag = r.headers["etag"]
    assert etag.startswith('"') and r.headers["cache-control"].endswith("immutable")
    assert client.get(path, headers={"If-None-Match": etag}).status_code == 304
    head = client.head(path)
    assert head.status_code == 200 and head.headers["etag"] == etag and not head.content
    other = client.get(path, params={"window": "0,128"})
    assert other.status_code == 200 and other.headers["etag"] != etag
    assert not np.array_equal(pixels_of(other.content), pixels_of(r.content))
    cors = client.get(path, headers={"Origin": "http://viewer.example"})
    assert cors.headers["access-control-allow-origin"] in ("*", "http://viewer.example")
    assert "etag" in cors.headers["access-control-expose-headers"].lower()


def test_missing_tiles_and_bad_options_are_one_line_errors(client, photo, server):
    m = manifest_of(f"{server.url}/v1/datasets/{photo}")
    for path, status, words in [
        (f"/v1/datasets/{photo}/tiles/{m.levels + 1}/0/0.png", 404, "tiles at z 0.."),
        (f"/v1/datasets/{photo}/tiles/{m.levels}/9/0.png", 404, "has 3 x 2 tiles"),
        (f"/v1/datasets/{photo}/tiles/2/0/0.png?window=5", 422, "window"),
        (f"/v1/datasets/{'0' * 32}/tiles/0/0/0.png", 404, "dataset"),
    ]:
        r = client.get(path)
        assert r.status_code == status, (path, r.text)
        message = r.json()["error"]["message"] if status != 422 or "error" in r.json() else ""
        assert words in (message or r.text), (path, r.text)


def test_a_volume_has_no_tiles(client):
    voxels = make_data((12, 16, 20), 1, "uint8", "smooth", 8)
    volume = encode_file(client, npy_bytes(voxels[..., 0]), "vol.npy", kind="volume")
    r = client.get(f"/v1/datasets/{volume}/tiles/0/0/0.png")
    assert r.status_code == 404 and "2D datasets" in r.json()["error"]["message"]
    assert "tiles" not in client.get(f"/v1/datasets/{volume}").json()["links"]


def test_leaflet_shows_the_tiles_in_headless_chromium(server, client, photo):
    """A Leaflet page (CRS.Simple, the TileJSON's template) in Debian's Chromium loads the
    tiles of the finest level across origins; each tile drawn to a canvas in the page reads
    back equal to the PNG the server sends."""
    if not (NODE_MODULES / "leaflet" / "dist" / "leaflet.js").is_file():
        pytest.skip(f"leaflet in {NODE_MODULES} (.ci/setup installs it with npm)")
    if shutil.which(CHROMIUM) is None:
        pytest.skip(f"{CHROMIUM} (.ci/setup installs Debian's chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    tj = client.get(f"/v1/datasets/{photo}/tiles.json").json()
    m = manifest_of(f"{server.url}/v1/datasets/{photo}")
    h = m.levels
    rows, cols = m.shape
    script = """([template, zoom, rows, cols, h]) => new Promise((done, fail) => {
        const div = document.createElement('div');
        div.style = 'width: 512px; height: 256px';
        document.body.appendChild(div);
        const map = L.map(div, {crs: L.CRS.Simple, zoomControl: false, fadeAnimation: false});
        const scale = 2 ** h;  // map units: texels of level 0
        const bounds = [[-rows / scale, 0], [0, cols / scale]];
        const layer = L.tileLayer(template, {tileSize: 256, minZoom: 0, maxZoom: h,
            noWrap: true, bounds: bounds, crossOrigin: 'anonymous'});
        const errors = [];
        layer.on('tileerror', e => errors.push(e.coords));
        layer.on('load', () => {
            const out = [];
            for (const img of div.querySelectorAll('img.leaflet-tile-loaded')) {
                const c = document.createElement('canvas');
                c.width = img.naturalWidth; c.height = img.naturalHeight;
                const g = c.getContext('2d');
                g.drawImage(img, 0, 0);
                const d = g.getImageData(0, 0, c.width, c.height).data;
                out.push({src: img.src, w: c.width, data: Array.from(d)});
            }
            done({errors: errors, tiles: out});
        });
        layer.addTo(map);
        map.setView([-128 / scale, 256 / scale], zoom);  // the top left of the finest level
        setTimeout(() => fail('no load event in 30 s'), 30000);
    })"""
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            page.set_content("<!doctype html><html><body style='margin:0'></body></html>")
            page.add_style_tag(path=str(NODE_MODULES / "leaflet" / "dist" / "leaflet.css"))
            page.add_script_tag(path=str(NODE_MODULES / "leaflet" / "dist" / "leaflet.js"))
            result = page.evaluate(script, [tj["tiles"][0], h, rows, cols, h])
        finally:
            browser.close()
    assert not result["errors"], result["errors"]
    assert len(result["tiles"]) >= 2
    for t in result["tiles"]:
        assert t["src"].startswith(f"{server.url}/v1/datasets/{photo}/tiles/{h}/")
        shown = np.array(t["data"], np.uint8).reshape(t["w"], t["w"], 4)
        sent = pixels_of(httpx.get(t["src"]).content)
        # the browser keeps the PNG's 8 bits; premultiplied alpha loses colour only where
        # alpha is 0 (past the edge), so compare the opaque texels, and alpha everywhere
        opaque = sent[..., 3] == 255
        np.testing.assert_array_equal(shown[..., 3], sent[..., 3])
        np.testing.assert_array_equal(shown[opaque], sent[opaque])
