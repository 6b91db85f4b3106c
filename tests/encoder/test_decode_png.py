"""``wavetex decode -o OUT.png``: data a PNG does not hold as it is goes through the display
mapping to 8 bits (as ``wavetex render`` shows it); 8/16-bit data and the other outputs
keep the values."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from wavetex.encoder.cli import decode_main
from wavetex.encoder.container import Container
from wavetex.encoder.decoder import decode
from wavetex.encoder.display import srgb_encode
from wavetex.encoder.encoding import EncodeOptions, encode


def _read(path: Path) -> np.ndarray:
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # colour as stored, not times alpha
    image = oiio.ImageInput.open(str(path), config)
    assert image is not None
    fmt = image.spec().format
    pixels = image.read_image(fmt)
    image.close()
    assert isinstance(pixels, np.ndarray)
    return pixels


def _container(tmp_path: Path, data: np.ndarray, **options: object) -> Path:
    path = tmp_path / "in.wct"
    encode(data, EncodeOptions(target_ratio=2, **options), kind="image").write(str(path))  # type: ignore[arg-type]
    return path


def _dem() -> np.ndarray:
    y, x = np.mgrid[0:32, 0:40]
    return (605 + 2570 * (x + y) / 70).astype(np.int16)[..., None]


def test_int16_png_is_shown_through_the_window(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """An int16 DEM was refused; now it is grey through stats["window"] (8-bit), and
    --window overrides it."""
    path = _container(tmp_path, _dem())
    out = tmp_path / "dem.png"
    assert decode_main([str(path), "-o", str(out)]) == 0, capsys.readouterr().err
    pixels = _read(out)
    assert pixels.dtype == np.uint8 and pixels.shape == (32, 40, 3)
    m = Container.open(path).manifest
    lo, hi = m.stats["window"]
    values = decode(Container.open(path))[..., 0]
    want = np.rint(np.clip((values - lo) / (hi - lo), 0, 1) * 255)
    assert np.abs(pixels[..., 0].astype(float) - want).max() <= 1
    assert np.percentile(pixels[..., 0], 99) - np.percentile(pixels[..., 0], 1) > 200
    assert decode_main([str(path), "-o", str(out), "--window", "605,5745"]) == 0
    assert abs(int(_read(out)[..., 0].max()) - 128) <= 2  # 3175 m is half way


def test_float_png_gets_exposure_and_srgb(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """A linear float image: exposure times the value through the sRGB transfer; alpha as
    stored (RGBA)."""
    y, x = np.mgrid[0:16, 0:16] / 16.0
    data = np.stack([0.18 + 0 * x, 0.1 + 0.5 * x, 0.4 * y, 0.5 + 0 * x], -1).astype(np.float32)
    path = _container(tmp_path, data)
    out = tmp_path / "hdr.png"
    assert decode_main([str(path), "-o", str(out), "--exposure", "2"]) == 0
    pixels = _read(out)
    assert pixels.dtype == np.uint8 and pixels.shape == (16, 16, 4)
    values = decode(Container.open(path))
    want = np.rint(srgb_encode(2 * values[..., :3]) * 255)
    assert np.abs(pixels[..., :3].astype(float) - want).max() <= 1
    assert np.abs(pixels[..., 3].astype(int) - 128).max() <= 1
    capsys.readouterr()


def test_nodata_png_is_transparent(tmp_path: Path):
    dem = _dem()
    dem[2:6, 3:9] = -32768
    path = _container(tmp_path, dem, nodata=-32768)
    out = tmp_path / "voids.png"
    assert decode_main([str(path), "-o", str(out)]) == 0
    pixels = _read(out)
    void = dem[..., 0] == -32768
    assert pixels.shape == (32, 40, 4)
    assert (pixels[void][:, 3] == 0).all() and (pixels[~void][:, 3] == 255).all()


def test_other_outputs_keep_the_values(tmp_path: Path):
    """16-bit PNG of uint16 data, TIFF of int16 data: the values, not a display mapping."""
    y, x = np.mgrid[0:16, 0:16]
    ct = (40 * x + 100 * y).astype(np.uint16)[..., None]  # 12 bits used
    path = _container(tmp_path, ct)
    out = tmp_path / "ct.png"
    assert decode_main([str(path), "-o", str(out)]) == 0
    pixels = _read(out)
    values = decode(Container.open(path))
    assert pixels.dtype == np.uint16
    np.testing.assert_array_equal(pixels, np.clip(np.rint(values), 0, 65535).astype(np.uint16))
    path = _container(tmp_path, _dem())
    tif = tmp_path / "dem.tif"
    assert decode_main([str(path), "-o", str(tif)]) == 0
    assert _read(tif).dtype == np.int16


def test_bad_window(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    path = _container(tmp_path, _dem())
    assert decode_main([str(path), "-o", str(tmp_path / "x.png"), "--window", "9,1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs finite LO < HI" in err
    assert not (tmp_path / "x.png").exists()
