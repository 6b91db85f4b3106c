"""What a user would pick instead of wavetex, each as encode and decode on numpy arrays:

- GPU block compression: BC1 and BC7 of RGB (etcpak encodes, texture2ddecoder decodes)
  and BC4 of one channel scaled to 8 bits (:func:`bc4_encode`);
- ZFP (zfpy) per channel, fixed rate or fixed accuracy;
- JPEG 2000 (glymur on OpenJPEG, the 9/7 wavelet);
- a separable rank-k SVD (:func:`svd_factors`), of the values or of their log domain;
- resampling (own numpy code, not OpenImageIO): an area filter down to the largest grid
  that fits a byte budget, then linear interpolation back up with texel-centre alignment
  and edge clamping (GL_LINEAR) (:func:`downsample`, :func:`resize`);
- pywavelets' Haar transform with hard thresholding (:func:`pywt_threshold`).

Arrays are ``(*spatial, C)`` in array axis order unless a function says otherwise. The
optional packages load when a baseline is used (``pip install -e '.[bench]'``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

# --- resampling (area filter down, linear up) -----------------------------------------------


def taps_linear(
    n_in: int, n_out: int, smoothstep: bool = False
) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """Two taps per output texel, texel centres aligned, edges clamped (GL_LINEAR); with
    ``smoothstep`` the weights are f^2 (3 - 2f) instead of f (for the synthetic data)."""
    x = np.clip((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0, n_in - 1)
    lo = np.floor(x).astype(np.int64)
    f = (x - lo).astype(np.float32)
    f = f * f * (3 - 2 * f) if smoothstep else f
    return np.stack([lo, np.minimum(lo + 1, n_in - 1)], 1), np.stack([1 - f, f], 1)


def taps_area(n_in: int, n_out: int) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """The exact fractional overlaps of each output texel with the input texels."""
    s = n_in / n_out
    a = np.arange(n_out) * s
    j = np.floor(a).astype(np.int64)[:, None] + np.arange(math.ceil(s) + 1)[None, :]
    w = np.clip(np.minimum(j + 1, a[:, None] + s) - np.maximum(j, a[:, None]), 0, None) / s
    return np.minimum(j, n_in - 1), w.astype(np.float32)


def resample_axis(a: NDArray, axis: int, taps: tuple[NDArray, NDArray]) -> NDArray[np.float32]:
    """``a`` resampled along ``axis`` by ``taps`` (indices, weights), both ``(n_out, k)``."""
    idx, w = taps
    shape = [1] * a.ndim
    shape[axis] = -1
    out = np.take(a, idx[:, 0], axis=axis) * w[:, 0].reshape(shape)
    for k in range(1, idx.shape[1]):
        out += np.take(a, idx[:, k], axis=axis) * w[:, k].reshape(shape)
    return out


def resize(a: NDArray, shape: tuple[int, ...], kind: str) -> NDArray[np.float32]:
    """``a`` (*spatial, C) to spatial ``shape``, separably: ``kind`` "area", "linear" or
    "smoothstep"."""
    out = np.asarray(a, np.float32)
    for axis, (n, m) in enumerate(zip(a.shape, shape, strict=False)):
        if n != m:
            taps = taps_area(n, m) if kind == "area" else taps_linear(n, m, kind == "smoothstep")
            out = resample_axis(out, axis, taps)
    return out


def to_dtype(values: NDArray, dtype: np.dtype) -> NDArray:
    """``values`` as ``dtype``: integers rounded and clipped to the dtype's range."""
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return np.clip(np.rint(values), info.min, info.max).astype(dtype)
    return values.astype(dtype)


def downsample(a: NDArray, budget: int) -> NDArray:
    """Area filter to the largest shape whose texels (``a``'s dtype) fit ``budget`` bytes,
    rounded to that dtype as the texture stores it."""
    shape = a.shape[:-1]
    s = (budget / (a.shape[-1] * a.dtype.itemsize * math.prod(shape))) ** (1 / len(shape))
    return to_dtype(resize(a, tuple(max(1, math.floor(n * s)) for n in shape), "area"), a.dtype)


# --- GPU block compression --------------------------------------------------------------------


def bc_encode(img: NDArray[np.uint8], fmt: str) -> bytes:
    """BC1 or BC7 (``fmt`` "bc1", "bc7") blocks of ``img`` (h, w, 3) by etcpak, from RGBA
    with alpha 255."""
    import etcpak

    h, w = img.shape[:2]
    rgba = np.concatenate([img, np.full((h, w, 1), 255, np.uint8)], axis=-1)
    return bytes(getattr(etcpak, f"compress_{fmt}")(rgba.tobytes(), w, h))


def bc_decode(blocks: bytes, fmt: str, h: int, w: int) -> NDArray[np.uint8]:
    """``(h, w, 3)`` uint8: texture2ddecoder gives BGRA, reordered to RGB."""
    import texture2ddecoder

    bgra = np.frombuffer(getattr(texture2ddecoder, f"decode_{fmt}")(blocks, w, h), np.uint8)
    return bgra.reshape(h, w, 4)[..., 2::-1]


@dataclass(frozen=True)
class BC4:
    """BC4 blocks of each 2D slice, and what it takes to decode them: ``lo`` and ``span``
    of the value range scaled to 8 bits, ``shape`` the slices' ``(..., h, w)``."""

    blocks: list[bytes]
    lo: float
    span: float
    shape: tuple[int, ...]

    @property
    def nbytes(self) -> int:
        return sum(map(len, self.blocks))


def _pad4(x: NDArray) -> NDArray:
    """Edge-pad the last two axes to multiples of 4 (BC blocks)."""
    pad = [(0, 0)] * (x.ndim - 2) + [(0, -n % 4) for n in x.shape[-2:]]
    return np.pad(x, pad, mode="edge")


def bc4_encode(values: NDArray) -> BC4:
    """BC4 (etcpak) of ``values`` ``(h, w)`` or ``(d, h, w)`` (slice by slice along axis 0),
    the value range scaled to 8 bits."""
    import etcpak

    lo, hi = float(values.min()), float(values.max())
    span = hi - lo or 1.0
    v8 = np.rint((values.astype(np.float64) - lo) / span * 255).astype(np.uint8)
    padded = _pad4(v8[None] if values.ndim == 2 else v8)
    h, w = padded.shape[-2:]
    blocks = []
    for s in padded:
        rgba = np.zeros((h, w, 4), np.uint8)
        rgba[..., 0] = s
        blocks.append(bytes(etcpak.compress_bc4(rgba.tobytes(), w, h)))
    return BC4(blocks, lo, span, values.shape)


def bc4_decode(bc4: BC4) -> NDArray[np.float32]:
    """The values of :func:`bc4_encode`, in its input's shape."""
    import texture2ddecoder

    h, w = (n + -n % 4 for n in bc4.shape[-2:])
    dec = np.stack(
        [
            np.frombuffer(texture2ddecoder.decode_bc4(b, w, h), np.uint8).reshape(h, w, 4)[..., 2]
            for b in bc4.blocks
        ]
    )[:, : bc4.shape[-2], : bc4.shape[-1]]
    values = bc4.lo + dec.astype(np.float32) / 255 * bc4.span
    return values.astype(np.float32).reshape(bc4.shape)


# --- ZFP --------------------------------------------------------------------------------------


def zfp_encode(a: NDArray, **mode: float) -> list[bytes]:
    """Each channel of ``a`` (*spatial, C) as float32 by zfpy, ``mode`` ``rate=`` (bits per
    value, fixed rate) or ``tolerance=`` (fixed accuracy)."""
    import zfpy

    chans = [np.ascontiguousarray(a[..., c], np.float32) for c in range(a.shape[-1])]
    return [zfpy.compress_numpy(x, **mode) for x in chans]


def zfp_decode(streams: Sequence[bytes]) -> NDArray:
    """The channels of :func:`zfp_encode` stacked back: (*spatial, C)."""
    import zfpy

    return np.stack([zfpy.decompress_numpy(s) for s in streams], axis=-1)


def zfp_rate(x: NDArray[np.float32], nominal: float, budget: int) -> float:
    """The fixed rate (bits per value), ``nominal`` lowered until the stream zfpy produces
    for ``x`` fits ``budget`` bytes (at most 8 tries)."""
    import zfpy

    rate = nominal
    for _ in range(8):
        size = len(zfpy.compress_numpy(x, rate=rate))
        if size <= budget:
            break
        rate *= budget / size * 0.999
    return rate


# --- JPEG 2000 --------------------------------------------------------------------------------


def jpeg2000_pixels(a: NDArray) -> tuple[NDArray, int, int]:
    """What OpenJPEG takes of ``a`` (*2D, C) uint8 or int16: (pixels, bit depth, offset);
    16-bit data is offset by its minimum (OpenJPEG writes unsigned); one channel squeezed."""
    offset = 0
    if a.dtype == np.uint8:
        pixels, depth = a, 8
    else:
        offset = int(a.min())
        pixels, depth = (a.astype(np.int64) - offset).astype(np.uint16), 16
    return (pixels[..., 0] if pixels.shape[-1] == 1 else pixels), depth, offset


def jpeg2000_encode(pixels: NDArray, path: Path, ratio: float) -> int:
    """Write ``pixels`` to ``path`` (.jp2) with the 9/7 wavelet at compression ``ratio``
    (over the raw bit depth): the file's bytes."""
    import glymur

    glymur.Jp2k(str(path), data=pixels, cratios=[ratio], irreversible=True)
    return path.stat().st_size


def jpeg2000_decode(path: Path) -> NDArray:
    import glymur

    return np.asarray(glymur.Jp2k(str(path))[:])


# --- SVD --------------------------------------------------------------------------------------


def svd_factors(a: NDArray, scale: float | None = None) -> list[tuple[NDArray, NDArray]]:
    """Per channel ``(U sqrt(S), V sqrt(S))`` of the table ``a`` (*table, C) as a matrix:
    the first two axes as rows, the rest as columns. With ``scale``: of the log-domain
    table ``asinh(a / scale)`` (the encoder's value transform,
    :mod:`wavetex.encoder.transform`), for :func:`svd_reconstruct` with the same ``scale``."""
    if scale is not None:
        from wavetex.encoder.transform import forward

        a = forward(a, {"type": "asinh", "scale": scale})
    rows, cols = math.prod(a.shape[:2]), math.prod(a.shape[2:-1])
    factors = []
    for c in range(a.shape[-1]):
        u, s, vt = np.linalg.svd(a[..., c].reshape(rows, cols).astype(np.float64), False)
        factors.append((u * np.sqrt(s), vt.T * np.sqrt(s)))
    return factors


def svd_rank_bytes(factors: Sequence[tuple[NDArray, NDArray]], dtype: Any = np.float16) -> int:
    """The bytes one more rank costs: a column of ``U sqrt(S)`` and of ``V sqrt(S)`` per
    channel, stored as ``dtype``."""
    return sum(u.shape[0] + v.shape[0] for u, v in factors) * np.dtype(dtype).itemsize


def svd_reconstruct(
    factors: Sequence[tuple[NDArray, NDArray]],
    rank: int,
    shape: tuple[int, ...],
    scale: float | None = None,
    dtype: Any = np.float16,
) -> NDArray[np.float32]:
    """The rank-``rank`` table (*shape, C) from :func:`svd_factors`, the factors stored as
    ``dtype`` (float16 or float32); with ``scale`` (the factors of the log-domain table)
    mapped back through ``scale * sinh``."""

    def stored(x: NDArray) -> NDArray:
        return x[:, :rank].astype(dtype).astype(np.float32)

    out = np.stack([(stored(u) @ stored(v).T).reshape(shape) for u, v in factors], axis=-1)
    if scale is not None:
        from wavetex.encoder.transform import inverse

        out = inverse(out, {"type": "asinh", "scale": scale})
    return out


# --- pywavelets -------------------------------------------------------------------------------


def pywt_threshold(data: NDArray, levels: int, keep: int) -> tuple[Any, int]:
    """``pywt.wavedecn(float32, "haar")`` and hard thresholding keeping the ``keep`` largest
    magnitudes: (coefficients, level used)."""
    import pywt

    x = data.astype(np.float32)
    axes = tuple(range(data.ndim - 1))
    level = min(levels, pywt.dwtn_max_level(data.shape[:-1], "haar"))
    coeffs = pywt.wavedecn(x, "haar", level=level, axes=axes)
    del x
    arrays = [coeffs[0], *(d for lv in coeffs[1:] for d in lv.values())]
    total = sum(a.size for a in arrays)
    mags, pos = np.empty(total, np.float32), 0
    for a in arrays:
        np.abs(a, out=mags[pos : pos + a.size].reshape(a.shape))
        pos += a.size
    cut = max(total - keep, 0)
    mags.partition(cut)
    threshold = float(mags[cut])
    del mags
    for a in arrays:
        a[np.abs(a) < threshold] = 0
    return coeffs, level


def pywt_reconstruct(coeffs: Any, shape: tuple[int, ...]) -> NDArray:
    """The inverse of :func:`pywt_threshold`, cropped to ``shape``."""
    import pywt

    out = pywt.waverecn(coeffs, "haar", axes=tuple(range(len(shape) - 1)))
    return np.asarray(out[tuple(slice(0, n) for n in shape)])
