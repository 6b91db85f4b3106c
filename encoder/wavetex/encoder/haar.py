"""The n-D Haar transform in the averaging convention, n = 1..4, any channel count.

Arrays are ``(*spatial, C)``: spatial axes in array order, channels last. One level of
the transform maps the averages ``A[L+1]`` (shape ``S[L+1]``) to the coarser averages
``A[L]`` and the details ``D[L]`` (shape ``(*S[L], K)``, ``K = (2**n - 1) * C``)::

    child q of node p  =  A[L][p] + sum_j  sign(j, q) * D[L][p, c*(2**n-1) + j-1]

with ``q`` and ``j`` bit masks over the axes (axis 0 is the most significant bit, so the
children of a node are in row-major order of their 2x..x2 block) and
``sign(j, q) = (-1) ** popcount(j & q)``. ``j = 0`` would be the average itself.

Shapes that are not powers of two: before each level, ``A[L+1]`` is extended to even
size per axis by repeating its last slice (per-level edge replication), so
``S[L] = ceil(S[L+1] / 2)`` and ``S[L] = ceil(s / 2**(h-L))`` for the input extent ``s``.
Repeated slices make every detail across the boundary exactly zero, so padding costs
nothing in the tree and never counts as error. ``h = max_i ceil(log2 s_i)``: at level 0
every axis has one texel.

``forward_level`` and ``inverse_level`` are an inverse pair.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.errors import InputError

MAX_DIMS = 4
MAX_CHANNELS = 4
# Largest |value| the encoder takes: every float32 sum of the transform and of the decoders'
# walks stays below 16 * (4/3) * 2**123 < 2**128 (docs/error_budget.md, "Range").
MAX_ABS = 2.0**123


def level_count(shape: tuple[int, ...]) -> int:
    """Number of levels ``h`` for a spatial ``shape``: the finest level index."""
    return max(max(math.ceil(math.log2(s)), 0) if s > 1 else 0 for s in shape)


def level_shape(shape: tuple[int, ...], levels: int, level: int) -> tuple[int, ...]:
    """Spatial shape of level ``level`` (0 = one texel per axis, ``levels`` = ``shape``)."""
    k = levels - level
    return tuple(-(-s // (1 << k)) for s in shape)


def sign_matrix(dims: int) -> NDArray[np.float32]:
    """``(2**dims, 2**dims - 1)`` float32: ``sign(j, q)`` for child ``q`` (row), detail ``j-1``."""
    q = np.arange(1 << dims)[:, None]
    j = np.arange(1, 1 << dims)[None, :]
    parity = np.vectorize(lambda v: bin(v).count("1") & 1)(q & j)
    return (1 - 2 * parity).astype(np.float32)


def child_offsets(dims: int) -> NDArray[np.int64]:
    """``(2**dims, dims)`` int64: the offset of child ``q`` per axis (axis 0 = high bit)."""
    q = np.arange(1 << dims)[:, None]
    return ((q >> (dims - 1 - np.arange(dims))[None, :]) & 1).astype(np.int64)


BAND_ELEMENTS = 1 << 19  # input elements per band: temporaries stay in cache


def child_positions(
    parent: NDArray[np.int64], shape: tuple[int, ...], child_shape: tuple[int, ...]
) -> NDArray[np.int64]:
    """``(m, 2**n)``: flat positions in ``child_shape`` of the children ``q`` of the nodes at
    flat positions ``parent`` of ``shape``; -1 for a child in the padding."""
    dims = len(shape)
    offsets = child_offsets(dims)
    out = np.zeros((parent.size, 1 << dims), np.int64)
    inside = np.ones(out.shape, bool)
    rest, stride = parent, 1
    for axis in range(dims - 1, -1, -1):
        rest, coord = np.divmod(rest, shape[axis])
        child = 2 * coord[:, None] + offsets[None, :, axis]
        inside &= child < child_shape[axis]
        out += child * stride
        stride *= child_shape[axis]
    out[~inside] = -1
    return out


def _pad_even(a: NDArray, dims: int) -> NDArray:
    widths = [(0, s & 1) for s in a.shape[:dims]] + [(0, 0)]
    return np.pad(a, widths, mode="edge") if any(w for _, w in widths) else a


def _band_rows(shape: tuple[int, ...]) -> int:
    """Even number of axis-0 rows per band of about BAND_ELEMENTS elements."""
    row = max(1, int(np.prod(shape[1:])))
    return max(2, (BAND_ELEMENTS // row) & ~1)


def _butterflies(values: list[NDArray], dims: int, half: bool) -> list[NDArray]:
    """Walsh-Hadamard over the ``2**dims`` entries, one axis at a time (axis 0 first):
    entries ``q`` and ``q | bit`` become their sum and difference (halved when ``half``)."""
    for axis in range(dims):
        bit = 1 << (dims - 1 - axis)
        out = list(values)
        for q in range(1 << dims):
            if not q & bit:
                x0, x1 = values[q], values[q | bit]
                if half:
                    out[q], out[q | bit] = (x0 + x1) * 0.5, (x0 - x1) * 0.5
                else:
                    out[q], out[q | bit] = x0 + x1, x0 - x1
        values = out
    return values


def _child_slices(dims: int) -> list[tuple[slice, ...]]:
    return [tuple(slice(o, None, 2) for o in offs) for offs in child_offsets(dims)]


def forward_level(
    a: NDArray, convert: Callable[[NDArray], NDArray[np.float32]] | None = None
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """One level: ``(*S, C)`` averages -> ``(*ceil(S/2), C)`` averages, ``(*ceil(S/2), K)`` details.

    Separable butterflies ``(x0 + x1) / 2, (x0 - x1) / 2`` per axis in float32 on the
    strided children, which is the Hadamard form of the module docstring. Computed in bands
    of axis-0 rows (each band's temporaries stay in cache); ``convert`` maps each band of
    ``a`` to float32 first, so the input need not be float32 as a whole.
    """
    dims = a.ndim - 1
    channels = a.shape[-1]
    half = tuple(-(-s // 2) for s in a.shape[:dims])
    averages = np.empty((*half, channels), np.float32)
    details = np.empty((*half, channels, (1 << dims) - 1), np.float32)
    rows = _band_rows(a.shape)
    slices = _child_slices(dims)

    def one_band(lo: int) -> None:
        band = a[lo : lo + rows]
        band = convert(band) if convert else band.astype(np.float32, copy=False)
        coeffs = _butterflies([_pad_even(band, dims)[s] for s in slices], dims, half=True)
        out = slice(lo // 2, lo // 2 + coeffs[0].shape[0])
        averages[out] = coeffs[0]
        for j in range(1, 1 << dims):
            details[out, ..., j - 1] = coeffs[j]

    for lo in range(0, a.shape[0], rows):
        one_band(lo)
    return averages, details.reshape(*half, channels * ((1 << dims) - 1))


def inverse_level(
    averages: NDArray[np.float32], details: NDArray[np.float32], shape: tuple[int, ...]
) -> NDArray[np.float32]:
    """Inverse of :func:`forward_level`: rebuild the finer averages, cropped to ``shape``."""
    dims = averages.ndim - 1
    channels = averages.shape[-1]
    half = averages.shape[:dims]
    d = details.reshape(*half, channels, (1 << dims) - 1)
    full = np.empty((*shape, channels), dtype=np.float32)
    rows = max(1, _band_rows(full.shape) // 2)
    slices = _child_slices(dims)

    def one_band(lo: int) -> None:
        band_d = d[lo : lo + rows]
        children = _butterflies(
            [averages[lo : lo + rows]] + [band_d[..., j] for j in range(band_d.shape[-1])],
            dims,
            half=False,
        )
        top = min(2 * (lo + rows), shape[0])
        target = full[2 * lo : top]
        band_shape = (2 * children[0].shape[0], *(2 * s for s in half[1:]), channels)
        direct = target.shape == band_shape
        band = target if direct else np.empty(band_shape, np.float32)
        for sl, child in zip(slices, children, strict=True):
            band[sl] = child
        if not direct:  # an odd edge: crop the padded band
            target[...] = band[: top - 2 * lo, *(slice(0, s) for s in shape[1:])]

    for lo in range(0, half[0], rows):
        one_band(lo)
    return full


def check_range(lo: float, hi: float) -> None:
    """Refuse data whose smallest ``lo`` or largest ``hi`` value exceeds :data:`MAX_ABS`
    in magnitude: a decoder's partial sums (up to ``2**n`` times the data, 4/3 more in
    opponent chroma) would overflow float32."""
    peak = max(-lo, hi)
    if peak > MAX_ABS:
        raise InputError(
            f"values up to {peak:.4g} in magnitude: wavetex encodes |x| <= 2**123 "
            f"(about {MAX_ABS:.3g}, float32's largest / 32, so no decoder's partial sum "
            "overflows); scale the data down"
        )


def check_shape(shape: tuple[int, ...]) -> None:
    """Refuse spatial shapes the transform does not take (dims 1..4, every extent >= 1)."""
    if not 1 <= len(shape) <= MAX_DIMS:
        raise InputError(f"{len(shape)} spatial dimensions: wavetex takes 1 to {MAX_DIMS}")
    if any(s < 1 for s in shape):
        raise InputError(f"empty shape {tuple(shape)}: every axis needs at least one sample")
