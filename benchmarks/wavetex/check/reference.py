"""The float64 reference walk and its float32 error bound (docs/error_budget.md).

:func:`reference_sample` evaluates the walk of ``docs/format.md`` in float64 over a
container's blobs (written here from the document, independent of the numpy, ONNX and
GLSL decoders it checks) and, per point and per channel (:attr:`Reference.bound`), the
bound of float32 decoding accumulated along the point's own walk: with ``u = 2**-24``
(float32 unit roundoff), ``Z = 2**n``,

    |err| <= 1.01 * (u * sum_levels [(Z-1) * (|v_l| + sum_j |d_j|) + q * sum_j |d_j|]
             + ops * 2**-126)

``v_l`` the partial sum before node level ``l``, ``d_j`` its dequantized coefficients,
``q`` = 1 for u8 (the dequantization product rounds), ``ops`` the float32 operations (an
absolute term for subnormals, flushed or not); then through linear weights and the color
inverse as in the budget. :func:`a_priori_bound` is the same with the maxima.

Format version 3 (docs/error_budget.md, "The value transform and nodata"): for an asinh
container the walk's (coded) value ``y`` and bound ``b`` become ``x = s sinh(y)`` and the
relative bound ``s cosh(|y| + b) b`` plus the float32 inverse's own roundings
(:func:`inverse_bound`); with nodata the values are the data channels, the nodata value
where the mask is below 0.5, and points whose mask lies within its bound of 0.5
(:attr:`Reference.ambiguous`: a linear blend across a void's edge) may go either way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import product

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder import color
from wavetex.encoder.container import Container, Manifest
from wavetex.encoder.tree import WORD_BITS
from wavetex.encoder.vocabulary import Filter

U32 = 2.0**-24  # float32 unit roundoff (eps32 / 2)
TINY = 2.0**-126  # smallest normal float32: what one flushed subnormal can lose
SAFETY = 1.01  # first-order bound: the neglected O(u^2) terms
OPPONENT_INVERSE = color.OPPONENT_INVERSE.astype(np.float64)  # exact: entries 0, +-1, 0.5
ULP = 2.0**-23  # float32 ulp of 1: relative spacing at most this


@dataclass(frozen=True)
class Reference:
    """A float64 walk: ``values`` and the per-point float32 error ``bound``, both ``(m, D)``
    (D: the data channels, in source units); ``partial`` and ``coeff``: the largest
    |partial sum| and |coefficient| it met (coded domain). With nodata, ``void`` ``(m,)``
    marks the points whose value is the nodata value (bound 0) and ``ambiguous`` ``(m,)``
    those whose mask lies within its bound of 0.5 (either answer is right)."""

    values: NDArray[np.float64]
    bound: NDArray[np.float64]
    partial: float
    coeff: float
    void: NDArray[np.bool_] | None = None
    ambiguous: NDArray[np.bool_] | None = None


class Float64Walk:
    """The walk of format.md in float64 over a container's blobs (dequantized exactly)."""

    def __init__(self, container: Container) -> None:
        self.c, self.m = container, container.manifest
        m = self.m
        self.scales = np.asarray(m.scales, np.float64).reshape(len(m.level_nodes), m.coefficients)
        self.textures = [
            (container.blob(t.blob).reshape(-1, t.components), t.first, t.components, t.levels)
            for t in m.coeff_textures
        ]
        # format version 5: the last fine_levels node levels, 4-bit nibbles two a byte
        # from row fine_start (docs/format.md "Version 5"), unpacked here on their own
        self.coarse = len(m.level_nodes) - m.fine_levels
        self.fine_start = m.level_nodes[self.coarse][0] if m.fine_levels else m.node_count
        self.fine = [
            (container.blob(f.blob).reshape(-1, f.components), f.first, f.components, f.levels)
            for f in m.fine_textures
        ]
        self.words = container.blob("children").reshape(-1, 2).astype(np.int64)
        self.base = [container.base_level(lv).astype(np.float64) for lv in range(m.base_levels + 1)]
        z = 1 << m.dims
        q = np.arange(z)[:, None] & np.arange(1, z)[None, :]
        self.signs = 1.0 - 2.0 * (np.bitwise_count(q) & 1)  # (Z, Z-1)

    def child(self, node: NDArray[np.int64], q: NDArray[np.int64]) -> NDArray[np.int64]:
        """Child ``q`` of each ``node``: ``first_group + Z * (rank + bits below)`` where the
        node's bit in its child word is set (``WORD_BITS`` nodes a word), else the zero
        group's ``q``."""
        mask, rank = self.words[node // WORD_BITS].T
        bit = node % WORD_BITS
        has = (mask >> bit) & 1
        below = np.bitwise_count(mask & ((1 << bit) - 1))
        return has * (self.m.first_group + self.m.zero_nodes * (rank + below)) + q

    def coefficients(self, node: NDArray[np.int64], lv: int) -> NDArray[np.float64]:
        """``(M, C, Z-1)`` float64 coefficients of ``node`` at node level ``b + lv``."""
        m = self.m
        out = np.zeros((node.size, m.coefficients), np.float64)
        for stored, first, comps, levels in self.textures:
            if lv < levels:
                out[:, first : first + comps] = stored[node].astype(np.float64)
        for packed, first, comps, levels in self.fine:
            if 0 <= lv - self.coarse < levels:
                j = node - self.fine_start
                inside = j >= 0  # a walk in the zero group reads zeros
                byte = packed[np.where(inside, j, 0) // 2].astype(np.int64)
                nibble = (byte >> (4 * (np.where(inside, j, 0) % 2))[:, None]) & 15
                value = np.where(nibble >= 8, nibble - 16, nibble).astype(np.float64)
                out[:, first : first + comps] = np.where(inside[:, None], value, 0.0)
        out *= self.scales[lv]
        return out.reshape(node.size, m.channels, (1 << m.dims) - 1)

    def texels(self, t: NDArray[np.int64], level: int) -> tuple[NDArray, NDArray, float, float]:
        """Values, bound, max |partial sum| and |coefficient| at texels ``(M, n)``."""
        m = self.m
        b, dims, z = m.base_levels, m.dims, 1 << m.dims
        if level <= b:
            v = self.base[level][tuple(t.T)]
            return v, np.zeros_like(v), float(np.abs(v).max(initial=0)), 0.0
        shift = level - b
        p = t >> shift
        value = self.base[b][tuple(p.T)]
        node = z + np.ravel_multi_index(tuple(p.T), m.level_shape(b))
        cond = np.zeros_like(value)
        partial, coeff = float(np.abs(value).max(initial=0)), 0.0
        rounds = 1.0 if m.quant == "u8" else 0.0
        for lv in range(shift):
            bits = (t >> (shift - 1 - lv)) & 1
            q = (bits << np.arange(dims - 1, -1, -1)).sum(axis=1)
            d = self.coefficients(node, lv)
            total = np.abs(d).sum(axis=2)
            cond += (z - 1) * (np.abs(value) + total) + rounds * total
            value = value + (d * self.signs[q][:, None, :]).sum(axis=2)
            partial = max(partial, float(np.abs(value).max(initial=0)))
            coeff = max(coeff, float(np.abs(d).max(initial=0)))
            if lv + 1 < shift:
                node = self.child(node, q)
        ops = shift * 2 * z + 4
        return value, SAFETY * (U32 * cond + ops * TINY), partial, coeff


def reference_sample(
    container: Container | Float64Walk,
    points: NDArray[np.floating],
    level: int | None = None,
    filter: Filter = "nearest",
) -> Reference:
    """The float64 walk at normalized ``points`` ``(m, n)`` with its float32 error bound."""
    walk = container if isinstance(container, Float64Walk) else Float64Walk(container)
    m = walk.m
    level = m.levels if level is None else level
    pts = np.asarray(points, np.float64).reshape(-1, m.dims)
    size = np.array(m.level_shape(level), np.int64)
    t = pts * (np.array(m.shape, np.float64) / 2.0 ** (m.levels - level))
    if filter == "nearest":
        texels = np.clip(np.floor(t).astype(np.int64), 0, size - 1)
        values, bound, partial, coeff = walk.texels(texels, level)
    else:
        t = t - 0.5
        lo = np.floor(t)
        frac = t - lo
        values = np.zeros((pts.shape[0], m.channels))
        bound, mags, weighted = np.zeros_like(values), np.zeros_like(values), np.zeros_like(values)
        partial = coeff = 0.0
        for corner in product((0, 1), repeat=m.dims):
            c = np.array(corner)
            tap = np.clip(lo.astype(np.int64) + c, 0, size - 1)
            w = np.prod(np.where(c == 1, frac, 1 - frac), axis=1)[:, None]
            v, bd, pa, co = walk.texels(tap, level)
            values += w * v
            bound += w * bd
            mags += np.abs(v)
            weighted += w * np.abs(v)
            partial, coeff = max(partial, pa), max(coeff, co)
        z = 1 << m.dims
        # blend: Z roundings of the weighted sum; weights off by <= 3n u each (absolute)
        bound += SAFETY * U32 * (z * weighted + 3 * m.dims * mags)
    if m.color_transform == "opponent":
        inv = np.abs(OPPONENT_INVERSE)
        rgb = values[:, :3] @ OPPONENT_INVERSE.T
        extra = SAFETY * 2 * U32 * (np.abs(values[:, :3]) @ inv.T)
        bound = bound.copy()
        bound[:, :3] = bound[:, :3] @ inv.T + extra
        values = values.copy()
        values[:, :3] = rgb
    return to_source_units(m, values, bound, partial, coeff)


def exp_ulps(argument: NDArray | float) -> NDArray | float:
    """The accuracy of float32 ``exp`` the bound allows, in ulps: ``3 + 2 |argument|``, what
    the GLSL specification requires of ``exp`` (numpy and onnxruntime do better)."""
    return 3.0 + 2.0 * np.abs(argument)


def inverse_bound(
    y: NDArray[np.float64], b: NDArray[np.float64], scale: float
) -> NDArray[np.float64]:
    """Per value: the bound on float32 ``(exp(y' + ln s) - exp(ln s - y')) / 2`` against
    float64 ``s sinh(y)`` for a coded ``y'`` within ``b`` of ``y``: the propagated part
    ``s cosh(|y| + b) b`` plus the inverse's roundings (``ln s`` rounded to float32, each
    argument rounded once, each ``exp`` within :func:`exp_ulps`, the difference rounded
    once): ``s cosh(Y) (u (Y + 2 |ln s|) + ulps(Y + |ln s|) 2**-23) + u s sinh(Y)``,
    ``Y = |y| + b``; plus 2**-126 for a subnormal result."""
    ls = abs(math.log(scale))
    big = np.abs(y) + b
    cosh = scale * np.cosh(big)
    rounding = cosh * (U32 * (big + 2 * ls) + exp_ulps(big + ls) * ULP)
    rounding += U32 * scale * np.sinh(big)
    return cosh * b + SAFETY * rounding + TINY


def to_source_units(
    m: Manifest,
    values: NDArray[np.float64],
    bound: NDArray[np.float64],
    partial: float,
    coeff: float,
) -> Reference:
    """The walk's ``(M, C)`` values and bounds (after the color inverse) -> the data channels
    in source units (the transform's inverse in float64, :func:`inverse_bound`), the
    nodata value at void points."""
    void = ambiguous = None
    k = m.mask_channel
    if k is not None:
        void = values[:, k] < 0.5
        ambiguous = np.abs(values[:, k] - 0.5) <= bound[:, k]
    data, data_bound = values[:, : m.data_channels], bound[:, : m.data_channels]
    if m.transform["type"] == "asinh":
        scale = float(m.transform["scale"])
        data_bound = inverse_bound(data, data_bound, scale)
        data = scale * np.sinh(data)
    if void is not None:
        data = np.where(void[:, None], m.nodata_value, data)
        data_bound = np.where(void[:, None], 0.0, data_bound)
    return Reference(data, data_bound, partial, coeff, void, ambiguous)


def a_priori_bound(
    m: Manifest, level: int, partial: float, coeff: float, filter: Filter = "nearest"
) -> float:
    """The budget's closed form: ``1.01 * u * s * (Z-1) * (V + (Z-1+q) * D)`` (times the
    filter and color factors) plus the subnormal term; ``V = partial``, ``D = coeff``."""
    z, s = 1 << m.dims, max(level - m.base_levels, 0)
    q = 1 if m.quant == "u8" else 0
    walk = SAFETY * (U32 * s * (z - 1) * (partial + (z - 1 + q) * coeff) + (s * 2 * z + 4) * TINY)
    if filter == "linear":
        walk += SAFETY * U32 * (z + 3 * m.dims * z) * partial
    if m.color_transform == "opponent":
        walk = 2.5 * walk + SAFETY * 2 * U32 * 2.5 * partial
    if m.transform["type"] == "asinh":  # at the largest coded magnitude met
        top = 2.5 * partial if m.color_transform == "opponent" else partial
        y, b = np.array([top], np.float64), np.array([walk], np.float64)
        return float(inverse_bound(y, b, m.transform["scale"])[0])
    return walk
