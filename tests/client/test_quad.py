"""The GLSL sampler on the GPU equals the reference decoder: a float quad render of every
level against ``decoder.sample`` at the same pixel centres."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from tests.encoder.strategies import make_data
from wavetex.client.context import GLUnavailable, HeadlessContext
from wavetex.encoder.container import Container
from wavetex.encoder.decoder import TreeReader, sample
from wavetex.encoder.encoding import EncodeOptions, encode

# Allowed error: 1e-5 of the data range, for every quant mode. The shader picks the same
# texels and nodes as decoder.sample and dequantizes identically (float32(stored) * scale:
# f16 widens exactly, u8 converts exactly, one float32 multiply, `precise` where GLSL has
# it), and sums each node's terms in the reference's order, so what differs is float32
# rounding of values of the order of the range: an FMA a GPU compiler may contract, and
# the float32 linear weights (the reference forms them in float64, then rounds). That is
# ~1e-7 of the range; 1e-5 leaves a margin of 100 yet catches any wrong texel, sign,
# scale or child (each costs a coefficient: >1e-3 of the range in this data). Power-of-two
# render sizes and dyadic slices make every texel coordinate exact in float32.
TOLERANCE = 1e-5
FILTERS = ("nearest", "linear")


@dataclass(frozen=True)
class Case:
    shape: tuple[int, ...]
    channels: int
    options: EncodeOptions
    gray: bool = False  # gray noise plus a chroma ramp: opponent chroma is cut early


def _lossy(threshold: float, quant: str, base: int, color: str = "none") -> EncodeOptions:
    return EncodeOptions(threshold=threshold, quant=quant, base_levels=base, color=color)


CASES = {
    "2d-f32-lossless-b0": Case((37, 53), 3, EncodeOptions(lossless=True, base_levels=0)),
    "2d-f32-sparse-b2": Case((37, 53), 3, _lossy(0.02, "f32", 2)),
    "2d-f16-sparse-b0-opponent": Case((37, 53), 3, _lossy(0.02, "f16", 0, "opponent")),
    "2d-u8-sparse-b3": Case((37, 53), 3, _lossy(0.02, "u8", 3)),
    "2d-u8-b1-chroma-cut": Case((37, 53), 3, _lossy(0.05, "u8", 1, "opponent"), gray=True),
    "2d-u8-b3-chroma-dropped": Case((37, 53), 3, _lossy(0.05, "u8", 3, "opponent"), gray=True),
    "2d-rgba-f16-b1-opponent": Case((37, 53), 4, _lossy(0.01, "f16", 1, "opponent")),
    "2d-f32-all-base": Case((37, 53), 1, EncodeOptions(lossless=True, base_levels=6)),
    "3d-f32-lossless-b0": Case((9, 10, 11), 1, EncodeOptions(lossless=True, base_levels=0)),
    "3d-f16-sparse-b1": Case((9, 10, 11), 1, _lossy(0.02, "f16", 1)),
    "3d-u8-sparse-b2": Case((9, 10, 11), 1, _lossy(0.2, "u8", 2)),
    "4d-f32-sparse-b0": Case((5, 6, 7, 4), 3, _lossy(0.02, "f32", 0)),
    "4d-f16-b1-opponent": Case((5, 6, 7, 4), 3, _lossy(0.001, "f16", 1, "opponent")),
    "4d-u8-sparse-b0-opponent": Case((5, 6, 7, 4), 3, _lossy(0.05, "u8", 0, "opponent")),
    "1d-u8-sparse-b0": Case((300,), 2, _lossy(0.02, "u8", 0)),
}
# Fixed leading array axes of 3D (u0) and 4D (u0, u1) data: dyadic, so exact in float32.
LEADING = {1: [()], 2: [()], 3: [(5 / 16,), (29 / 32,)], 4: [(3 / 8, 13 / 16), (15 / 16, 1 / 16)]}


def _data(case: Case, seed: int = 7) -> np.ndarray:
    """Smooth waves plus noise over the first half of axis 0: deep subtrees there, early
    exits elsewhere. ``gray``: gray noise plus a smooth chroma ramp."""
    rng = np.random.default_rng(seed)
    grids = np.meshgrid(*[np.linspace(0, 3, s) for s in case.shape], indexing="ij")
    if case.gray:
        ramp = grids[-1][..., None] * np.array([0.03, 0.0, -0.03])
        return (rng.random((*case.shape, 1)) + ramp).astype(np.float32)
    data = np.stack([np.sin(sum(grids) + c) for c in range(case.channels)], axis=-1)
    half = case.shape[0] // 2 or 1
    data[:half] += 0.5 * rng.random(data[:half].shape)
    return data.astype(np.float32)


@cache
def _container(name: str) -> tuple[Container, float]:
    """The case's container and its data range (max - min over all channels)."""
    data = _data(CASES[name])
    return encode(data, CASES[name].options).container(), float(np.ptp(data))


def _size(shape: tuple[int, ...]) -> tuple[int, int]:
    """A power-of-two (width, height) with at least two pixels per texel."""
    width = 1 << math.ceil(math.log2(2 * shape[-1]))
    return width, 1 << math.ceil(math.log2(2 * shape[-2])) if len(shape) > 1 else 1


def _compare(
    quad: ModuleType,
    renderer: Any,
    name: str,
    filter: str,
    size: tuple[int, int] | None = None,
    slack: float = 0.0,
) -> None:
    """Every level and slice of case ``name`` rendered at ``size`` against the reference:
    max |error| <= (TOLERANCE + slack * max texel coordinate) * data range."""
    container, span = _container(name)
    m = container.manifest
    size = size or _size(m.shape)
    for leading in LEADING[m.dims]:
        points = quad.pixel_points(m.dims, size, leading).reshape(-1, m.dims)
        for level in range(m.levels + 1):
            got = renderer.render(size, level, leading)
            want = sample(container, points, level, filter).reshape(got.shape)
            reach = max(m.level_shape(level))
            error = float(np.abs(got.astype(np.float64) - want).max())
            allowed = (TOLERANCE + slack * reach) * span
            assert error <= allowed, f"{name} {filter} level {level} at {leading}: {error:.3g}"


def test_cases_cover_the_format():
    """The cases below walk every branch of the format, not just the common ones."""
    manifests = {name: _container(name)[0].manifest for name in CASES}
    ms = manifests.values()
    assert {m.dims for m in ms} == {1, 2, 3, 4}
    assert {m.quant for m in ms} == {"f32", "f16", "u8"}
    assert {m.color_transform for m in ms} == {"none", "opponent"}
    assert {m.channels for m in ms} == {1, 2, 3, 4}
    assert any(m.base_levels == 0 for m in ms) and any(0 < m.base_levels < m.levels for m in ms)
    assert any(m.base_levels == m.levels for m in ms)  # no tree at all
    cut = manifests["2d-u8-b1-chroma-cut"]  # chroma textures stop before the finest level
    assert 0 < cut.coeff_textures[1].levels < len(cut.level_nodes)
    assert manifests["2d-u8-b3-chroma-dropped"].coeff_textures[1].levels == 0  # never read
    for name, m in manifests.items():
        if "sparse" in name:  # inner nodes without children: walks that stop early
            assert (TreeReader(_container(name)[0]).pointer[1 << m.dims :] == 0).any(), name


@pytest.mark.gl
@pytest.mark.parametrize("filter", FILTERS)
@pytest.mark.parametrize("name", CASES)
def test_quad_equals_reference(quad: ModuleType, name: str, filter: str):
    with quad.QuadRenderer(_container(name)[0], filter) as renderer:
        _compare(quad, renderer, name, filter)


@pytest.mark.gl
@pytest.mark.parametrize("filter", FILTERS)
def test_quad_at_any_size(quad: ModuleType, filter: str):
    """At a size that is no power of two, uv and uv * S are rounded to float32 on the GPU
    (division: up to 2.5 ulp in GLSL; then the product): a texel coordinate t is off by up
    to ~2**-21 * t. Nearest: no pixel centre here lies within 1e-3 of a texel edge, so the
    texels agree. Linear: the weights move by that much, each axis by at most the range."""
    name, size = "2d-f16-sparse-b0-opponent", (61, 43)
    container, _ = _container(name)
    m = container.manifest
    points = quad.pixel_points(m.dims, size).reshape(-1, m.dims)
    for level in range(m.levels + 1):
        t = points * (np.array(m.shape) / 2 ** (m.levels - level))
        assert np.abs(t - np.rint(t)).min() > 1e-3
    with quad.QuadRenderer(container, filter) as renderer:
        assert np.array_equal(renderer.render(size), renderer.render(size, m.levels))
        _compare(quad, renderer, name, filter, size, m.dims * 2.0**-21 if filter == "linear" else 0)


@pytest.mark.gl
@pytest.mark.parametrize("filter", FILTERS)
@pytest.mark.parametrize("name", ["2d-u8-sparse-b3", "4d-u8-sparse-b0-opponent"])
def test_glsl_4_path(quad: ModuleType, name: str, filter: str):
    """GLSL 4.00+: bitCount and `precise` instead of the 3.30 popcount emulation."""
    with quad.QuadRenderer(_container(name)[0], filter, "450 core") as renderer:
        _compare(quad, renderer, name, filter)


@pytest.mark.gl
@pytest.mark.parametrize(
    "name", ["1d-u8-sparse-b0", "2d-rgba-f16-b1-opponent", "3d-u8-sparse-b2", "4d-f32-sparse-b0"]
)
def test_glsl_es_300(quad: ModuleType, name: str):
    """The same sampler compiles and renders as GLSL ES 3.00 in an OpenGL ES 3.0 context."""
    try:
        es = HeadlessContext(es=True)
    except GLUnavailable as exc:
        pytest.skip(f"no OpenGL ES 3 context: {exc}")
    try:
        for filter in FILTERS:
            with quad.QuadRenderer(_container(name)[0], filter, "300 es") as renderer:
                _compare(quad, renderer, name, filter)
    finally:
        es.close()


@pytest.mark.gl
@pytest.mark.parametrize("size", [(53, 37), (26, 18), (13, 9), (4, 3)])
def test_automatic_level_from_derivatives_is_the_planned_level(quad, size):
    """wt_auto_level(uv) in the shader picks the level streaming.quad_level plans for the view
    (at most one texel per pixel), so mipmapping needs no level from the application."""
    from wavetex.client.streaming import quad_level
    from wavetex.encoder.plan import FULL_REGION

    data = make_data((37, 53), 3, "uint8", "smooth", 5)
    container = encode(data, EncodeOptions(target_psnr=45, base_levels=2)).container()
    renderer = quad.QuadRenderer(container)
    try:
        level = quad_level(container.manifest, size, FULL_REGION)
        auto = renderer.render(size, quad.AUTO)
        assert level < container.manifest.levels or size == (53, 37)
        assert np.array_equal(auto, renderer.render(size, level))
    finally:
        renderer.close()


# Format version 3: the value transform and nodata. name: (shape, channels, voids, options)
V3_CASES = {
    "2d-asinh-u8": ((37, 53), 1, 0.0, EncodeOptions(threshold=0.0, quant="u8", transform="asinh")),
    "2d-asinh-voids-f16-opponent": (
        (37, 53),
        3,
        0.2,
        EncodeOptions(threshold=0.0, quant="f16", color="opponent", transform="asinh"),
    ),
    "3d-voids-value-f16": (
        (9, 10, 11),
        2,
        0.3,
        EncodeOptions(threshold=0.0, quant="f16", nodata=-9999.0, transform="none"),
    ),
    "4d-asinh-voids-u8": (
        (5, 6, 7, 4),
        1,
        0.1,
        EncodeOptions(threshold=0.0, quant="u8", base_levels=1, transform="asinh"),
    ),
    "1d-all-void": ((300,), 1, 1.0, EncodeOptions(threshold=0.0, quant="u8", nodata=-9999.0)),
}


@cache
def _v3(name: str) -> tuple[Container, Container]:
    """The case's container, and the same blobs read as a transform-less, nodata-less
    container: its samples are the walk's raw (coded) values with the mask channel."""
    from dataclasses import replace

    from wavetex.encoder.container import container_from_blobs

    shape, channels, voids, options = V3_CASES[name]
    rng = np.random.default_rng(3)
    data = (10.0 ** rng.uniform(-3, 3, (*shape, channels))).astype(np.float32)
    fill = np.nan if options.nodata is None else options.nodata
    data[rng.random(shape) < voids] = fill
    enc = encode(data, options)
    m = enc.manifest
    names = tuple(f"c{i}" for i in range(m.channels))
    raw = replace(m, transform={"type": "none"}, nodata=None, channel_names=names)
    return enc.container(), container_from_blobs(raw, enc.blobs)


@pytest.mark.gl
@pytest.mark.parametrize("filter", FILTERS)
@pytest.mark.parametrize("name", V3_CASES)
def test_quad_v3_applies_the_inverse_and_returns_the_mask(quad: ModuleType, name: str, filter: str):
    """wt_sample returns the data channels in source units (error 1e-5 against
    decoder.sample relative to |x| + s for asinh, of the order of the float32 exp; 1e-5 of
    the data range otherwise, as above) and the raw mask in WT_MASK_CHANNEL
    (1e-6 of the walked mask); drop_mask of it gives decoder.sample's voids exactly, except
    where the mask itself is within 1e-5 of 0.5 (a linear blend across a void's edge)."""
    from wavetex.encoder.decoder import drop_mask

    container, raw = _v3(name)
    m = container.manifest
    scale = m.transform.get("scale", 1.0)
    size = _size(m.shape)
    with quad.QuadRenderer(container, filter) as renderer:
        for leading in LEADING[m.dims]:
            points = quad.pixel_points(m.dims, size, leading).reshape(-1, m.dims)
            for level in range(m.levels + 1):
                got = renderer.render(size, level, leading).reshape(-1, m.channels)
                want = sample(container, points, level, filter)
                walked = sample(raw, points, level, filter)
                where = f"{name} {filter} level {level} at {leading}"
                if m.mask_channel is not None:
                    k = m.mask_channel
                    assert np.abs(got[:, k] - walked[:, k]).max() <= 1e-6, where
                    sure = np.abs(walked[:, k] - 0.5) > 1e-5
                else:
                    sure = np.ones(points.shape[0], bool)
                out = drop_mask(m, got)
                assert np.array_equal(np.isnan(out)[sure], np.isnan(want)[sure]), where
                both = sure[:, None] & np.isfinite(out) & np.isfinite(want)
                both &= (out != -9999.0) & (want != -9999.0)
                if m.transform["type"] == "asinh":
                    unit = np.abs(want[both]) + scale
                else:
                    unit = float(np.ptp(want[both])) if both.any() else 1.0
                rel = np.abs(out.astype(np.float64) - want)[both] / unit
                assert rel.max(initial=0) <= 1e-5, f"{where}: {rel.max():.3g}"
                void = sure[:, None] & (want == -9999.0)
                assert (out[void] == -9999.0).all(), where


@pytest.mark.gl
def test_v3_glsl_es_300(quad: ModuleType):
    """The inverse (mix with a bvec4) and wt_valid compile as GLSL ES 3.00 too."""
    try:
        es = HeadlessContext(es=True)
    except GLUnavailable as exc:
        pytest.skip(f"no OpenGL ES 3 context: {exc}")
    try:
        container, _ = _v3("2d-asinh-voids-f16-opponent")
        m = container.manifest
        size = _size(m.shape)
        points = quad.pixel_points(m.dims, size).reshape(-1, m.dims)
        with quad.QuadRenderer(container, "nearest", "300 es") as renderer:
            got = renderer.render(size).reshape(-1, m.channels)
        want = sample(container, points)
        from wavetex.encoder.decoder import drop_mask

        out = drop_mask(m, got)
        assert np.array_equal(np.isnan(out), np.isnan(want))
        ok = np.isfinite(want)
        scale = m.transform["scale"]
        assert (np.abs(out[ok] - want[ok]) / (np.abs(want[ok]) + scale)).max() <= 1e-5
    finally:
        es.close()
