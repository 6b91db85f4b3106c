"""wavetex.bench.levels: the per-level errors add up to the measured error, the per-level
bytes to the container's, and a threshold that drops more leaves more error at the finest
level. Small synthetic data, shapes that are not powers of two (the edge nodes)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from wavetex.bench import levels
from wavetex.bench.datasets import smooth_noise
from wavetex.encoder.decoder import decode
from wavetex.encoder.encoding import EncodeOptions, encode

# levels + base against the total: both float64 sums of the same float32 differences
SUM_RTOL = 1e-9
# against the error measured in source units from the RGB decode: float32 rounding of the
# decoder's opponent inverse, relative to the error, is far below this
RGB_RTOL = 1e-5


def _noisy(shape: tuple[int, ...], channels: int, seed: int) -> np.ndarray:
    a = smooth_noise(shape, channels, seed).astype(np.int16)
    a += np.random.default_rng(seed).integers(-12, 13, a.shape, dtype=np.int16)
    return np.clip(a, 0, 255).astype(np.uint8)


def _total(r: dict) -> float:
    return sum(row["sse"] for row in r["rows"]) + r["base"]["sse"]


@pytest.mark.parametrize(
    ("shape", "channels", "options"),
    [
        ((45, 38), 1, {"threshold": 2.0, "quant": "u8"}),
        ((20, 17, 12), 1, {"threshold": 1.0, "quant": "f16"}),
        ((60, 52), 3, {"target_ratio": 6.0, "quant": "u8"}),
        ((33, 40), 4, {"threshold": 3.0, "quant": "u8"}),
    ],
)
def test_levels_sum_to_the_measured_error_and_bytes(shape, channels, options) -> None:
    data = _noisy(shape, channels, seed=channels)
    kind = "image" if len(shape) == 2 else "volume"
    container = encode(data, EncodeOptions(**options), kind=kind).container()
    r = levels.analyse(container, data)
    # the error, measured here in source units from the decoder's output (RGB(A))
    diff = decode(container).astype(np.float64) - data
    measured = float(np.sum(diff * diff))
    assert measured > 0
    tol = SUM_RTOL if channels == 1 else RGB_RTOL
    assert _total(r) == pytest.approx(measured, rel=tol)
    assert r["sse_total"] == pytest.approx(measured, rel=tol)
    for row in r["rows"]:
        assert row["sse_dropped"] >= 0 and row["sse_quant"] >= 0
    assert sum(row["sse_quant"] for row in r["rows"]) > 0  # u8/f16 round stored coefficients
    # bytes: the levels, the base and what lies in no level are every byte of the blobs
    m = container.manifest
    level_bytes = sum(row["level_bytes"] for row in r["rows"]) + r["base"]["bytes"]
    assert level_bytes + sum(r["overhead"].values()) == m.stats["gpu_bytes"] == r["gpu_bytes"]
    assert m.stats["gpu_bytes"] == sum(a.nbytes for a in container_blobs(container))
    # coefficient bytes of a level are its node rows times the texel size of each texture
    itemsize = {"u8": 1, "f16": 2, "f32": 4}[m.quant]
    coeff_texel = sum(t.components for t in m.coeff_textures) * itemsize
    root = r["rows"][0]
    assert root["level"] == m.base_levels and root["nodes"] == np.prod(m.level_shape(m.base_levels))
    assert (
        sum(v for k, v in root["bytes"].items() if k != "children") == root["nodes"] * coeff_texel
    )
    # per channel class the bytes and the errors add up to the same totals
    classes = r["classes"]
    assert sum(c["bytes"] for c in classes.values()) == sum(
        v for row in r["rows"] for k, v in row["bytes_by_class"].items() if k != "children"
    )
    per_class = sum(c["sse_dropped"] + c["sse_quant"] + c["sse_base"] for c in classes.values())
    assert per_class == pytest.approx(r["sse_total"], rel=SUM_RTOL)
    if channels >= 3:
        assert {"Y", "C1C2"} <= set(classes)


def container_blobs(container) -> list[np.ndarray]:
    return [container.blob(name) for name in container.manifest.blobs]


def test_dropping_more_raises_the_finest_levels_error() -> None:
    data = _noisy((64, 48), 3, seed=5)
    rows = []
    for threshold in (20.0, 26.0):  # the finest groups of this noise weigh 20-26
        c = encode(data, EncodeOptions(threshold=threshold, quant="f32"), kind="image")
        rows.append(levels.analyse(c.container(), data))
    fine = [r["rows"][-1] for r in rows]
    assert fine[0]["groups"] > fine[1]["groups"]
    assert fine[1]["sse_dropped"] > fine[0]["sse_dropped"] > 0
    assert fine[1]["sse"] > fine[0]["sse"]
    # f32 stores its coefficients exactly up to float32 rounding: almost all is dropped
    assert fine[0]["sse_quant"] < 1e-6 * fine[0]["sse_dropped"]


def test_a_wrong_split_is_refused(monkeypatch) -> None:
    """The module's own check fails where the pyramid of the error loses energy."""
    data = _noisy((32, 32), 1, seed=2)
    c = encode(data, EncodeOptions(threshold=2.0, quant="u8"), kind="image").container()
    real = levels.error_energies

    def lossy(e, h, stop):
        out, base = real(e, h, stop)
        out[h - 1] = out[h - 1] * 0.5
        return out, base

    monkeypatch.setattr(levels, "error_energies", lossy)
    with pytest.raises(AssertionError, match="sum to"):
        levels.analyse(c, data)


def test_main_quick_synthetic(tmp_path: Path) -> None:
    """The command on synthetic data (no shared data): JSON, the tables and the findings."""
    assert levels.main(["--quick", "--data", str(tmp_path / "none"), "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "levels.json").read_text())
    assert [c["case"] for c in res["cases"]][:2] == ["default", f"{levels.PHOTO_BPT} bpt u8"]
    done = [c for c in res["cases"] if "analysis" in c]
    assert len(done) >= 3  # the photo twice, the BRDF's default
    for case in done:
        a = case["analysis"]
        assert _total(a) == pytest.approx(a["sse_total"], rel=SUM_RTOL)
    text = (tmp_path / "levels.md").read_text()
    assert text.count("####") == len(done) and "### Findings" in text
