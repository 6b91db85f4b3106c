"""The display path: decoded values -> 8-bit RGBA pixels that show the data.

One mapping per kind of data, chosen from the manifest (:func:`display_for`):

- photographs (8- and 16-bit images whose values span their type): ``value / type max``,
  already sRGB-encoded; alpha likewise;
- linear float images (EXR, HDR): ``exposure * value`` through the sRGB transfer
  function (IEC 61966-2-1), clipped to [0, 1]; alpha as stored (0..1);
- everything else (elevations, CT/MRI, arrays, integer data that does not span its type):
  a window ``[lo, hi]`` mapped linearly to [0, 1], grey for one channel; the default
  window is the robust range of the valid data (its 0.5 and 99.5 percentiles, as the
  encoder measured them: ``stats["window"]``), or ``--window LO,HI``.

Samples that carry no value (nodata) get alpha 0. BRDF values are radiance: they are
shown by the brdf scene (exposure, sRGB), and as a table through the window here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, kw_only=True)
class Display:
    """How values map to [0, 1]: ``(exposure * value - lo) / (hi - lo)``, then the sRGB
    transfer when ``srgb``; ``alpha_peak`` maps a fourth (alpha) channel to [0, 1]."""

    lo: float
    hi: float
    exposure: float = 1.0
    srgb: bool = False
    alpha_peak: float = 1.0


def is_photo(kind: str, source_dtype: str, stats: dict[str, Any]) -> bool:
    """An 8- or 16-bit image whose values span their type (its valid maximum is above half
    the type's maximum): PSNR against the type maximum, shown as stored."""
    dtype = np.dtype(source_dtype)
    if kind != "image" or dtype not in (np.dtype(np.uint8), np.dtype(np.uint16)):
        return False
    top = stats.get("range", [0, np.iinfo(dtype).max])[1]
    return float(top) > np.iinfo(dtype).max / 2


def display_for(
    kind: str,
    source_dtype: str,
    stats: dict[str, Any],
    *,
    window: tuple[float, float] | None = None,
    exposure: float | None = None,
) -> Display:
    """The :class:`Display` of a dataset (module docstring); ``window`` and ``exposure``
    override the defaults where the kind uses them."""
    dtype = np.dtype(source_dtype)
    if window is None and is_photo(kind, source_dtype, stats):
        peak = float(np.iinfo(dtype).max)
        return Display(lo=0.0, hi=peak, exposure=exposure or 1.0, alpha_peak=peak)
    if window is None and kind == "image" and np.issubdtype(dtype, np.floating):
        return Display(lo=0.0, hi=1.0, exposure=exposure or 1.0, srgb=True)
    if window is None:
        lo, hi = stats.get("window") or stats.get("range") or (0.0, 1.0)
        window = (float(lo), float(hi))
    lo, hi = window
    if not hi > lo:
        hi = lo + 1.0
    alpha = float(np.iinfo(dtype).max) if np.issubdtype(dtype, np.integer) else 1.0
    return Display(lo=lo, hi=hi, exposure=exposure or 1.0, alpha_peak=alpha)


def srgb_encode(linear: NDArray[np.float32]) -> NDArray[np.float32]:
    """The sRGB transfer function (IEC 61966-2-1) of values in [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(
        np.float32
    )


def to_pixels(
    values: NDArray[np.floating],
    display: Display,
    valid: NDArray[np.bool_] | None = None,
) -> NDArray[np.uint8]:
    """``values`` ``(H, W, C)`` (C in 1..4) -> ``(H, W, 4)`` uint8 RGBA by ``display``; one
    channel is grey, two are red and green; ``valid`` ``(H, W)`` false -> alpha 0."""
    v = np.asarray(values, np.float32)
    colour = v[..., : min(v.shape[-1], 3)] * np.float32(display.exposure)
    colour = (colour - np.float32(display.lo)) / np.float32(display.hi - display.lo)
    if display.srgb:
        colour = srgb_encode(colour)
    colour = np.clip(colour, 0.0, 1.0)
    if colour.shape[-1] == 1:
        colour = np.repeat(colour, 3, axis=-1)
    elif colour.shape[-1] == 2:
        colour = np.concatenate([colour, np.zeros_like(colour[..., :1])], axis=-1)
    if v.shape[-1] == 4:
        alpha = np.clip(v[..., 3:] / np.float32(display.alpha_peak), 0.0, 1.0)
    else:
        alpha = np.ones_like(colour[..., :1])
    if valid is not None:
        alpha = np.where(valid[..., None], alpha, 0.0)
    rgba = np.concatenate([colour, alpha], axis=-1)
    return np.rint(rgba * 255).astype(np.uint8)
