"""Numerical stress cases: every decoder against a float64 walk and the error budget.

Each :class:`Case` builds data meant to break float32 decoding (HDR ranges, subnormals,
the f16 limit, near-constant data, large offsets, deep trees, high frequencies,
quantization extremes, error growth across levels; format version 3: the asinh transform
near its scale, at the largest finite values and at tiny and huge scales, and voids:
random holes, an all-void dataset, a void tile), encodes it and checks, at random
points (and, for sparse trees, points inside the detail), every decoder against
:func:`wavetex.check.reference.reference_sample`'s per-point bound. The ``encode`` row
holds the float64 walk against the source to the encoder's budget (docs/error_budget.md);
``rint`` rows check lossless integer sources round back exactly.

``CASES`` has a ``ci`` size (seconds in all) and a ``full`` size (``python -m
wavetex.bench.stress``, minutes: 1D 2**20, 2D 16384**2).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from wavetex.check.reference import (
    SAFETY,
    U32,
    Float64Walk,
    a_priori_bound,
    reference_sample,
)
from wavetex.check.validate import Check, check_points, check_render
from wavetex.encoder.container import ColorTransform, Container, Quant
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.errors import InputError
from wavetex.encoder.haar import MAX_ABS
from wavetex.encoder.vocabulary import FILTERS, Filter

Make = Callable[[np.random.Generator, bool], NDArray]
U16 = 2.0**-11  # float16 unit roundoff
SUB32 = 2.0**-149  # float32 subnormal quantum


@dataclass(frozen=True)
class Case:
    name: str
    make: Make  # (rng, full) -> data (*shape, C)
    options: EncodeOptions
    note: str = ""
    hot: Callable[[tuple[int, ...]], tuple[NDArray, NDArray]] | None = None  # boxes to sample
    exact_rint: bool = False  # lossless integer source: rint(decoded) == source


@dataclass
class Row:
    case: str
    decoder: str
    worst: float
    bound: float
    ratio: float  # worst error / per-point bound
    passed: bool
    note: str = ""


@dataclass
class Result:
    case: Case
    rows: list[Row] = field(default_factory=list)
    levels: int = 0
    shape: tuple[int, ...] = ()
    quant: str = ""
    nodes: int = 0


def _grid(shape: tuple[int, ...]) -> list[NDArray]:
    return list(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij", sparse=True))


def _walsh(shape: tuple[int, ...]) -> NDArray:
    """Sum over bit k of the coordinates of (-1)**(sum of bit k): a detail of magnitude 1
    on the all-ones slot at every level, so every level adds as much as it can."""
    grids = _grid(shape)
    levels = max(max(s - 1, 1).bit_length() for s in shape)
    out = np.zeros(shape)
    for k in range(levels):
        out = out + (1 - 2 * (sum((g >> k) & 1 for g in grids) & 1))
    return out


def _size(full: bool, ci: int, big: int) -> int:
    return big if full else ci


_LOSSLESS = EncodeOptions(lossless=True, base_levels=0)


def _kept(quant: Quant, base: int = 0, color: ColorTransform = "none") -> EncodeOptions:
    return EncodeOptions(threshold=0.0, quant=quant, base_levels=base, color=color)


def _asinh(quant: Quant | None, color: ColorTransform = "none") -> EncodeOptions:
    """Every detail kept (``quant`` None: lossless f32), coded in the asinh domain."""
    if quant is None:
        return EncodeOptions(lossless=True, base_levels=0, transform="asinh")
    return EncodeOptions(threshold=0.0, quant=quant, color=color, transform="asinh")


def _voids(
    quant: Quant, nodata: float | None = None, transform: Literal["none", "asinh"] = "none"
) -> EncodeOptions:
    return EncodeOptions(
        threshold=0.0, quant=quant, color="none", nodata=nodata, transform=transform
    )


def _near_scale(r: np.random.Generator, full: bool) -> NDArray:
    """Signed 10**U(-4, 0): the default scale (median * 2**-7) falls inside the data, so
    values below, at and above s (the linear and the log part of asinh) all occur."""
    s = _size(full, 64, 1024)
    sign = np.where(r.random((s, s, 1)) < 0.3, -1.0, 1.0)
    data = sign * 10.0 ** r.uniform(-4, 0, (s, s, 1))
    data[: s // 8] = 0.0  # zeros too
    return data.astype(np.float32)


def _asinh_limit(r: np.random.Generator, full: bool) -> NDArray:
    """10**U(-3, 0) * 2**123 with random signs: the largest finite values the encoder
    takes, where exp(y + ln s) is near 2**124 (no float32 overflow)."""
    s = _size(full, 32, 256)
    sign = np.where(r.random((s, s, 1)) < 0.5, -1.0, 1.0)
    data = sign * 10.0 ** r.uniform(-3, 0, (s, s, 1)) * MAX_ABS
    data[0, 0], data[-1, -1] = MAX_ABS, -MAX_ABS
    return data.astype(np.float32)


def _tiny_scale(r: np.random.Generator, full: bool) -> NDArray:
    """1e-30 * 10**U(-3, 3): s about 1e-32, ln s about -73."""
    s = _size(full, 64, 512)
    return (1e-30 * 10.0 ** r.uniform(-3, 3, (s, s, 1))).astype(np.float32)


def _huge_scale(r: np.random.Generator, full: bool) -> NDArray:
    """1e30 * 10**U(-3, 3): s about 1e28, ln s about +64."""
    s = _size(full, 64, 512)
    return (1e30 * 10.0 ** r.uniform(-3, 3, (s, s, 1))).astype(np.float32)


def _hdr_rgb(r: np.random.Generator, full: bool) -> NDArray:
    """HDR radiance 10**U(-6, 6) in three channels over a smooth field (BRDF-like range)."""
    s = _size(full, 48, 512)
    i, j = _grid((s, s))
    field = np.stack([np.sin(i / 7 + c) * np.cos(j / 5) * 6 for c in range(3)], -1)
    return (10.0 ** (field + 0.3 * r.standard_normal((s, s, 3)))).astype(np.float32)


def _holes(r: np.random.Generator, full: bool) -> NDArray:
    """Smooth data with 30% of the samples NaN, at random."""
    s = _size(full, 64, 1024)
    i, j = _grid((s, s))
    data = (100 * np.sin(i / 9) * np.cos(j / 13) + r.random((s, s)))[..., None]
    data[r.random((s, s)) < 0.3] = np.nan
    return data.astype(np.float32)


def _hdr_holes(r: np.random.Generator, full: bool) -> NDArray:
    data = _hdr_rgb(r, full)
    data[r.random(data.shape[:-1]) < 0.2] = np.nan
    return data


def _all_void(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 32, 512)
    return np.full((s, s, 1), -32768, np.int16)


def _void_tile(r: np.random.Generator, full: bool) -> NDArray:
    """An int16 DEM-like field with a void tile (-32768) and scattered void samples."""
    s = _size(full, 128, 2048)
    i, j = _grid((s, s))
    data = 600 + 1200 * np.sin(i / 17) * np.cos(j / 23) + 40 * r.standard_normal((s, s))
    data[s // 4 : s // 2, s // 8 : s // 8 + s // 4] = -32768
    data[r.random((s, s)) < 0.01] = -32768
    return data[..., None].astype(np.int16)


def _void_tile_hot(shape: tuple[int, ...]) -> tuple[NDArray, NDArray]:
    """Points across the void tile's edges (where a linear blend meets the voids)."""
    s = shape[0]
    lo = np.array([[s // 4 - 4, s // 8 - 4]]) / s
    return lo, lo + np.array([[s // 4 + 8, s // 4 + 8]]) / s


def _voids_3d(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 24, 128)
    data = 10.0 ** r.uniform(-2, 2, (s, s, s, 1))
    data[r.random((s, s, s)) < 0.25] = np.inf
    return data.astype(np.float32)


def _hdr(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 64, 1024)
    return (10.0 ** r.uniform(-8, 8, (s, s, 1))).astype(np.float32)


def _subnormal(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 64, 512)
    return (r.random((s, s, 1)) * 1e-39).astype(np.float32)


def _f16_limit(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 64, 512)
    return (65504.0 + r.uniform(-3e4, 3e4, (s, s, 2))).astype(np.float32)


def _tiny(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 64, 512)
    return (r.random((s, s, 1)) * 1e-30).astype(np.float32)


def _f32_limit(r: np.random.Generator, full: bool) -> NDArray:
    """U(-1, 1) * 2**123, both ends of the limit included."""
    s = _size(full, 16, 256)
    data = (r.uniform(-1, 1, (s, s, 1)) * MAX_ABS).astype(np.float32)
    data[0, 0], data[-1, -1] = MAX_ABS, -MAX_ABS
    return data


def _f32_limit_4d(r: np.random.Generator, full: bool) -> NDArray:
    """+-2**123 with random signs, G opposite to R and B: opponent chroma at 4/3 of the
    limit, details as large as the data at every level, in 4D (16 terms per level)."""
    s = _size(full, 8, 16)
    sign = np.where(r.random((s,) * 4) < 0.5, -1.0, 1.0)
    return (MAX_ABS * np.stack([sign, -sign, sign], -1)).astype(np.float32)


def _near_constant(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 64, 1024)
    return (1.0 + 1e-6 * r.standard_normal((s, s, 1))).astype(np.float32)


def _offset(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 64, 1024)
    return (1e6 + r.random((s, s, 1))).astype(np.float32)


def _deep_1d(r: np.random.Generator, full: bool) -> NDArray:
    return r.standard_normal((1 << _size(full, 16, 20), 1)).astype(np.float32)


def _sparse_2d(s: int) -> NDArray:
    """Piecewise constant u8 (zero details) with a noise and a checkerboard patch."""
    data = np.full((s, s, 1), 64, np.uint8)
    data[: s // 2, s // 2 :] = 192
    a, w = s // 3, 64
    rng = np.random.default_rng(s)
    data[a : a + w, a : a + w, 0] = rng.integers(0, 256, (w, w), dtype=np.uint8)
    i, j = _grid((w, w))
    data[-w - 1 : -1, 5 : 5 + w, 0] = 255 * ((i + j) & 1)
    return data


def _deep_2d(r: np.random.Generator, full: bool) -> NDArray:
    return _sparse_2d(_size(full, 512, 16384))


def _deep_hot(shape: tuple[int, ...]) -> tuple[NDArray, NDArray]:
    s, a, w = shape[0], shape[0] // 3, 64
    lo = np.array([[a, a], [s - w - 1, 5]]) / s
    return lo, lo + w / s


def _checker(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 128, 2048)
    i, j = _grid((s, s))
    return (1000.0 * (1 - 2 * ((i + j) & 1)))[..., None].astype(np.float32)


def _noise_3d(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 24, 128)
    return r.uniform(-1e3, 1e3, (s, s, s, 1)).astype(np.float32)


def _noise_4d(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 8, 24)
    return r.uniform(-1, 1, (s, s, s, s, 3)).astype(np.float32)


def _spike(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 64, 512)
    data = 1e-3 * r.standard_normal((s, s, 1))
    data[s // 2, s // 3] = 1e3
    return data.astype(np.float32)


def _growth_4d(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 16, 32)
    return (1e3 + 1e2 * _walsh((s,) * 4))[..., None].astype(np.float32)


def _growth_1d(r: np.random.Generator, full: bool) -> NDArray:
    return (1e3 * _walsh((1 << _size(full, 14, 20),)))[:, None].astype(np.float32)


def _rgb(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 48, 512)
    i, j = _grid((s, s))
    base = np.stack([np.sin(i / 5 + c) * np.cos(j / 7) for c in range(3)], -1)
    return (base * 100 + r.random((s, s, 3))).astype(np.float32)


def _rgba_u8(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 48, 512)
    return r.integers(0, 256, (s, s, 4), dtype=np.uint8)


def _u8_src(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 128, 4096)
    return r.integers(0, 256, (s, s, 1), dtype=np.uint8)


def _u16_src(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 64, 2048)
    return r.integers(0, 65536, (s, s, 1), dtype=np.uint16)


def _u16_3d(r: np.random.Generator, full: bool) -> NDArray:
    s = _size(full, 24, 128)
    return r.integers(0, 65536, (s, s, s, 1), dtype=np.uint16)


# The data makers above take (rng, full): full size or CI size (see _size).
def _cases() -> list[Case]:
    return [
        Case("hdr-1e-8..1e8-f32", _hdr, _LOSSLESS, "10**U(-8, 8), lossless"),
        Case("hdr-1e-8..1e8-f16", _hdr, _kept("f16")),
        Case("subnormal-f32", _subnormal, _LOSSLESS, "U(0, 1e-39): float32 subnormals"),
        Case("subnormal-f16", _subnormal, _kept("f16")),
        Case("tiny-1e-30-f32", _tiny, _LOSSLESS, "U(0, 1e-30): normal floats, d**2 underflows"),
        Case("f32-limit-f32", _f32_limit, _LOSSLESS, "U(-1, 1) 2**123: the largest data accepted"),
        Case("f32-limit-4d-opponent-u8", _f32_limit_4d, _kept("u8", 0, "opponent"), "+-2**123"),
        Case("f32-limit-4d-f16", _f32_limit_4d, _kept("f16"), "+-2**123, 4D RGB"),
        Case("f16-limit-f16", _f16_limit, _kept("f16", 1), "65504 +- 3e4, 2 channels"),
        Case("near-constant-f32", _near_constant, _LOSSLESS, "1 + 1e-6 N(0, 1)"),
        Case("near-constant-f16", _near_constant, _kept("f16")),
        Case("near-constant-u8", _near_constant, _kept("u8")),
        Case("offset-1e6-f32", _offset, _LOSSLESS, "1e6 + U(0, 1): float32 cancellation"),
        Case("deep-1d-f32", _deep_1d, _LOSSLESS, "N(0, 1), 2**16 (full 2**20)"),
        Case("deep-1d-u8", _deep_1d, _kept("u8")),
        Case("deep-2d-f16", _deep_2d, _kept("f16"), "sparse u8 512**2 (full 16384**2)", _deep_hot),
        Case("checkerboard-f32", _checker, _LOSSLESS, "+-1000, finest level only"),
        Case("checkerboard-u8", _checker, _kept("u8", 2)),
        Case("noise-3d-f32", _noise_3d, _LOSSLESS, "U(-1e3, 1e3)"),
        Case("noise-4d-rgb-f16", _noise_4d, _kept("f16", 1, "opponent"), "opponent colors"),
        Case("spike-u8", _spike, _kept("u8"), "1e-3 noise, one 1e3 spike: u8 step"),
        Case("spike-f16", _spike, _kept("f16"), "f16 subnormal slots"),
        Case("growth-4d-f32", _growth_4d, _LOSSLESS, "Walsh sum: a full detail at every level"),
        Case("growth-4d-u8", _growth_4d, _kept("u8")),
        Case("growth-1d-f32", _growth_1d, _LOSSLESS, "Walsh sum, 2**14 (full 2**20)"),
        Case("rgb-opponent-f16", _rgb, _kept("f16", 2, "opponent")),
        Case("rgba-u8-opponent", _rgba_u8, _kept("u8", 1, "opponent")),
        Case("u8-source-f32", _u8_src, _LOSSLESS, "lossless u8 source", exact_rint=True),
        Case("u16-source-f32", _u16_src, _LOSSLESS, "lossless u16 source", exact_rint=True),
        Case("u16-3d-source-f32", _u16_3d, _LOSSLESS, "lossless u16 3D source", exact_rint=True),
        Case("asinh-near-scale-f32", _near_scale, _asinh(None), "signed 10**U(-4, 0), zeros"),
        Case("asinh-near-scale-f16", _near_scale, _asinh("f16")),
        Case("asinh-near-scale-u8", _near_scale, _asinh("u8")),
        Case("asinh-limit-f32", _asinh_limit, _asinh(None), "+-10**U(-3, 0) 2**123"),
        Case("asinh-limit-u8", _asinh_limit, _asinh("u8")),
        Case("asinh-tiny-scale-f32", _tiny_scale, _asinh(None), "1e-30 10**U(-3, 3)"),
        Case("asinh-tiny-scale-u8", _tiny_scale, _asinh("u8")),
        Case("asinh-huge-scale-f16", _huge_scale, _asinh("f16"), "1e30 10**U(-3, 3)"),
        Case("asinh-hdr-rgb-opponent-u8", _hdr_rgb, _asinh("u8", "opponent"), "10**U(-6, 6) RGB"),
        Case("asinh-hdr-rgb-f16", _hdr_rgb, _asinh("f16")),
        Case("voids-holes-f16", _holes, _voids("f16"), "30% NaN at random"),
        Case("voids-holes-u8", _holes, _voids("u8")),
        Case("voids-hdr-asinh-u8", _hdr_holes, _voids("u8", None, "asinh"), "HDR RGB, 20% NaN"),
        Case("voids-all-u8", _all_void, _voids("u8", -32768.0), "int16, every sample void"),
        Case(
            "voids-tile-u8",
            _void_tile,
            _voids("u8", -32768.0),
            "int16 DEM, a void tile and 1% void samples",
            _void_tile_hot,
        ),
        Case("voids-3d-asinh-f16", _voids_3d, _voids("f16", None, "asinh"), "3D, 25% Inf"),
    ]


CASES = {case.name: case for case in _cases()}


def encode_bound(walk: Float64Walk, texels: NDArray[np.int64], peak: float) -> NDArray:
    """Per point: the budget for float64(decoded) - source at finest ``texels`` ``(M, n)``:
    the lossless transform ``1.01 h (Z-1) (u max|x| + 2**-149)`` plus each coefficient's
    rounding on the walk (f16: ``2**-11 |d| + 2**-25 scale``; u8: ``scale / 2``)."""
    m = walk.m
    z, b, h = 1 << m.dims, m.base_levels, m.levels
    out = np.full((texels.shape[0], m.channels), SAFETY * h * (z - 1) * (U32 * peak + SUB32))
    if m.quant == "f32":
        return out
    shift = h - b
    p = texels >> shift
    node = z + np.ravel_multi_index(tuple(p.T), m.level_shape(b))
    for lv in range(shift):
        d = np.abs(walk.coefficients(node, lv))
        scale = walk.scales[lv].reshape(m.channels, z - 1)
        stored = node >= z
        if m.quant == "f16":
            step = U16 * (1 + 2 * U16) * d + 2.0**-25 * scale
        else:
            step = 0.5 * (1 + 2.0**-16) * np.broadcast_to(scale, d.shape)
        out += np.where(stored[:, None], step.sum(axis=2), 0.0)
        if lv + 1 < shift:
            bits = (texels >> (shift - 1 - lv)) & 1
            q = (bits << np.arange(m.dims - 1, -1, -1)).sum(axis=1)
            node = walk.child(node, q)
    return out


def _points(case: Case, shape: tuple[int, ...], count: int, rng: np.random.Generator) -> NDArray:
    pts = rng.random((count, len(shape)))
    if case.hot is not None:
        lo, hi = case.hot(shape)
        box = rng.integers(0, lo.shape[0], count // 2)
        pts[: count // 2] = lo[box] + rng.random((count // 2, len(shape))) * (hi[box] - lo[box])
    return pts


def _row(case: str, decoder: str, check: Check, bound: float, note: str = "") -> Row:
    worst, ratio = check.worst(decoder)
    return Row(case, decoder, worst, bound, ratio, ratio <= 1.0 and worst <= bound, note)


def run_case(
    case: Case,
    full: bool = False,
    points: int = 2000,
    gl: bool = False,
    filters: Sequence[Filter] = FILTERS,
    seed: int = 0,
) -> Result:
    """Encode the case and check every decoder (``gl``: also the GLSL quad render)."""
    rng = np.random.default_rng(seed)
    data = case.make(rng, full)
    try:
        container: Container = encode(data, case.options).container()
    except (ValueError, FloatingPointError, RuntimeWarning) as exc:
        note = f"{type(exc).__name__}: {exc}".replace("|", "/")[:120]
        row = Row(case.name, "encode", math.inf, 0.0, math.inf, False, note)
        return Result(case, [row], shape=data.shape[:-1])
    m = container.manifest
    result = Result(case, levels=m.levels, shape=m.shape, quant=m.quant, nodes=m.node_count)
    walk = Float64Walk(container)
    pts = _points(case, m.shape, points, rng)
    for filter in filters:
        check = check_points(container, pts, None, filter)
        ref = check.reference
        for name in check.values:
            bound = a_priori_bound(m, m.levels, ref.partial, ref.coeff, filter)
            result.rows.append(
                _row(case.name, f"{name} {filter}", _rename(check, name, filter), bound)
            )
        if gl:
            render = check_render(container, None, filter)
            rref = render.reference
            bound = a_priori_bound(m, m.levels, rref.partial, rref.coeff, filter)
            result.rows.append(
                _row(
                    case.name,
                    f"glsl {filter}",
                    _rename(render, "glsl", filter),
                    bound,
                    "quad render",
                )
            )
    if m.color_transform == "none":
        result.rows.append(_encode_row(case, walk, data, pts))
    if case.exact_rint:
        from wavetex.encoder.decoder import decode

        worst = float(np.abs(np.rint(decode(container)) - data).max())
        result.rows.append(
            Row(case.name, "numpy decode, rint", worst, 0.0, 0.0, worst == 0.0, "exact")
        )
    return result


def _encode_row(case: Case, walk: Float64Walk, data: NDArray, pts: NDArray) -> Row:
    """The float64 walk against the source at the finest texels of ``pts``: in the coded
    domain the budget of :func:`encode_bound` (plus, for asinh, the forward transform's
    float32 rounding ``u |y|``), carried to source units as ``s cosh(|y| + b) b``; a void
    sample must come back void, a valid one valid."""
    m = walk.m
    shape = np.array(m.shape)
    texels = np.minimum(np.floor(pts * shape).astype(np.int64), shape - 1)
    source = data[tuple(texels.T)].astype(np.float64)
    valid = np.isfinite(source).all(axis=-1)
    if m.nodata is not None and m.nodata["value"] is not None:
        valid &= ~(source == m.nodata["value"]).all(axis=-1)
    ref = reference_sample(walk, (texels + 0.5) / shape)
    wrong_void = int(np.count_nonzero((ref.void if ref.void is not None else False) == valid))
    ok_source = np.where(valid[:, None], source, 0.0)
    all_valid = data[np.isfinite(data).all(axis=-1)] if data.dtype.kind == "f" else data
    if m.transform["type"] == "asinh":
        scale = float(m.transform["scale"])
        coded = np.arcsinh(ok_source / scale)
        top = float(np.abs(np.arcsinh(all_valid.astype(np.float64) / scale)).max(initial=0))
        b = encode_bound(walk, texels, top)[:, : m.data_channels] + U32 * np.abs(coded)
        allowed = scale * np.cosh(np.abs(coded) + b) * b
    else:
        top = float(np.abs(all_valid.astype(np.float64)).max(initial=0))
        allowed = encode_bound(walk, texels, top)[:, : m.data_channels]
    err = np.where(valid[:, None], np.abs(ref.values - ok_source), 0.0)
    ratio = float((err / allowed).max(initial=0))
    note = f"{wrong_void} void/valid mismatches" if wrong_void else ""
    return Row(
        case.name,
        "encode (float64 vs source)",
        float(err.max(initial=0)),
        float(allowed.max(initial=0)),
        ratio,
        ratio <= 1.0 and not wrong_void,
        note,
    )


def _rename(check: Check, name: str, filter: str) -> Check:
    return Check({f"{name} {filter}": check.values[name]}, check.reference)


_LIMIT = np.float32(MAX_ABS), np.float32(np.inf)


def refused_rows() -> list[Row]:
    """NaN and Inf are nodata by default (decoded as NaN, the rest exact) and replaced on
    request; data beyond the encoder's limit (|x| > 2**123) is refused with a one-line
    InputError."""
    from wavetex.encoder.decoder import decode

    rows = []
    for label, bad in (("nan", np.nan), ("inf", np.inf), ("-inf", -np.inf)):
        data = np.ones((16, 16, 1), np.float32)
        data[3, 5] = bad
        out = decode(encode(data, EncodeOptions(lossless=True)).container())
        void = bool(np.isnan(out[3, 5, 0])) and int(np.isnan(out).sum()) == 1
        replaced = decode(encode(data, EncodeOptions(lossless=True, nonfinite=0.0)).container())
        ok = void and replaced[3, 5, 0] == 0.0 and bool(np.isfinite(replaced).all())
        note = "nodata by default (NaN back there only); nonfinite=0 decodes 0 there"
        rows.append(Row(f"{label}-nodata", "encode", 0.0, 0.0, 0.0, ok, note))
    rng = np.random.default_rng(0)
    for label, data in (
        ("beyond-limit-refused", rng.uniform(2e38, 3.4e38, (16, 16, 1)).astype(np.float32)),
        ("float64-beyond-f32-refused", np.full((4, 4, 1), -1e300)),
        ("limit-next-float-refused", np.full((4, 4, 1), np.nextafter(*_LIMIT), np.float32)),
    ):
        try:
            encode(data, EncodeOptions(lossless=True))
            message = ""
        except InputError as exc:
            message = str(exc)
        ok = "2**123" in message and "\n" not in message
        note = "InputError naming the limit abs(x) <= 2**123, one line"
        rows.append(Row(label, "encode", 0.0, 0.0, 0.0, ok, note))
    return rows


def _fmt(v: float) -> str:
    return "0" if v == 0 else f"{v:.3g}"


def table(results: Sequence[Result], extra: Sequence[Row] = ()) -> str:
    """The markdown table of every row."""
    lines = [
        "| case | data | decoder | worst error | bound | worst err / point bound | pass |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        info = f"{'x'.join(map(str, r.shape))}, h={r.levels}, {r.quant}, {r.nodes} nodes" + (
            f"; {r.case.note}" if r.case.note else ""
        )
        for row in r.rows:
            if row.note and row.decoder == "encode":
                info = f"{'x'.join(map(str, r.shape))}; {r.case.note}; {row.note}"
            lines.append(
                f"| {row.case} | {info} | {row.decoder} | {_fmt(row.worst)} | "
                f"{_fmt(row.bound)} | {_fmt(row.ratio)} | "
                f"{'yes' if row.passed else '**NO**'} |"
            )
    for row in extra:
        lines.append(
            f"| {row.case} | {row.note} | {row.decoder} | - | - | - | "
            f"{'yes' if row.passed else '**NO**'} |"
        )
    return "\n".join(lines)
