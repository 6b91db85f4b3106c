"""Error measures between a source and its reconstruction, in the data's own terms, as the
encoder records them and ``wavetex info`` reports them.

Errors count the **valid** samples only (not nodata, not NaN/Inf: see
:mod:`wavetex.encoder.nodata`); a dataset without voids has every sample valid.

PSNR = 20 log10(peak / rms). Its peak and its domain depend on the data (``metric``):

- ``psnr-type-max``: photographs, i.e. 8- and 16-bit images whose valid values span their
  type (:func:`wavetex.encoder.display.is_photo`): the type maximum (255, 65535), rms in
  data units;
- ``psnr-log-domain``: data coded with the asinh transform (HDR images, BRDFs; see
  :mod:`wavetex.encoder.transform`): rms and peak in the coded domain ``asinh(x / s)``, the
  peak the coded valid range ``asinh(max / s) - asinh(min / s)``; there the PSNR measures
  relative error, the same in a dark and in a bright region;
- ``psnr-valid-range``: everything else (elevations, CT/MRI, arrays, integer images that do
  not span their type, float data coded linearly): the valid range ``max - min`` (an
  int16 DEM of 605..3175 m has peak 2570, not 32767).

Constant data has peak ``max |x|`` (in its domain), or 1 when that is 0. An exact
reconstruction has rms 0 and PSNR ``None`` (JSON null: infinite).

Whatever the PSNR's domain, ``rms`` and ``max_abs_error`` are in data units, over the valid
samples. With asinh, also the relative errors ``|x' - x| / (|x| + s)``: ``rms_rel_error``
(exact) and ``median_rel_error`` (exact up to 2**23 valid values; beyond, the median of an
evenly strided subsample of about that many), and ``coded_rms``, the rms the PSNR comes from.

:func:`describe_values` gives the valid data's ``range`` ([min, max] over all channels, exact)
and ``window`` ([0.5, 99.5] percentiles; beyond 2**20 valid samples, of a fixed-seed random
subsample of about that many), which the display path reads (:mod:`wavetex.encoder.display`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.display import is_photo

METRIC_TYPE_MAX = "psnr-type-max"
METRIC_VALID_RANGE = "psnr-valid-range"
METRIC_LOG_DOMAIN = "psnr-log-domain"
WINDOW_PERCENTILES = (0.5, 99.5)
WINDOW_SAMPLES = 1 << 20  # most samples the window's percentiles are taken from
REL_SAMPLES = 1 << 23  # most relative errors the median is taken from (float64: 64 MiB)
BAND_ROWS = 1 << 20  # samples per band of the exact range scan


def _is_asinh(transform: dict[str, Any] | None) -> bool:
    return transform is not None and transform.get("type") == "asinh"


def _coded(x: float | NDArray, transform: dict[str, Any]) -> Any:
    """``asinh(x / s)`` in float64 (the encoder's forward transform, without its float32 cast)."""
    return np.arcsinh(np.asarray(x, np.float64) / np.float64(transform["scale"]))


def _bands(n: int, per_row: int) -> Iterable[slice]:
    step = max(1, BAND_ROWS // max(per_row, 1))
    for i in range(0, n, step):
        yield slice(i, i + step)


def valid_range(data: NDArray, valid: NDArray[np.bool_] | None = None) -> tuple[float, float]:
    """``(min, max)`` of ``data`` ``(*shape, C)`` over the samples where ``valid`` ``(*shape,)``
    (all when None), all channels; ``(0, 0)`` when none is valid. Scans bands of axis 0, so
    no full-size copy is made."""
    if valid is None or (data.dtype.kind != "f" and valid.all()):
        if data.size == 0:
            return 0.0, 0.0
        if data.dtype.kind != "f":
            return float(np.min(data)), float(np.max(data))
    lo, hi = math.inf, -math.inf
    per_row = math.prod(data.shape[1:])
    for rows in _bands(data.shape[0], per_row):
        chunk = data[rows]
        if valid is not None:
            chunk = chunk[valid[rows]]
        if chunk.dtype.kind == "f":
            chunk = chunk[np.isfinite(chunk).all(axis=-1)] if valid is None else chunk
        if chunk.size:
            lo, hi = min(lo, float(np.min(chunk))), max(hi, float(np.max(chunk)))
    return (lo, hi) if lo <= hi else (0.0, 0.0)


def metric_name(
    kind: str, source_dtype: Any, top: float, transform: dict[str, Any] | None = None
) -> str:
    """The PSNR's name (module docstring) for data whose largest valid value is ``top``."""
    if _is_asinh(transform):
        return METRIC_LOG_DOMAIN
    if is_photo(kind, np.dtype(source_dtype).name, {"range": [0.0, top]}):
        return METRIC_TYPE_MAX
    return METRIC_VALID_RANGE


def peak_from_range(
    kind: str,
    source_dtype: Any,
    lo: float,
    hi: float,
    transform: dict[str, Any] | None = None,
) -> float:
    """The PSNR peak (module docstring) of data whose valid values span ``lo..hi``."""
    metric = metric_name(kind, source_dtype, hi, transform)
    if metric == METRIC_TYPE_MAX:
        return float(np.iinfo(np.dtype(source_dtype)).max)
    if transform is not None and _is_asinh(transform):
        lo, hi = float(_coded(lo, transform)), float(_coded(hi, transform))
    if hi > lo:
        return hi - lo
    return max(abs(hi), abs(lo)) or 1.0


def peak_value(
    kind: str,
    source_dtype: Any,
    data: NDArray,
    *,
    valid: NDArray[np.bool_] | None = None,
    transform: dict[str, Any] | None = None,
) -> float:
    """The PSNR peak of a ``kind`` dataset of ``source_dtype`` whose values are ``data``
    ``(*shape, C)``, counting the samples where ``valid`` ``(*shape,)``; with an asinh
    ``transform``, in its coded domain (module docstring)."""
    lo, hi = valid_range(data, valid)
    return peak_from_range(kind, source_dtype, lo, hi, transform)


def describe_values(data: NDArray, valid: NDArray[np.bool_] | None = None) -> dict[str, Any]:
    """The statistics of the source's valid values (module docstring): ``range``,
    ``window``, ``valid_samples`` and ``void_samples`` (counted per position, not per
    channel)."""
    total = math.prod(data.shape[:-1])
    lo, hi = valid_range(data, valid)
    if (
        valid is None
        and data.dtype.kind == "f"
        and not (math.isfinite(np.min(data)) and math.isfinite(np.max(data)))
    ):
        valid = np.isfinite(data).all(axis=-1)  # NaN/Inf count as void anyway
    count = total if valid is None else int(np.count_nonzero(valid))
    flat = data.reshape(total, data.shape[-1])
    mask = None if valid is None else valid.reshape(total)
    if count <= WINDOW_SAMPLES:
        picked = flat if mask is None else flat[mask]
    else:
        rng = np.random.default_rng(0)
        if mask is None:
            picked = flat[np.sort(rng.integers(0, total, WINDOW_SAMPLES))]
        else:  # draw enough positions that about WINDOW_SAMPLES of them are valid
            draws = min(total, -(-WINDOW_SAMPLES * total // count))
            where = np.sort(rng.integers(0, total, draws))
            picked = flat[where[mask[where]]]
    if picked.size:
        window = [float(v) for v in np.percentile(picked, WINDOW_PERCENTILES)]
    else:
        window = [lo, hi]
    return {
        "range": [lo, hi],
        "window": window,
        "valid_samples": count,
        "void_samples": total - count,
    }


def psnr_db(peak: float, rms: float) -> float | None:
    return None if rms == 0 else 20 * math.log10(peak / rms)


def measure_error(
    source: NDArray,
    bands: Iterable[tuple[int, NDArray[np.float32]]],
    peak: float,
    *,
    valid: NDArray[np.bool_] | None = None,
    transform: dict[str, Any] | None = None,
    metric: str | None = None,
) -> dict[str, Any]:
    """The errors (module docstring) of a reconstruction given as bands of axis-0 rows
    ``(first row, values)`` (``values`` in source units, the data channels only) against
    ``source`` ``(*shape, C)``, over the samples where ``valid`` ``(*shape,)`` (all when
    None), in float64, one band at a time. ``metric`` names the peak's meaning
    (:func:`metric_name`; by default ``psnr-log-domain`` with asinh, else
    ``psnr-valid-range``)."""
    asinh = _is_asinh(transform)
    positions = math.prod(source.shape[:-1])
    count = positions if valid is None else int(np.count_nonzero(valid))
    n = count * source.shape[-1]
    stride = max(1, -(-n // REL_SAMPLES))
    sq = coded_sq = rel_sq = 0.0
    worst = 0.0
    rel_parts: list[NDArray[np.float64]] = []
    for first, band in bands:
        src = source[first : first + band.shape[0]]
        if valid is not None:
            keep = valid[first : first + band.shape[0]]
            band, src = band[keep], src[keep]
        part = error_sums(band, src, transform)
        sq, coded_sq, rel_sq = sq + part.sq, coded_sq + part.coded_sq, rel_sq + part.rel_sq
        worst = max(worst, part.worst)
        if asinh:
            rel_parts.append(part.rel[::stride])
    total = ErrorSums(sq, worst, n, coded_sq, rel_sq, np.zeros(0))
    return error_stats(total, rel_parts, peak, count, transform, metric)


@dataclass(frozen=True)
class ErrorSums:
    """The sums an error measurement adds over its pieces (bands of rows, tiles): squared
    error, largest error, sample count, and with asinh the squared coded and relative
    errors and the relative errors themselves (for their median)."""

    sq: float
    worst: float
    n: int
    coded_sq: float
    rel_sq: float
    rel: NDArray[np.float64]


def error_sums(decoded: NDArray, source: NDArray, transform: dict[str, Any] | None) -> ErrorSums:
    """:class:`ErrorSums` of one piece: ``decoded`` against ``source`` (same samples, the
    valid ones only), in float64."""
    x = np.asarray(source, np.float64).reshape(-1)
    flat = decoded.reshape(-1)
    diff = np.subtract(flat, x, dtype=np.float64)
    coded_sq = rel_sq = 0.0
    rel: NDArray[np.float64] = np.zeros(0)
    if transform is not None and _is_asinh(transform):
        cd = _coded(flat, transform) - _coded(x, transform)
        coded_sq = float(np.dot(cd, cd))
        rel = np.abs(diff) / (np.abs(x) + float(transform["scale"]))
        rel_sq = float(np.dot(rel, rel))
    worst = float(np.abs(diff).max(initial=0.0))
    return ErrorSums(float(np.dot(diff, diff)), worst, diff.size, coded_sq, rel_sq, rel)


def error_stats(
    total: ErrorSums,
    rel_parts: list[NDArray[np.float64]],
    peak: float,
    count: int,
    transform: dict[str, Any] | None,
    metric: str | None = None,
) -> dict[str, Any]:
    """The error stats (module docstring) from the summed ``total`` over ``count`` valid
    positions, the median relative error from ``rel_parts`` (asinh)."""
    asinh = _is_asinh(transform)
    n = total.n
    rms = math.sqrt(total.sq / max(n, 1))
    stats: dict[str, Any] = {
        "rms": rms,
        "max_abs_error": total.worst,
        "peak": peak,
        "metric": metric or (METRIC_LOG_DOMAIN if asinh else METRIC_VALID_RANGE),
        "valid_samples": count,
    }
    if asinh:
        coded_rms = math.sqrt(total.coded_sq / max(n, 1))
        rels = np.concatenate(rel_parts) if rel_parts else np.zeros(0)
        stats["coded_rms"] = coded_rms
        stats["psnr"] = psnr_db(peak, coded_rms)
        stats["rms_rel_error"] = math.sqrt(total.rel_sq / max(n, 1))
        # no valid sample: no error (as rms is 0 over no samples)
        stats["median_rel_error"] = float(np.median(rels)) if rels.size else 0.0
    else:
        stats["psnr"] = psnr_db(peak, rms)
    return stats
