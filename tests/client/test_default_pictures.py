"""No default render of any kind is near-black or washed out.

Each kind of data is rendered as a new user would, with ``wavetex render`` and no display
options: a photo, an int16 DEM (its quad and its own terrain), a uint16 CT-like volume with
12 bits used (the volume scene and a quad slice), a float HDR image with a few values in
the thousands (quad) and a BRDF table (the brdf scene). The check is on what a person
sees: the Rec. 601 luma of the 8-bit pixels of the data's part of the picture (quad: the
opaque pixels; scenes: the pixels the object covers) must spread over at least
:data:`MIN_SPREAD` of full scale between its 1st and 99th percentiles (a picture with
contrast) with its mean in :data:`MEAN_RANGE` (neither near-black nor washed out). The
check is first shown to fail on the old mappings: the int16 DEM divided by 32767, the HDR
image divided by its range without the sRGB transfer, and a blown-out render.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from tests.client.pngs import read_png
from wavetex.client.cli import render_main
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.readers import read_dataset

pytestmark = pytest.mark.gl

# A spread of 0.3 is the contrast of a mid-grey picture with features at +-15% of full
# scale, below what every render here gives (measured 0.40 HDR quad .. 0.98 DEM quad; means
# 0.25 CT slice .. 0.74 DEM terrain) and far above the old near-black mappings (spread
# 0.08, mean 0.06 for the DEM over 32767; 0.00 for the HDR image over its range); the mean
# bounds keep a picture off the bottom and top sixths of the scale, where detail is lost.
MIN_SPREAD = 0.3
MEAN_RANGE = (0.15, 0.85)
SIZE = ("--width", "96", "--height", "72", "--frames", "1")


def luma(pixels: np.ndarray) -> np.ndarray:
    """Rec. 601 luma in [0, 1] of 8-bit RGB(A) pixels ``(..., 3 or 4)``."""
    rgb = pixels[..., :3].astype(np.float64) / 255
    return rgb @ np.array([0.299, 0.587, 0.114])


def shows_data(pixels: np.ndarray, region: np.ndarray | None = None) -> tuple[float, float]:
    """``(spread, mean)`` of the luma over ``region`` (default: alpha > 0 where there is an
    alpha channel, else everything), asserted against :data:`MIN_SPREAD` and
    :data:`MEAN_RANGE`."""
    if region is None:
        region = pixels[..., 3] > 0 if pixels.shape[-1] == 4 else np.ones(pixels.shape[:2], bool)
    y = luma(pixels)[region]
    assert y.size > 50, "the data covers almost nothing"
    spread = float(np.percentile(y, 99) - np.percentile(y, 1))
    mean = float(y.mean())
    assert spread >= MIN_SPREAD, f"flat or near-black: 1-99% spread {spread:.3f}"
    assert MEAN_RANGE[0] <= mean <= MEAN_RANGE[1], f"mean luma {mean:.3f} outside {MEAN_RANGE}"
    return spread, mean


def _render(path: Path, out: Path, *argv: str) -> np.ndarray:
    assert render_main([str(path), "-o", str(out), *argv]) == 0
    return read_png(out)


def _covered(pixels: np.ndarray) -> np.ndarray:
    """Scene pixels that are not the background (what the object covers)."""
    from wavetex.client.scenes import BACKGROUND

    background = np.asarray(BACKGROUND[:3]) * 255
    return np.abs(pixels[..., :3].astype(float) - background).max(axis=-1) > 6


def _dem() -> np.ndarray:
    """An int16 DEM (65, 81): ridges and a valley between 600 and 3200 m, as SRTM holds."""
    y, x = np.mgrid[0:65, 0:81] / 64.0
    peak = np.exp(-((x - 0.6) ** 2 + (y - 0.4) ** 2) * 20)
    relief = 0.5 + 0.3 * np.sin(5 * x + 2 * y) * np.cos(3 * y) + 0.2 * peak
    return (600 + 2600 * (relief - relief.min()) / np.ptp(relief)).astype(np.int16)[..., None]


def _ct() -> np.ndarray:
    """A uint16 head phantom (24, 28, 32) with 12 bits used: air ~0, soft tissue ~1000,
    a skull shell 3000-4000."""
    grids = np.meshgrid(*[np.linspace(-1, 1, s) for s in (24, 28, 32)], indexing="ij")
    r = np.sqrt(sum(g * g for g in grids))
    rng = np.random.default_rng(3)
    value = np.where(r < 0.7, 1000 + 300 * grids[2], 20.0)
    value = np.where((r >= 0.7) & (r < 0.85), 3000 + 1000 * (0.5 + 0.5 * grids[0]), value)
    return (value + 20 * rng.random(r.shape)).clip(0, 4095).astype(np.uint16)[..., None]


def _hdr() -> np.ndarray:
    """A linear float RGB image (48, 64): a sky and ground of 0.02-1, and a 'sun' of three
    pixels at 2000-5000."""
    y, x = np.mgrid[0:48, 0:64] / 48.0
    sky = np.stack([0.3 + 0.5 * x / 1.3, 0.4 + 0.4 * y, 0.9 - 0.5 * y], -1)
    image = np.where((y > 0.6)[..., None], sky * 0.08, sky).astype(np.float32)
    image[5, 50:53] = [2000.0, 5000.0, 3000.0]
    return image


def _photo() -> np.ndarray:
    y, x = np.mgrid[0:48, 0:64] / 48.0
    rgb = np.stack([0.1 + 0.7 * x / 1.3, 0.15 + 0.7 * y, 0.5 + 0.4 * np.sin(4 * x + 3 * y)], -1)
    return (rgb * 255).round().clip(0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    d = tmp_path_factory.mktemp("kinds")
    options = EncodeOptions(target_ratio=4)
    made = {
        "photo": encode(_photo(), options, kind="image"),
        "dem": encode(_dem(), options, kind="image"),
        "ct": encode(_ct(), options, kind="volume"),
        "hdr": encode(_hdr(), options, kind="image"),
    }
    ward = read_dataset("analytic:ward:8")
    made["brdf"] = encode(ward.data, EncodeOptions(), kind=ward.kind, extra=ward.extra)
    paths = {}
    for name, encoded in made.items():
        paths[name] = d / f"{name}.wct"
        encoded.write(str(paths[name]))
    return SimpleNamespace(**paths)


def test_the_check_fails_on_the_old_mappings(files: SimpleNamespace, tmp_path: Path):
    """The old PNG mapping (value / dtype maximum for integers, / range for floats, no
    sRGB) fails the check for the DEM and the HDR image; a blown-out picture fails too."""
    for name, peak in (("dem", 32767.0), ("hdr", None)):
        png, npy = tmp_path / f"{name}.png", tmp_path / f"{name}.npy"
        _render(getattr(files, name), png, "--float", str(npy))
        values = np.load(npy)
        if peak is None:
            peak = float(values.max() - values.min())  # the old stats.peak: the data range
        old = np.rint(np.clip(values / peak, 0, 1) * 255).astype(np.uint8)
        if old.shape[-1] == 1:
            old = np.repeat(old, 3, axis=-1)
        with pytest.raises(AssertionError, match="near-black"):
            shows_data(old)
    with pytest.raises(AssertionError, match="mean luma"):
        shows_data(np.full((8, 8, 3), 250, np.uint8) - np.eye(8, dtype=np.uint8)[..., None] * 100)


@pytest.mark.parametrize(
    ("name", "argv"),
    [
        ("photo", ()),
        ("dem", ()),
        ("hdr", ()),
        ("ct", ("--leading", "0.5")),
        ("brdf", ()),  # a slice of the table: through the log-domain window
    ],
)
def test_default_quad_shows_the_data(
    files: SimpleNamespace, tmp_path: Path, name: str, argv: tuple[str, ...]
):
    pixels = _render(getattr(files, name), tmp_path / "q.png", *argv)
    shows_data(pixels)


@pytest.mark.parametrize(
    ("name", "scene"), [("dem", "terrain"), ("photo", "terrain"), ("ct", "volume")]
)
def test_default_scene_shows_the_data(
    files: SimpleNamespace, tmp_path: Path, name: str, scene: str
):
    """The DEM is its own terrain; the photo drapes the default DEM (matplotlib's, which
    ran out of frame before); both whole in the frame."""
    extra = ("--slices", "48") if scene == "volume" else ()
    pixels = _render(getattr(files, name), tmp_path / "s.png", "--scene", scene, *SIZE, *extra)
    covered = _covered(pixels)
    assert covered.mean() > 0.15, "the object is (nearly) out of frame"
    edge = np.concatenate([covered[0], covered[-1], covered[:, 0], covered[:, -1]])
    if scene == "terrain":
        assert not edge.any(), "the terrain runs out of frame"
    shows_data(pixels, covered)


def test_default_brdf_scene_shows_the_data(files: SimpleNamespace, tmp_path: Path):
    """The sphere (where a floorless render of the same view has depth, less its edge,
    which multisampling blends with the floor) of the default render, floor and all."""
    from wavetex.client import scenes
    from wavetex.encoder.container import Container

    pixels = _render(files.brdf, tmp_path / "b.png", "--scene", "brdf", *SIZE)
    args = scenes.SceneArgs(width=96, height=72, floor=False, frames=0)
    from wavetex.client.context import HeadlessContext

    with HeadlessContext():
        frames = scenes.render_frames("brdf", Container.open(files.brdf), args)
    covered = frames.depth > 0
    sphere = covered.copy()
    for axis in (0, 1):
        for shift in (1, -1):
            sphere &= np.roll(covered, shift, axis=axis)
    assert sphere.sum() > 0.8 * covered.sum() > 0
    assert np.array_equal(frames.color[sphere], pixels[sphere])  # the floor does not touch it
    shows_data(pixels, sphere)
