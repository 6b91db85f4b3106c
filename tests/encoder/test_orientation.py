"""EXIF orientation is honoured on read: the array is the image as viewers show it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from wavetex.encoder.readers import read_dataset, reorient


def _write(path: Path, pixels: np.ndarray, orientation: int) -> Path:
    height, width, channels = pixels.shape
    spec = oiio.ImageSpec(width, height, channels, oiio.UINT8)
    spec.attribute("Orientation", orientation)
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), spec)
    assert out.write_image(pixels)
    out.close()
    return path


def _pattern(height: int = 32, width: int = 64) -> np.ndarray:
    """Distinct, smooth (JPEG-friendly) quadrants: bright top-left, dark bottom-right."""
    y, x = np.mgrid[0:height, 0:width]
    grey = 230 - 90 * (y >= height // 2) - 120 * (x >= width // 2)
    return np.repeat(grey[..., None], 3, axis=-1).astype(np.uint8)


def test_jpeg_with_orientation_6_reads_turned_clockwise(tmp_path: Path):
    """A 64x32 (width x height) JPEG tagged Orientation 6 is shown 32x64: turned 90 degrees
    clockwise, so the stored top-left corner is at the top right."""
    source = _pattern()
    plain = read_dataset(str(_write(tmp_path / "plain.jpg", source, 1)))
    assert plain.data.shape == (32, 64, 3) and "orientation" not in plain.extra
    turned = read_dataset(str(_write(tmp_path / "rot6.jpg", source, 6)))
    assert turned.data.shape == (64, 32, 3)  # rows x columns: 32 wide, 64 high
    assert turned.extra["orientation"] == 6
    grey = turned.data[..., 0].astype(float)
    assert grey[:32, 16:].mean() > 200  # stored top-left (brightest) -> top right
    assert grey[32:, :16].mean() < 40  # stored bottom-right (darkest) -> bottom left
    np.testing.assert_allclose(grey, np.rot90(plain.data[..., 0], k=-1), atol=12)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_reorient_matches_openimageio(orientation: int):
    """The numpy reorientation equals OpenImageIO's ImageBufAlgo.reorient for each tag."""
    rng = np.random.default_rng(orientation)
    pixels = rng.integers(0, 255, (5, 7, 2), dtype=np.uint8)
    spec = oiio.ImageSpec(7, 5, 2, oiio.UINT8)
    spec.attribute("Orientation", orientation)
    buf = oiio.ImageBuf(spec)
    buf.set_pixels(oiio.ROI(), pixels)
    expected = oiio.ImageBufAlgo.reorient(buf).get_pixels(oiio.UINT8)
    np.testing.assert_array_equal(reorient(pixels, orientation), expected)
