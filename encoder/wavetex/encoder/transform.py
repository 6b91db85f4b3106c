"""The value transform: the domain in which a dataset's values are coded.

Data whose errors are relative (HDR radiance, BRDF values spanning six orders of
magnitude) is coded in a log domain, so that a coefficient error means the same relative
error in a dark and in a bright region. wavetex uses the inverse hyperbolic sine::

    coded = asinh(x / s)          x = s * sinh(coded)          (an inverse pair)

which is ``log(2 x / s)`` for ``x >> s`` (relative error), linear (``x / s``) for
``|x| << s`` (absolute error about ``s`` times the coded error), defined for zero and
negative values, and has its inverse in numpy, ONNX (``Sinh``) and GLSL (``sinh``). ``s``
is the scale below which errors are absolute: by default the median of the valid positive
magnitudes times ``2**-7`` (rounded to a power of two), so values down to 1% of the median
keep their relative precision.

The manifest's ``transform`` is ``{"type": "none"}`` or ``{"type": "asinh", "scale": s}``;
decoders apply the inverse after the walk, so the sampler's linear filter interpolates in
the coded domain (between two texels that differ by a factor f, the midpoint is their
geometric mean, not their arithmetic mean). Every decoder evaluates the inverse as
``(exp(y + ln s) - exp(ln s - y)) / 2``, which equals ``s sinh(y)`` but never forms
``sinh(y) = x / s``, which overflows float32 for large ``x`` and small ``s``.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

TransformType = Literal["none", "asinh"]
IDENTITY: dict[str, Any] = {"type": "none"}
SCALE_FRACTION = 2.0**-7  # of the median positive magnitude


def default_scale(values: NDArray, valid: NDArray[np.bool_] | None = None) -> float:
    """The ``s`` of the module docstring for ``values`` ``(*shape, C)`` (valid samples only)."""
    mags = _magnitudes(values, valid)
    if mags.size == 0:
        return 1.0
    return _scale_of(float(np.median(mags)))


def _magnitudes(values: NDArray, valid: NDArray[np.bool_] | None) -> NDArray:
    mags = np.abs(values if valid is None else values[valid])
    return mags[np.isfinite(mags) & (mags > 0)]


def _scale_of(median: float) -> float:
    s = median * SCALE_FRACTION
    return 2.0 ** round(math.log2(s)) if s > 0 else 1.0


MagnitudeBins = tuple[NDArray[np.int64], NDArray[np.int64], NDArray, NDArray]


def magnitude_bins(values: NDArray, valid: NDArray[np.bool_] | None = None) -> MagnitudeBins:
    """The magnitudes :func:`default_scale` takes the median of, as a sparse histogram by
    the power of two each rounds to (bin ``round(log2 |x|)``): ``(bins, counts, lows,
    highs)``, the least and the largest magnitude of each bin. The bins of the parts of a
    dataset (the tiles of a tiled encode) give its scale (:func:`scale_from_bins`)."""
    mags = np.sort(_magnitudes(values, valid).reshape(-1))
    e = np.round(np.log2(mags.astype(np.float64))).astype(np.int64)
    bins, first, counts = np.unique(e, return_index=True, return_counts=True)
    return bins, counts.astype(np.int64), mags[first], mags[first + counts - 1]


def scale_from_bins(parts: list[MagnitudeBins]) -> float:
    """:func:`default_scale` of a dataset from its parts' :func:`magnitude_bins`: the same
    number. The median's two middle ranks in one bin fix the power of two it rounds to;
    in two bins they are the first bin's largest and the second's least magnitude, and
    the median their mean (as numpy takes it, in their dtype)."""
    parts = [p for p in parts if p[0].size]
    if not parts:
        return 1.0
    bins = np.concatenate([p[0] for p in parts])
    used, inverse = np.unique(bins, return_inverse=True)
    counts = np.bincount(inverse, weights=np.concatenate([p[1] for p in parts])).astype(np.int64)
    lows = np.concatenate([p[2] for p in parts])
    highs = np.concatenate([p[3] for p in parts])
    n = int(counts.sum())
    ends = np.cumsum(counts)
    lo_bin = int(np.searchsorted(ends, (n - 1) // 2, side="right"))
    hi_bin = int(np.searchsorted(ends, n // 2, side="right"))
    if lo_bin == hi_bin:
        return 2.0 ** (int(used[lo_bin]) + round(math.log2(SCALE_FRACTION)))
    below = highs[inverse == lo_bin].max()
    above = lows[inverse == hi_bin].min()
    return _scale_of(float(np.median(np.array([below, above], lows.dtype))))


def forward(values: NDArray, transform: dict[str, Any]) -> NDArray[np.float32]:
    """Source values -> coded values (float32), by ``transform``; :func:`inverse` undoes it."""
    if transform["type"] == "none":
        return np.asarray(values, np.float32)
    scale = np.float64(transform["scale"])
    return np.arcsinh(np.asarray(values, np.float64) / scale).astype(np.float32)


def inverse(coded: NDArray, transform: dict[str, Any]) -> NDArray[np.float32]:
    """Coded values -> source values (float32): the inverse of :func:`forward`."""
    if transform["type"] == "none":
        return np.asarray(coded, np.float32)
    y = np.asarray(coded, np.float32)
    log_scale = np.float32(math.log(transform["scale"]))
    with np.errstate(over="ignore"):  # only where x itself is beyond float32
        return np.float32(0.5) * (np.exp(y + log_scale) - np.exp(log_scale - y))


def parse_transform(raw: Any) -> dict[str, Any]:
    """Validate a manifest's ``transform`` (absent: the identity of format version 2)."""
    if raw is None:
        return dict(IDENTITY)
    if not isinstance(raw, dict) or raw.get("type") not in ("none", "asinh"):
        raise ValueError(f"unknown value transform {raw!r}")
    if raw["type"] == "none":
        return dict(IDENTITY)
    scale = raw.get("scale")
    if not isinstance(scale, int | float) or not math.isfinite(scale) or scale <= 0:
        raise ValueError(f"transform scale must be a positive finite number, got {scale!r}")
    return {"type": "asinh", "scale": float(scale)}
