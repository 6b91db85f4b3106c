"""What a user would pick instead of wavetex, each as encode and decode on numpy arrays:

- GPU block compression: BC1 and BC7 of RGB (etcpak encodes, texture2ddecoder decodes)
  and BC4 of one channel scaled to 8 bits (:func:`bc4_encode`);
- ASTC, 2D and 3D blocks, through Debian's astcenc 4.2 command line (``apt-get install
  astcenc``; LDR linear, ``-cl`` then ``-dl``), of 8-bit data (:func:`astc_encode`), or of
  one channel scaled to 8 bits as BC4 (:func:`astc_scaled`);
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
import shutil
import struct
import subprocess
import tempfile
import time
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


# --- ASTC (astcenc) ---------------------------------------------------------------------------

ASTC_2D = ("4x4", "5x4", "5x5", "6x5", "6x6", "8x5", "8x6", "8x8")  # 8.00 down to 2.00 bpt
ASTC_3D = ("4x4x4", "5x5x5", "6x6x6")  # 2.00, 1.024, 0.593 bpt
_KTX_CHANNELS = {0x1903: 1, 0x8227: 2, 0x1907: 3, 0x1908: 4}  # GL_RED, RG, RGB, RGBA


def astc_block(block: str) -> tuple[int, ...]:
    """``"6x5"`` as (6, 5): texels along x, y (and z) of one 128-bit block."""
    return tuple(int(n) for n in block.split("x"))


def astc_bits(block: str) -> float:
    """Bits per texel of an ASTC block size: 128 over the block's texels (fixed rate)."""
    return 128 / math.prod(astc_block(block))


def astcenc() -> str:
    """The astcenc executable, or a one-line InputError saying how to install it."""
    from wavetex.encoder.errors import InputError

    exe = shutil.which("astcenc")
    if exe is None:
        raise InputError("astcenc not found (the ASTC baseline): apt-get install astcenc")
    return exe


def _astcenc(*args: str, threads: int | None = None) -> None:
    from wavetex.encoder.errors import InputError

    cmd = [astcenc(), *args, "-silent", *(["-j", str(threads)] if threads else [])]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        why = (done.stderr or done.stdout).strip().splitlines() or [f"status {done.returncode}"]
        raise InputError(f"astcenc {args[0]} failed: {why[-1]}")


def _write_png(path: Path, img: NDArray[np.uint8]) -> None:
    import OpenImageIO as oiio

    h, w, c = img.shape
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise OSError(f"OpenImageIO cannot write {path}: {oiio.geterror()}")
    out.open(str(path), oiio.ImageSpec(w, h, c, "uint8"))
    out.write_image(np.ascontiguousarray(img))
    out.close()


def _read_png(path: Path) -> NDArray[np.uint8]:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"OpenImageIO cannot read {path}: {oiio.geterror()}")
    img = np.asarray(inp.read_image("uint8"))
    inp.close()
    return img.reshape(*img.shape[:2], -1)


def _read_ktx(path: Path) -> NDArray[np.uint8]:
    """A KTX 1 file of 8-bit texels (what astcenc writes for a 3D decode): ``(d, h, w, C)``,
    rows unpadded or padded to 4 bytes (the KTX 1 row alignment)."""
    b = path.read_bytes()
    head = struct.unpack("<13I", b[12:64])
    fmt, w, h, d, kv = head[3], head[6], head[7], max(head[8], 1), head[12]
    c = _KTX_CHANNELS[fmt]
    size = struct.unpack("<I", b[64 + kv : 68 + kv])[0]
    row = w * c
    pitch = row if size == d * h * row else -(-row // 4) * 4
    raw = np.frombuffer(b, np.uint8, d * h * pitch, 68 + kv).reshape(d, h, pitch)
    return np.ascontiguousarray(raw[..., :row].reshape(d, h, w, c))


@dataclass(frozen=True)
class ASTC:
    """An ASTC texture: ``data`` the .astc file (16-byte header, then 16 bytes per block),
    ``shape`` the source's spatial shape (array order), ``channels`` its channels."""

    data: bytes
    block: str
    shape: tuple[int, ...]
    channels: int
    seconds: float  # astcenc's compression, wall clock

    @property
    def nbytes(self) -> int:
        """The blocks' bytes (what a GPU holds), the file header left out."""
        return len(self.data) - 16


def astc_encode(
    img: NDArray[np.uint8], block: str, quality: str = "thorough", threads: int | None = None
) -> ASTC:
    """ASTC of ``img`` ``(h, w, C)`` or ``(d, h, w, C)`` uint8 (C 1 to 4; 3D: slices along
    axis 0) at ``block`` (``"6x6"``; 3D ``"4x4x4"``), LDR linear (``astcenc -cl``, sRGB
    off), the ``-<quality>`` preset."""
    spatial, c = img.shape[:-1], img.shape[-1]
    if len(astc_block(block)) != len(spatial):
        raise ValueError(f"block {block} does not fit a {len(spatial)}D array")
    pix = np.concatenate([img, np.zeros((*spatial, 1), np.uint8)], -1) if c == 2 else img
    with tempfile.TemporaryDirectory(prefix="wavetex-astc-") as tmp:
        src, out = Path(tmp) / "in.png", Path(tmp) / "out.astc"
        extra: list[str] = []
        if len(spatial) == 2:
            _write_png(src, pix)
        else:
            for i, s in enumerate(pix):
                _write_png(Path(tmp) / f"in_{i}.png", s)
            extra = ["-zdim", str(spatial[0])]
        t = time.perf_counter()
        _astcenc("-cl", str(src), str(out), block, f"-{quality}", *extra, threads=threads)
        sec = time.perf_counter() - t
        return ASTC(out.read_bytes(), block, tuple(spatial), c, sec)


def astc_decode(astc: ASTC, threads: int | None = None) -> NDArray[np.uint8]:
    """The texels of :func:`astc_encode` (``astcenc -dl``): its input's shape, uint8."""
    with tempfile.TemporaryDirectory(prefix="wavetex-astc-") as tmp:
        src = Path(tmp) / "in.astc"
        src.write_bytes(astc.data)
        out = Path(tmp) / ("out.png" if len(astc.shape) == 2 else "out.ktx")
        _astcenc("-dl", str(src), str(out), threads=threads)
        dec = _read_png(out) if len(astc.shape) == 2 else _read_ktx(out)
    if dec.shape[-1] < astc.channels:  # a grey decode of one channel's data stays one
        dec = np.repeat(dec, astc.channels, axis=-1)
    return np.ascontiguousarray(dec[..., : astc.channels]).reshape(*astc.shape, astc.channels)


def to_u8(values: NDArray) -> tuple[NDArray[np.uint8], float, float]:
    """``values`` as 8 bits: (texels, lo, span), ``lo + texel / 255 * span`` the value;
    uint8 data as it is, anything else its range scaled to 0..255 (as :func:`bc4_encode`)."""
    if values.dtype == np.uint8:
        return values, 0.0, 255.0
    lo, hi = float(values.min()), float(values.max())
    span = hi - lo or 1.0
    return np.rint((values.astype(np.float64) - lo) / span * 255).astype(np.uint8), lo, span


def astc_scaled(
    values: NDArray, block: str, quality: str = "thorough", threads: int | None = None
) -> tuple[ASTC, NDArray[np.float32]]:
    """ASTC of ``values`` (*spatial, C) of any type through :func:`to_u8`: (the texture,
    the values it decodes to, float32)."""
    v8, lo, span = to_u8(values)
    astc = astc_encode(v8, block, quality, threads)
    rec = lo + astc_decode(astc, threads).astype(np.float32) / 255 * span
    return astc, rec.astype(np.float32)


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
