"""The ONNX decoder on format version 5's 4-bit fine levels equals the numpy decoder at
every level and filter; a graph that reads the fine textures wrongly is caught."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from tests.encoder.strategies import make_data
from wavetex.encoder.container import Container
from wavetex.encoder.decoder import sample
from wavetex.encoder.encoding import EncodeOptions, encode

pytest.importorskip("onnxruntime")
from wavetex.encoder import onnx_decoder  # noqa: E402
from wavetex.encoder.onnx_decoder import OnnxDecoder  # noqa: E402

# Allowed gap: 1e-5 of the data range. Both decoders walk the same nodes and dequantize a
# fine coefficient as float32(q) * scale (q an integer in [-8, 7], one float32 multiply);
# they differ only in the order of float32 sums (ONNX: ReduceSum per channel; the linear
# blend's weights formed in float32 against numpy's float64), ~1e-7 of the range. A wrong
# nibble, sign or row costs a 4-bit step, more than 1e-3 of the range here (checked below).
TOLERANCE = 1e-5
WRONG = 1e-3

# name: (shape, channels, dtype, pattern, encode options without fine_levels)
CASES: dict[str, tuple[tuple[int, ...], int, str, str, dict[str, object]]] = {
    "1d-2ch": ((300,), 2, "float32", "smooth", {"threshold": 0.02, "base_levels": 0}),
    "2d-rgb-opponent": (
        (37, 53),
        3,
        "uint8",
        "noise",
        {"threshold": 5.0, "base_levels": 1, "color": "opponent"},
    ),
    "2d-rgb-opponent-chroma-cut": (
        (40, 33),
        3,
        "float32",
        "gray",
        {"threshold": 0.05, "base_levels": 1, "color": "opponent"},
    ),
    "2d-1ch-b2": ((37, 53), 1, "float32", "noise", {"threshold": 0.02, "base_levels": 2}),
    "3d-2ch": ((13, 8, 7), 2, "float32", "checkerboard", {"threshold": 0.02, "base_levels": 0}),
    "4d-rgb-opponent": (
        (7, 5, 6, 4),
        3,
        "float32",
        "noise",
        {"threshold": 50.0, "base_levels": 0, "color": "opponent"},
    ),
}
FINE = (1, 2)


@cache
def _container(name: str, fine: int) -> tuple[Container, float]:
    shape, channels, dtype, pattern, options = CASES[name]
    if pattern == "gray":  # gray noise plus a faint chroma ramp: chroma cut before the finest
        rng = np.random.default_rng(3)
        ramp = np.linspace(0, 0.1, shape[-1])[None, :, None] * np.array([1, 0, -1])
        data = (np.repeat(rng.random((*shape, 1)), 3, axis=-1) + ramp).astype(np.float32)
    else:
        data = make_data(shape, channels, dtype, pattern, 3)
    opts = EncodeOptions(quant="u8", fine_levels=fine, **options)  # type: ignore[arg-type]
    return encode(data, opts).container(), float(np.ptp(data.astype(np.float64)))


def _points(dims: int, count: int = 600, seed: int = 1) -> np.ndarray:
    pts = np.random.default_rng(seed).random((count, dims))
    pts[:8] = np.array([[-0.1], [1.2], [0.0], [1.0]] * 2)  # the edges and outside: clamped
    return pts


def _gap(c: Container, span: float, filter: str, dec: OnnxDecoder | None = None) -> float:
    """Max |ONNX - numpy| over every level at random points, as a share of the range."""
    m = c.manifest
    dec = dec or OnnxDecoder(c)
    pts = _points(m.dims)
    worst = 0.0
    for level in range(m.levels + 1):
        got = dec.sample(pts, level, filter).astype(np.float64)
        want = sample(c, pts, level, filter)
        worst = max(worst, float(np.abs(got - want).max()) / span)
    return worst


def test_cases_cover_the_fine_layout():
    ms = [_container(n, f)[0].manifest for n in CASES for f in FINE]
    assert {m.dims for m in ms} == {1, 2, 3, 4}
    assert {m.fine_levels for m in ms} == {1, 2} and all(m.version == 5 for m in ms)
    assert {m.channels for m in ms} == {1, 2, 3}
    assert any(0 < m.base_levels for m in ms) and any(m.base_levels == 0 for m in ms)
    # chroma cut: a chroma class reaches fewer fine levels than luma, or none
    assert any(
        len(m.fine_textures) < len(m.coeff_textures)
        or any(f.levels < m.fine_textures[0].levels for f in m.fine_textures)
        for m in ms
        if m.color_transform == "opponent"
    )


@pytest.mark.parametrize("filter", ["nearest", "linear"])
@pytest.mark.parametrize("fine", FINE)
@pytest.mark.parametrize("name", CASES)
def test_onnx_equals_numpy_on_fine_levels(name: str, fine: int, filter: str):
    c, span = _container(name, fine)
    gap = _gap(c, span, filter)
    assert gap <= TOLERANCE, f"{name} fine {fine} {filter}: {gap:.3g} of the range"


def test_texels_equal_numpy():
    c, span = _container("3d-2ch", 2)
    m = c.manifest
    dec = OnnxDecoder(c)
    for level in range(m.levels + 1):
        size = np.array(m.level_shape(level))
        texels = np.random.default_rng(level).integers(0, size, (300, m.dims))
        pts = (texels + 0.5) / size * (size * 2 ** (m.levels - level) / np.array(m.shape))
        gap = np.abs(dec.sample_texels(texels, level) - sample(c, pts, level)).max()
        assert gap <= TOLERANCE * span


def test_saved_model_holds_the_fine_blobs(tmp_path: Path):
    import onnxruntime as ort

    c, _ = _container("2d-rgb-opponent", 2)
    path = tmp_path / "model.onnx"
    OnnxDecoder(c).save(path, filter="linear")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["points"]
    pts = _points(2)
    got = session.run(None, {"points": pts})[0]
    np.testing.assert_array_equal(got, OnnxDecoder(c).sample(pts, filter="linear"))


def test_coarse_levels_need_no_fine_blob():
    """A level above the fine part builds a graph without the fine inputs."""
    c, _ = _container("2d-1ch-b2", 2)
    m = c.manifest
    coarse = m.base_levels + len(m.level_nodes) - m.fine_levels
    names = {i.name for i in OnnxDecoder(c).model(coarse).graph.input}
    assert not any(n.startswith("fine") for n in names)
    names = {i.name for i in OnnxDecoder(c).model(coarse + 1).graph.input}
    assert {f.blob for f in m.fine_textures} <= names


def _unsigned(g, blob, texel, shift, row):  # the nibble without its sign
    byte = g.op("Gather", blob, texel, axis=0)
    low = g.op("BitwiseAnd", g.op("BitShift", byte, shift, direction="RIGHT"), g.const(15, "uint8"))
    return g.op("Mul", g.op("Cast", low, to=1), row)


def _swapped(g, blob, texel, shift, row):  # the other row's nibble
    other = g.op("Sub", g.const(4, "uint8"), shift)
    return REAL_STORED(g, blob, texel, other, row)


def _ignored(g, blob, texel, shift, row):  # a version 4 reader: zeros
    return g.op(
        "Mul", g.op("Cast", g.op("Gather", blob, texel, axis=0), to=1), g.const(0.0, "float32")
    )


REAL_STORED = onnx_decoder._fine_stored


@pytest.mark.parametrize("wrong", [_unsigned, _swapped, _ignored])
def test_a_wrong_fine_fetch_is_caught(monkeypatch: pytest.MonkeyPatch, wrong):
    monkeypatch.setattr(onnx_decoder, "_fine_stored", wrong)
    c, span = _container("2d-rgb-opponent", 1)
    assert _gap(c, span, "nearest") > WRONG
