"""The WebGL2 viewer in headless Chromium against a real server: for an image, a DEM, a
volume slice and a 4D table, the converged canvas (read back in the page) equals the EGL
render of the same view by ``wavetex render`` within 1 level of 8 bits per channel on at
least 99.9% of pixels, and the page fetches what the Python client uploads (the level
prefix) within 10%."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from tests.encoder.strategies import make_data
from tests.server.conftest import Server, encode_file, npy_bytes, png_bytes
from tests.server.test_tiles import CHROMIUM, CHROMIUM_ARGS

FRAME = (160, 96)  # canvas and render size (width, height)


def render(url: str, out: Path, **options: object) -> np.ndarray:
    """``wavetex render URL --scene quad`` (default size :data:`FRAME`): the PNG's RGBA."""
    options = {"width": FRAME[0], "height": FRAME[1], **options}
    args: list[object] = ["--frames", 1]
    for key, value in options.items():
        args += [f"--{key}", value]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    cmd = [sys.executable, "-m", "wavetex.encoder", "render", url, "-o", out, *args]
    done = subprocess.run(
        [str(c) for c in cmd], capture_output=True, text=True, timeout=300, env=env
    )
    assert done.returncode == 0, done.stderr
    return np.asarray(Image.open(out).convert("RGBA"))


def prefix_bytes(client: httpx.Client, dataset_id: str, level: int) -> int:
    doc = client.get(f"/v1/datasets/{dataset_id}/viewer.json").json()
    return sum(doc["prefix"][level].values())


@pytest.fixture(scope="module")
def browser():
    if shutil.which(CHROMIUM) is None:
        pytest.skip(f"{CHROMIUM} (.ci/setup installs Debian's chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=CHROMIUM,
            args=[*CHROMIUM_ARGS, "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
        )
        yield b
        b.close()


def view(
    browser, url: str, query: str = "", size: tuple[int, int] = FRAME
) -> tuple[np.ndarray, dict]:
    """Open the viewer page, wait for convergence: (canvas RGBA, the viewer's state)."""
    page = browser.new_page()
    try:
        page.goto(f"{url}/view?width={size[0]}&height={size[1]}{query}")
        page.wait_for_function(
            "() => window.wavetexError || (window.wavetex && window.wavetex.state.converged)",
            timeout=120_000,
        )
        error = page.evaluate("() => window.wavetexError || null")
        assert error is None, error
        state = page.evaluate("() => window.wavetex.state")
        flat = page.evaluate("() => Array.from(window.wavetex.pixels())")
    finally:
        page.close()
    return np.array(flat, np.uint8).reshape(size[1], size[0], 4), state


def assert_close(shown: np.ndarray, rendered: np.ndarray) -> None:
    """Equal within 1 level of 8 bits on at least 99.9% of pixels (the GPU and SwiftShader
    round float32 differently at texel and 8-bit edges; anything else is a bug)."""
    diff = np.abs(shown.astype(int) - rendered.astype(int)).max(axis=-1)
    within = (diff <= 1).mean()
    assert within >= 0.999, (within, diff.max(), np.argwhere(diff > 1)[:5])


CASES = {
    "image": lambda tmp: (png_bytes(tmp, make_data((240, 400), 3, "uint8", "smooth", 2)),
                          "photo.png", {}, {}),
    "dem": lambda tmp: (npy_bytes(make_data((150, 260), 1, "int16", "smooth", 3)[..., 0]),
                        "dem.npy", {"kind": "image"}, {}),
    "volume": lambda tmp: (npy_bytes(make_data((40, 48, 64), 1, "uint8", "smooth", 4)[..., 0]),
                           "ct.npy", {"kind": "volume"}, {"leading": "0.4"}),
    # format 5: the finest two node levels at 4 bits (the wt_fine textures)
    "image-fine": lambda tmp: (png_bytes(tmp, make_data((96, 160), 3, "uint8", "noise", 6)),
                               "fine.png", {"target_ratio": 6, "fine_levels": 2}, {}),
    "volume-fine": lambda tmp: (npy_bytes(make_data((40, 96, 160), 1, "uint8", "noise", 7)[..., 0]),
                                "fine.npy", {"kind": "volume", "target_ratio": 4, "fine_levels": 1},
                                {"leading": "0.4"}),
    "table4d": lambda tmp: (npy_bytes(make_data((6, 8, 24, 40), 1, "float32", "smooth", 5)[..., 0]),
                            "brdf.npy", {}, {"leading": "0.5,0.3"}),
}  # fmt: skip


@pytest.mark.parametrize("kind", list(CASES))
def test_the_viewer_draws_what_wavetex_render_draws(
    server: Server, client, browser, tmp_path, kind
):
    content, filename, params, view_options = CASES[kind](tmp_path)
    dataset_id = encode_file(client, content, filename, **params)
    url = f"{server.url}/v1/datasets/{dataset_id}"
    rendered = render(url, tmp_path / "ref.png", **view_options)
    query = "".join(f"&{k}={v}" for k, v in view_options.items())
    shown, state = view(browser, url, query)
    assert_close(shown, rendered)
    m = client.get(f"/v1/datasets/{dataset_id}").json()["manifest"]
    if m["fine_levels"]:  # the view walks the 4-bit levels (the page's wt_fine textures)
        assert state["level"] == m["levels"], (state, m["levels"])
    # the page fetched the level prefix it shows, what the Python client uploads, within
    # 10% (the coarse levels it drew first are fetched twice)
    want = prefix_bytes(client, dataset_id, state["level"])
    assert want <= state["fetched"] <= 1.1 * want, (state, want)


def test_the_dataset_answer_and_the_index_link_the_viewer(server: Server, client, browser):
    dataset_id = encode_file(
        client, npy_bytes(make_data((20, 30), 1, "uint8", "smooth", 9)[..., 0]), "small.npy"
    )
    links = client.get(f"/v1/datasets/{dataset_id}").json()["links"]
    assert links["view"] == f"/v1/datasets/{dataset_id}/view"
    page = browser.new_page()
    try:
        page.goto(f"{server.url}/v1/viewer/")
        page.wait_for_selector(f"a[href='../datasets/{dataset_id}/view']", timeout=30_000)
    finally:
        page.close()
    assert client.get("/v1/viewer/nothing.js").status_code == 404
    js = client.get("/v1/viewer/viewer.js")
    assert js.status_code == 200 and js.headers["content-type"].startswith("text/javascript")


@pytest.mark.data
def test_the_viewer_on_a_real_photo_and_its_screenshot(
    server: Server, client, browser, tmp_path, shared_data
):
    """The aerial photo of ../shared/data (a 512 x 384 crop, read by OpenImageIO), drawn
    by the viewer as by ``wavetex render``; the page's screenshot is what README shows
    (``WAVETEX_VIEWER_SCREENSHOT=docs/images/viewer.png`` writes it there)."""
    import OpenImageIO as oiio

    source = oiio.ImageInput.open(str(shared_data / "aerial" / "IMG_2168.JPG"))
    pixels = source.read_image(oiio.UINT8)
    source.close()
    crop = np.ascontiguousarray(pixels[1200:1584, 1600:2112, :3])  # under the 1 MB upload limit
    dataset_id = encode_file(client, png_bytes(tmp_path, crop), "IMG_2168-crop.png")
    url = f"{server.url}/v1/datasets/{dataset_id}"
    size = (512, 384)
    rendered = render(url, tmp_path / "ref.png", width=size[0], height=size[1])
    page = browser.new_page(viewport={"width": size[0], "height": size[1] + 30})
    try:
        page.goto(f"{url}/view?width={size[0]}&height={size[1]}")
        page.wait_for_function("() => window.wavetex && window.wavetex.state.converged")
        flat = page.evaluate("() => Array.from(window.wavetex.pixels())")
        shot = tmp_path / "viewer.png"
        page.screenshot(path=str(shot))
    finally:
        page.close()
    shown = np.array(flat, np.uint8).reshape(size[1], size[0], 4)
    assert_close(shown, rendered)
    assert shown[..., :3].std() > 20  # a photo, not a flat or empty canvas
    target = os.environ.get("WAVETEX_VIEWER_SCREENSHOT")
    if target:
        shutil.copyfile(shot, target)


def test_the_viewer_caps_the_level_where_textures_exceed_webgl(monkeypatch):
    """Node textures with more rows than WebGL allows: the document names the finest level
    whose prefix fits (the page shows no finer), every prefix of it within the limit."""
    from wavetex.encoder.encoding import EncodeOptions, encode
    from wavetex.server import viewer

    m = encode(make_data((64, 96), 3, "uint8", "noise", 1), EncodeOptions(threshold=0.0),
               kind="image").manifest  # fmt: skip
    assert viewer.viewer_document(m, "nearest", None, None)["max_level"] == m.levels
    limit = 4
    monkeypatch.setattr(viewer, "WEBGL_MAX_TEXTURE", limit)
    doc = viewer.viewer_document(m, "nearest", None, None)
    top = doc["max_level"]
    assert m.base_levels <= top < m.levels
    rows = {n: b // m.blobs[n].row_bytes for n, b in doc["prefix"][top].items() if n != "base"}
    assert max(rows.values()) <= limit
    finer = doc["prefix"][top + 1]
    assert any(b // m.blobs[n].row_bytes > limit for n, b in finer.items() if n != "base")


def test_a_close_up_fetches_only_its_region_plan(server: Server, client, browser, tmp_path):
    """A region of a sixteenth of the image: the page fetches the plan's node runs by Range
    (far less than the level prefix) and draws what ``wavetex render --region`` draws."""
    pixels = make_data((384, 640), 3, "uint8", "noise", 12)  # fine levels hold the bytes
    dataset_id = encode_file(client, png_bytes(tmp_path, pixels), "big.png")
    url = f"{server.url}/v1/datasets/{dataset_id}"
    region = "0.5,0.25,0.75,0.5"
    rendered = render(url, tmp_path / "ref.png", region=region)
    shown, state = view(browser, url, f"&region={region}")
    assert_close(shown, rendered)
    prefix = prefix_bytes(client, dataset_id, state["level"])
    plan = client.get(
        f"/v1/datasets/{dataset_id}/plan", params={"level": state["level"], "region": region}
    ).json()
    assert state["fetched"] <= 0.5 * prefix, (state, prefix)
    assert state["fetched"] <= 1.1 * plan["bytes"] + prefix_bytes(
        client, dataset_id, state["level"] - 3
    ), (state, plan["bytes"])
