"""Coefficient quantization: f32, f16 and 8-bit, with per-level, per-slot scales.

Every mode dequantizes the same way, in float32, in every decoder (numpy, GLSL, ONNX)::

    value = float32(stored) * scale[level][k]

- ``f32``: stored = the coefficient, scale = 1.
- ``f16``: scale = a power of two chosen per (level, k) so the largest magnitude lands in
  [2**14, 2**15): no coefficient overflows half precision (HDR up to float32's range),
  none is lost to half's subnormals needlessly, and scaling is exact.
- ``u8``: signed 8-bit integers in [-127, 127] (stored as an integer texture, read with
  texelFetch), scale = max |coefficient| / 127 per (level, k), rounded to nearest.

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

from wavetex.encoder.container import QUANT_DTYPE, Quant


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
) -> tuple[NDArray[np.generic], NDArray[np.float32]]:
    """``coeffs`` (N, K) float32 -> (stored (N, K) in the mode's dtype, scales (levels, K))."""
    scales = level_scales(coeffs, level_nodes, quant)
    if quant == "f32":
        return coeffs.astype(np.float32, copy=False), scales
    stored = np.zeros(coeffs.shape, QUANT_DTYPE[quant])
    for i, (start, end) in enumerate(level_nodes):
        for lo in range(start, end, 1 << 16):  # in blocks, so temporaries stay small
            hi = min(lo + (1 << 16), end)
            scaled = coeffs[lo:hi] / scales[i]
            if quant == "u8":
                np.clip(np.rint(scaled, out=scaled), -127, 127, out=scaled)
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
