"""Error measures between a source and its reconstruction, as ``wavetex info`` reports them.

PSNR = 20 log10(peak / rms), with ``peak`` the dtype maximum for integer sources and
``max - min`` of the data for float sources (``max |x|``, or 1, when the data is constant).
An exact reconstruction has rms 0 and PSNR ``None`` (JSON null: infinite).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np
from numpy.typing import NDArray


def peak_value(source_dtype: np.dtype, data: NDArray) -> float:
    """The PSNR peak of a source of ``source_dtype`` whose values are ``data``."""
    if np.issubdtype(source_dtype, np.integer):
        return float(np.iinfo(source_dtype).max)
    lo, hi = float(np.min(data)), float(np.max(data))
    if hi > lo:
        return hi - lo
    return max(abs(hi), abs(lo)) or 1.0


def psnr_db(peak: float, rms: float) -> float | None:
    return None if rms == 0 else 20 * math.log10(peak / rms)


def measure_error(
    source: NDArray, bands: Iterable[tuple[int, NDArray[np.float32]]], peak: float
) -> dict[str, Any]:
    """rms, psnr and max_abs_error of a reconstruction given as bands of axis-0 rows
    ``(first row, values)`` against ``source``, in float64, one band at a time."""
    sq = 0.0
    worst = 0.0
    for first, band in bands:
        diff = np.subtract(band, source[first : first + band.shape[0]], dtype=np.float64)
        diff = diff.reshape(-1)
        sq += float(np.dot(diff, diff))
        worst = max(worst, float(np.abs(diff).max(initial=0.0)))
    rms = math.sqrt(sq / max(source.size, 1))
    return {"rms": rms, "psnr": psnr_db(peak, rms), "max_abs_error": worst, "peak": peak}
