"""The errors the encoder records and ``wavetex info`` reports, held to a measurement made
here: numpy, from the decoded array and the source, with the peak the docs define
(wavetex.encoder.metrics), for each kind of data; and the default target of each class."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from numpy.typing import NDArray

from wavetex.encoder import metrics
from wavetex.encoder.cli import main
from wavetex.encoder.container import Container
from wavetex.encoder.decoder import decode
from wavetex.encoder.encoding import DEFAULT_PSNR, EncodeOptions, encode, encode_dataset
from wavetex.encoder.readers import read_dataset

SHARED_DEM = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "dem"
RNG = np.random.default_rng(12)
ROUNDING = {"rel": 1e-9, "abs": 1e-12}  # float64 sums in another order


# --- the measurement, written out here ------------------------------------------------------


def measured(
    source: NDArray, decoded: NDArray, peak: float, valid: NDArray | None, scale: float | None
) -> dict[str, float]:
    """rms and max |error| in data units over the valid samples; PSNR from the rms in data
    units, or (``scale``: asinh) from the rms of ``asinh(x / scale)``; relative errors."""
    keep = np.ones(source.shape[:-1], bool) if valid is None else valid
    x = source[keep].astype(np.float64)
    y = decoded[keep].astype(np.float64)
    err = y - x
    rms = math.sqrt(np.mean(err**2))
    out = {"rms": rms, "max_abs_error": float(np.abs(err).max())}
    if scale is None:
        out["psnr"] = 20 * math.log10(peak / rms)
    else:
        coded = np.arcsinh(y / scale) - np.arcsinh(x / scale)
        out["psnr"] = 20 * math.log10(peak / math.sqrt(np.mean(coded**2)))
        rel = np.abs(err) / (np.abs(x) + scale)
        out["rms_rel_error"] = math.sqrt(np.mean(rel**2))
        out["median_rel_error"] = float(np.median(rel))
    return out


def info_json(path: Path, capsys: pytest.CaptureFixture[str]) -> dict:
    assert main(["info", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def info_text(path: Path, capsys: pytest.CaptureFixture[str]) -> str:
    assert main(["info", str(path)]) == 0
    return capsys.readouterr().out


def write_image(path: Path, pixels: NDArray, fmt: str) -> Path:
    h, w, c = pixels.shape
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), oiio.ImageSpec(w, h, c, fmt)), out.geterror()
    assert out.write_image(pixels), out.geterror()
    out.close()
    return path


def smooth(shape: tuple[int, ...], channels: int) -> NDArray[np.float64]:
    """0..1, smooth with some texture (so the tree is neither empty nor full)."""
    grids = np.meshgrid(*[np.linspace(0, 4, s) for s in shape], indexing="ij")
    base = np.stack([np.sin(sum(grids) * (1 + 0.3 * c) + c) for c in range(channels)], -1)
    return 0.5 + 0.4 * base + 0.05 * RNG.standard_normal((*shape, channels))


def write_hgt(path: Path, heights: NDArray) -> Path:
    heights.astype(">i2").tofile(path)
    return path


def terrain(n: int = 1201) -> NDArray[np.int16]:
    """A synthetic relief of about 600..3200 m."""
    y, x = np.mgrid[0:n, 0:n] / n
    h = 1900 + 900 * np.sin(5 * x) * np.cos(3 * y) + 300 * np.sin(23 * x + 11 * y)
    h += RNG.normal(0, 15, h.shape)
    return np.rint(h).astype(np.int16)


def punch_voids(heights: NDArray) -> NDArray:
    out = heights.copy()
    out[100:180, 200:330] = -32768  # a lake-sized hole
    out[700:705, :] = -32768  # a stripe
    out[RNG.integers(0, out.shape[0], 500), RNG.integers(0, out.shape[1], 500)] = -32768
    return out


# --- info's numbers = the measurement, per kind --------------------------------------------


def case_photo(tmp: Path) -> Path:
    """An 8-bit photo (spans 0..255): PSNR against 255."""
    return write_image(
        tmp / "photo.png",
        np.rint(255 * smooth((90, 120), 3).clip(0, 1)).astype(np.uint8),
        oiio.UINT8,
    )


def case_uint16_image(tmp: Path) -> Path:
    """A 16-bit image that does not span its type (1000..9000): the valid range."""
    pixels = np.rint(1000 + 8000 * smooth((80, 100), 1).clip(0, 1)).astype(np.uint16)
    return write_image(tmp / "narrow.png", pixels, oiio.UINT16)


def case_dem(tmp: Path) -> Path:
    """An int16 DEM with punched voids: SRTM nodata, the valid range."""
    return write_hgt(tmp / "N10E010.hgt", punch_voids(terrain()))


def case_volume(tmp: Path) -> Path:
    """A uint16 CT-like volume, 12 bits used: the valid range."""
    vol = np.rint(200 + 3000 * smooth((40, 36, 30), 1).clip(0, 1)).astype(np.uint16)
    np.save(tmp / "ct.npy", vol[..., 0])
    return tmp / "ct.npy"


def case_hdr(tmp: Path) -> Path:
    """A float HDR image (1e-3..1e3): asinh, PSNR in the coded domain."""
    radiance = 10 ** (6 * smooth((64, 96), 3).clip(0, 1) - 3)
    return write_image(tmp / "sky.exr", radiance.astype(np.float32), oiio.FLOAT)


def case_brdf(tmp: Path) -> Path:
    return Path("analytic:ward:16")


CASES = {
    "photo": (case_photo, {}, "psnr-type-max"),
    "uint16": (case_uint16_image, {}, "psnr-valid-range"),
    "dem": (case_dem, {}, "psnr-valid-range"),
    "volume": (case_volume, {"kind": "volume"}, "psnr-valid-range"),
    "hdr": (case_hdr, {}, "psnr-log-domain"),
    "brdf": (case_brdf, {}, "psnr-log-domain"),
}


@pytest.mark.parametrize("case", CASES)
def test_info_reports_the_independently_measured_errors(tmp_path, capsys, case):
    make, reader, metric = CASES[case]
    ds = read_dataset(make(tmp_path), **reader)
    out = tmp_path / "out.wct"
    encode_dataset(ds, EncodeOptions(target_psnr=42)).write(str(out))
    record = info_json(out, capsys)

    source = ds.data
    decoded = decode(Container.open(out))
    assert decoded.shape == source.shape
    valid = None
    if ds.nodata is not None:
        valid = (source != ds.nodata).all(axis=-1)
        assert record["void_samples"] == int((~valid).sum()) > 0
    keep = source[valid] if valid is not None else source.reshape(-1, source.shape[-1])
    lo, hi = float(keep.min()), float(keep.max())
    transform = record["transform"]
    scale = transform["scale"] if transform["type"] == "asinh" else None
    if metric == "psnr-type-max":
        peak = float(np.iinfo(source.dtype).max)
    elif scale is not None:
        peak = float(np.arcsinh(hi / scale) - np.arcsinh(lo / scale))
    else:
        peak = hi - lo
    expect = measured(source, decoded, peak, valid, scale)

    assert record["metric"] == metric
    assert record["peak"] == pytest.approx(peak, **ROUNDING)
    for key, value in expect.items():
        assert record[key] == pytest.approx(value, **ROUNDING), key
    assert record["psnr"] >= 42
    assert record["range"] == [lo, hi]
    assert record["valid_samples"] == (keep.shape[0])
    lo_w, hi_w = np.percentile(keep, [0.5, 99.5])
    # exact percentiles up to WINDOW_SAMPLES valid samples, of a subsample beyond
    close = 0.0 if keep.shape[0] <= metrics.WINDOW_SAMPLES else 2e-3 * (hi - lo)
    assert record["window"] == pytest.approx([lo_w, hi_w], abs=close, rel=1e-12)
    if scale is None:
        assert record["median_rel_error"] is None and record["coded_rms"] is None
    text = info_text(out, capsys)
    if metric == "psnr-type-max":
        assert f"dB against the type maximum {peak:.6g}" in text
    elif scale is None:
        assert f"dB against the valid range {lo:.6g}..{hi:.6g}" in text
    else:
        assert "dB in the log domain (asinh) of the valid range" in text
        assert "median relative error" in text


def test_the_old_peak_would_have_failed():
    """The checker can fail: a uint16 image of 1000..9000 measured against 65535 (the old
    peak) reads 18 dB higher than against its range."""
    data = np.rint(1000 + 8000 * smooth((40, 50), 1).clip(0, 1)).astype(np.uint16)
    m = encode(data, EncodeOptions(target_psnr=40), kind="image").manifest
    assert m.stats["metric"] == "psnr-valid-range" and m.stats["peak"] == data.max() - data.min()
    old = 20 * math.log10(65535 / m.stats["rms"])
    assert old > m.stats["psnr"] + 15


# --- the functions ---------------------------------------------------------------------------


def test_peaks_per_kind():
    photo = np.array([[[3], [250]]], np.uint8)
    assert metrics.peak_value("image", photo.dtype, photo) == 255
    assert metrics.peak_value("array", photo.dtype, photo) == 247  # not an image: its range
    dark = np.array([[[3], [100]]], np.uint8)  # does not reach half of 255
    assert metrics.peak_value("image", dark.dtype, dark) == 97
    dem = np.array([[[605], [-32768], [3175]]], np.int16)
    valid = dem[..., 0] != -32768
    assert metrics.peak_value("image", dem.dtype, dem, valid=valid) == 2570
    assert metrics.peak_value("image", dem.dtype, dem) == 3175 + 32768  # the voids counted
    hdr = np.array([[[0.01], [np.nan], [100.0]]], np.float32)
    asinh = {"type": "asinh", "scale": 0.5}
    coded = math.asinh(100 / 0.5) - math.asinh(0.01 / 0.5)
    assert metrics.peak_value("image", hdr.dtype, hdr, transform=asinh) == pytest.approx(coded)
    assert metrics.peak_value("image", hdr.dtype, hdr) == pytest.approx(100 - 0.01)
    const = np.full((2, 2, 1), -4.0, np.float32)
    assert metrics.peak_value("array", const.dtype, const) == 4.0
    assert metrics.peak_value("array", const.dtype, np.zeros((2, 2, 1))) == 1.0


def test_errors_count_valid_samples_only():
    source = np.array([[[10.0], [20.0], [-9999.0]]])
    decoded = np.array([[[11.0], [20.0], [5000.0]]], np.float32)
    valid = np.array([[True, True, False]])
    s = metrics.measure_error(source, [(0, decoded)], 10.0, valid=valid)
    assert s["rms"] == pytest.approx(math.sqrt(0.5)) and s["max_abs_error"] == 1.0
    assert s["psnr"] == pytest.approx(20 * math.log10(10 / math.sqrt(0.5)))
    assert s["valid_samples"] == 2 and s["metric"] == "psnr-valid-range"
    everything = metrics.measure_error(source, [(0, decoded)], 10.0)
    assert everything["max_abs_error"] > 1000  # the checker sees the void when told to


def test_relative_errors_and_their_subsampled_median(monkeypatch):
    x = (10 ** RNG.uniform(-2, 3, (300, 7, 2))).astype(np.float32)
    y = (x * (1 + RNG.normal(0, 0.01, x.shape))).astype(np.float32)
    t = {"type": "asinh", "scale": 2.0**-7}
    exact = metrics.measure_error(x, [(0, y[:100]), (100, y[100:])], 1.0, transform=t)
    rel = np.abs(y.astype(np.float64) - x) / (np.abs(x.astype(np.float64)) + 2.0**-7)
    assert exact["median_rel_error"] == pytest.approx(float(np.median(rel)), rel=1e-6)
    assert exact["rms_rel_error"] == pytest.approx(math.sqrt(np.mean(rel**2)))
    assert exact["metric"] == "psnr-log-domain" and exact["coded_rms"] > 0
    monkeypatch.setattr(metrics, "REL_SAMPLES", 500)  # a strided subsample of the 4200
    sub = metrics.measure_error(x, [(0, y)], 1.0, transform=t)
    assert sub["median_rel_error"] != exact["median_rel_error"]
    assert sub["median_rel_error"] == pytest.approx(exact["median_rel_error"], rel=0.15)
    assert sub["rms_rel_error"] == pytest.approx(exact["rms_rel_error"])  # always exact


def test_describe_values_range_window_and_counts(monkeypatch):
    data = RNG.normal(0, 1, (200, 150, 2)).astype(np.float32)
    data[0, 0, 0] = np.nan
    data[5, 5] = -9999.0
    valid = np.isfinite(data).all(axis=-1) & (data != -9999.0).all(axis=-1)
    d = metrics.describe_values(data, valid)
    kept = data[valid]
    assert d["range"] == [float(kept.min()), float(kept.max())]
    assert d["window"] == pytest.approx(list(np.percentile(kept, [0.5, 99.5])))
    assert (d["valid_samples"], d["void_samples"]) == (200 * 150 - 2, 2)
    assert metrics.describe_values(data)["void_samples"] == 1  # NaN is void anyway
    monkeypatch.setattr(metrics, "WINDOW_SAMPLES", 5000)  # a subsample: close, not equal
    sub = metrics.describe_values(data, valid)
    assert sub["range"] == d["range"] and sub["window"] != d["window"]
    assert sub["window"] == pytest.approx(d["window"], abs=0.2)


# --- defaults per class ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "kind", "cls"),
    [
        (np.rint(255 * smooth((40, 48), 3).clip(0, 1)).astype(np.uint8), "image", "photo"),
        (np.rint(2000 + 900 * smooth((40, 48), 1)).astype(np.int16), "image", "elevation"),
        (np.rint(3000 * smooth((12, 12, 10), 1).clip(0, 1)).astype(np.uint16), "volume", "volume"),
        ((10 ** (4 * smooth((32, 40), 3) - 2)).astype(np.float32), "image", "hdr"),
        ((10 ** (4 * smooth((8, 8, 16), 3) - 2)).astype(np.float32), "brdf", "brdf"),
        (smooth((30, 20), 2).astype(np.float32), "array", "array"),
    ],
)
def test_the_default_target_is_the_class_default(data, kind, cls):
    stats = encode(data, kind=kind).manifest.stats
    assert stats["default_target"] == {"class": cls, "psnr": DEFAULT_PSNR[cls]}
    assert stats["psnr"] >= DEFAULT_PSNR[cls]
    given = encode(data, EncodeOptions(target_psnr=30), kind=kind).manifest.stats
    assert "default_target" not in given and given["psnr"] >= 30  # --target-psnr overrides


def test_a_default_that_compresses_little_says_so(tmp_path, capsys):
    noise = RNG.integers(0, 256, (64, 64, 3), dtype=np.uint8)  # incompressible
    enc = encode(noise, kind="image")
    assert enc.manifest.stats["ratio"] < 2
    assert "compresses this dataset only" in enc.manifest.stats["note"]
    enc.write(str(tmp_path / "noise.wct"))
    assert f"note: the default target for photo data ({DEFAULT_PSNR['photo']:g} dB)" in info_text(
        tmp_path / "noise.wct", capsys
    )
    assert info_json(tmp_path / "noise.wct", capsys)["note"] == enc.manifest.stats["note"]
    smooth_photo = np.rint(255 * smooth((64, 64), 3).clip(0, 1)).astype(np.uint8)
    assert "note" not in encode(smooth_photo, EncodeOptions(target_ratio=4)).manifest.stats


# --- SRTM tiles with voids at the default ----------------------------------------------------


def relief_error(path: Path) -> tuple[float, dict]:
    """(rms error on the valid samples / the valid relief, the stats) of ``path``'s default
    encode; the voids decode as -32768."""
    ds = read_dataset(path)
    enc = encode_dataset(ds)
    decoded = decode(enc.container())
    valid = ds.data[..., 0] != -32768
    np.testing.assert_array_equal(decoded[~valid], -32768)
    err = decoded[valid].astype(np.float64) - ds.data[valid]
    relief = float(ds.data[valid].max() - ds.data[valid].min())
    rms = math.sqrt(np.mean(err**2))
    assert enc.manifest.stats["rms"] == pytest.approx(rms, **ROUNDING)
    return rms / relief, enc.manifest.stats


def test_a_synthetic_srtm_tile_with_voids_at_the_default(tmp_path):
    fraction, stats = relief_error(write_hgt(tmp_path / "N10E010.hgt", punch_voids(terrain())))
    assert stats["default_target"]["class"] == "elevation"
    assert stats["void_samples"] > 10_000
    assert fraction < 0.004  # 50 dB against the relief: rms 0.32% of it


@pytest.mark.skipif(not (SHARED_DEM / "N37W118.hgt").is_file(), reason="shared DEM absent")
def test_a_real_srtm_tile_with_punched_voids_at_the_default(tmp_path):
    heights = np.fromfile(SHARED_DEM / "N37W118.hgt", ">i2").reshape(1201, 1201)
    fraction, stats = relief_error(write_hgt(tmp_path / "N37W118.hgt", punch_voids(heights)))
    assert stats["range"][0] > 0  # the voids are not in the range
    assert fraction < 0.004
    assert stats["ratio"] > 2
