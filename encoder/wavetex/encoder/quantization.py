"""Coefficient quantization: f32, f16 and 8-bit, with per-level, per-slot scales.

Every mode dequantizes the same way, in float32, in every decoder (numpy, GLSL, ONNX)::

    value = float32(stored) * scale[level][k]

- ``f32``: stored = the coefficient, scale = 1.
- ``f16``: scale = a power of two chosen per (level, k) so the largest magnitude lands in
  [2**14, 2**15): no coefficient overflows half precision (HDR up to float32's range),
  none is lost to half's subnormals needlessly, and scaling is exact.
- ``u8``: signed 8-bit integers in [-127, 127] (stored as an integer texture, read with
  texelFetch), scale = max |coefficient| / 127 per (level, k), rounded to nearest.

Format version 5 ("fine levels", u8 only): the last ``fine_levels`` node levels store
4-bit integers in [-7, 7] (:data:`~wavetex.encoder.container.FINE_MAX`; two a byte in the
fine blobs), and their scale is the step that minimises the squared error of that
(level, k)'s nonzero stored coefficients, clipping included (:func:`fine_step`), not
peak / 7: most fine coefficients are small, so a finer step with a few clipped peaks
costs less error.

Zero stays exactly zero in every mode, so the zero nodes and pruned subtrees stay exact.

The validity mask (format version 3: a channel of 0 and 1) quantizes like any channel and
still decodes on the right side of 0.5 everywhere: its details are signed means of 0/1
children, so ``|d| <= 1/2``, and in u8 each rounds by at most ``scale / 2 <= 1/508``; a
walk through ``s`` node levels adds at most ``s (2**n - 1) / 508`` (2D 16384**2: 0.083,
3D 2048**3: 0.15, 4D up to 16 levels, 65536 per axis: 0.47), below 0.5 in all of them;
f16 and f32 round far less (and the selection keeps every mask detail).
``quantize`` and ``dequantize`` are an inverse pair up to the rounding of each mode.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.container import FINE_MAX, QUANT_DTYPE, Quant

FINE_GRID = 41  # candidate steps of fine_step: peak / 7 * 2**(-i / 8), i < FINE_GRID
FINE_SAMPLE = 1 << 16  # values the grid search of fine_step looks at (then refined on all)
FINE_REFINE = 3  # Lloyd refinements of the step over every value


def _fine_error(x: NDArray[np.float32], step: float) -> float:
    q = np.clip(np.rint(x / np.float32(step)), -FINE_MAX, FINE_MAX)
    return float(np.square(x - q * np.float32(step), dtype=np.float64).sum())


def fine_step(values: NDArray[np.float32]) -> float:
    """The 4-bit step for ``values`` (one (level, k)'s coefficients): the one of
    :data:`FINE_GRID` steps from peak / 7 down by 2**(1/8) each with the least squared
    error over (a sample of) the nonzero values, then :data:`FINE_REFINE` Lloyd steps
    (``step = sum(x q) / sum(q q)`` for the current ``q``, each never worse) over all of
    them; 0 when every value is 0."""
    x = values[values != 0].astype(np.float32)
    if x.size == 0:
        return 0.0
    peak = float(np.abs(x).max())
    top = peak / FINE_MAX
    sample = x if x.size <= FINE_SAMPLE else x[:: -(-x.size // FINE_SAMPLE)]
    grid = [float(np.float32(top * 2.0 ** (-i / 8))) for i in range(FINE_GRID)]
    grid = [g for g in grid if g > 0]
    if not grid:
        return 0.0
    step = min(grid, key=lambda g: _fine_error(sample, g))
    best, best_err = step, _fine_error(x, step)
    for _ in range(FINE_REFINE):
        q = np.clip(np.rint(x / np.float32(step)), -FINE_MAX, FINE_MAX)
        qq = float(np.square(q, dtype=np.float64).sum())
        if qq == 0:
            break
        step = float(np.float32(float(np.dot(x.astype(np.float64), q.astype(np.float64))) / qq))
        if not step > 0:
            break
        err = _fine_error(x, step)
        if err < best_err:
            best, best_err = step, err
    return best


def level_scales(
    coeffs: NDArray[np.float32], level_nodes: tuple[tuple[int, int], ...], quant: Quant
) -> NDArray[np.float32]:
    """``(levels, K)`` float32 scales for the node rows of each level."""
    k = coeffs.shape[1]
    scales = np.ones((len(level_nodes), k), np.float32)
    if quant == "f32":
        return scales
    for i, (start, end) in enumerate(level_nodes):
        peak = np.abs(coeffs[start:end]).max(axis=0) if end > start else np.zeros(k)
        if quant == "f16":
            nonzero = peak > 0
            exponent = np.ceil(np.log2(peak[nonzero], dtype=np.float64)) - 15
            # float32 normal range: a tinier scale would underflow
            scales[i, nonzero] = np.exp2(np.maximum(exponent, -126))
        else:
            step = (peak / np.float32(127)).astype(np.float32)
            # a step that underflows to 0 leaves scale 1: those coefficients round to 0
            scales[i, step > 0] = step[step > 0]
    return scales


def quantize(
    coeffs: NDArray[np.float32],
    level_nodes: tuple[tuple[int, int], ...],
    quant: Quant,
    fine_levels: int = 0,
) -> tuple[NDArray[np.generic], NDArray[np.float32]]:
    """``coeffs`` (N, K) float32 -> (stored (N, K) in the mode's dtype, scales (levels, K)).

    ``fine_levels`` (u8 only): the last node levels get the 4-bit steps of
    :func:`fine_step` and stored values in [-7, 7] (still int8 here; the encoder packs
    them two a byte)."""
    scales = level_scales(coeffs, level_nodes, quant)
    if quant == "f32":
        return coeffs.astype(np.float32, copy=False), scales
    if fine_levels and quant != "u8":
        raise ValueError(f"fine levels need quant u8, not {quant}")
    first_fine = len(level_nodes) - fine_levels
    for i in range(first_fine, len(level_nodes)):
        start, end = level_nodes[i]
        for k in range(coeffs.shape[1]):
            step = np.float32(fine_step(coeffs[start:end, k]))
            scales[i, k] = step if step > 0 else np.float32(1)
    stored = np.zeros(coeffs.shape, QUANT_DTYPE[quant])
    for i, (start, end) in enumerate(level_nodes):
        limit = FINE_MAX if i >= first_fine else 127
        for lo in range(start, end, 1 << 16):  # in blocks, so temporaries stay small
            hi = min(lo + (1 << 16), end)
            scaled = coeffs[lo:hi] / scales[i]
            if quant == "u8":
                np.clip(np.rint(scaled, out=scaled), -limit, limit, out=scaled)
            stored[lo:hi] = scaled
    return stored, scales


def dequantize(
    stored: NDArray[np.generic],
    scales: NDArray[np.float32],
    level_nodes: tuple[tuple[int, int], ...],
) -> NDArray[np.float32]:
    """Inverse of :func:`quantize`: ``float32(stored) * scale`` per row and slot."""
    values = stored.astype(np.float32)
    for i, (start, end) in enumerate(level_nodes):
        values[start:end] *= scales[i]
    return values
