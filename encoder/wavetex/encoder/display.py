"""The display path: decoded values -> 8-bit RGBA pixels that show the data.

One mapping per kind of data, chosen from the manifest (:func:`display_for`):

- photographs (8- and 16-bit images whose values span their type): ``value / type max``,
  already sRGB-encoded; alpha likewise;
- linear float images (EXR, HDR): ``exposure * value`` through the sRGB transfer
  function (IEC 61966-2-1), clipped to [0, 1]; alpha as stored (0..1). The default
  exposure maps the median luminance (Rec. 709) of the values shown to 0.18, the
  photographic middle grey (:func:`key_exposure`), so radiance in any unit shows;
- everything else (elevations, CT/MRI, arrays, integer data that does not span its type):
  a window ``[lo, hi]`` mapped linearly to [0, 1], grey for one channel; the default
  window is the robust range of the valid data (its 0.5 and 99.5 percentiles, as the
  encoder measured them: ``stats["window"]``), or ``--window LO,HI``; containers written
  before the window was recorded fall back to ``stats["range"]``, then to ``[0, peak]``
  (the dtype maximum of integer sources, ``stats["peak"]`` of float ones).

Data coded in the log domain that is not an image (BRDF tables: values over six orders
of magnitude) goes through the window in that domain: ``asinh(value / s)`` between
``asinh(lo / s)`` and ``asinh(hi / s)`` (``s`` the manifest's transform scale), so a
diffuse slice is not lost below the first 8-bit step of a window stretched by the
specular peak. Samples that carry no value (nodata: :func:`valid_samples`) get alpha 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.errors import InputError


@dataclass(frozen=True, kw_only=True)
class Display:
    """How values map to [0, 1]: ``(exposure * value - lo) / (hi - lo)``, then the sRGB
    transfer when ``srgb``; ``alpha_peak`` maps a fourth (alpha) channel to [0, 1]."""

    lo: float
    hi: float
    exposure: float = 1.0
    srgb: bool = False
    alpha_peak: float = 1.0
    mapping: str = "window"  # "photo", "exposure" (linear float through sRGB), "window",
    # or "log-window": values through asinh(v / log_scale) first, lo and hi in that domain
    log_scale: float | None = None

    def record(self) -> dict[str, object]:
        """The mapping as JSON (``wavetex render --json``'s ``display``)."""
        return {
            "mapping": self.mapping,
            "window": [self.lo, self.hi],
            "exposure": self.exposure,
            "srgb": self.srgb,
            **({"log_scale": self.log_scale} if self.log_scale is not None else {}),
        }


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
    values: NDArray[np.floating] | None = None,
    valid: NDArray[np.bool_] | None = None,
    transform: dict[str, Any] | None = None,
) -> Display:
    """The :class:`Display` of a dataset (module docstring); ``window`` and ``exposure``
    override the defaults where the kind uses them. ``values`` ``(..., C)`` (with
    ``valid`` ``(...)``): what will be shown, for the default exposure of linear float
    images (:func:`key_exposure`; without them: 1). ``transform``: the manifest's value
    transform (an asinh one puts non-image data through the log-domain window)."""
    dtype = np.dtype(source_dtype)
    if window is None and is_photo(kind, source_dtype, stats):
        peak = float(np.iinfo(dtype).max)
        return Display(lo=0.0, hi=peak, exposure=exposure or 1.0, alpha_peak=peak, mapping="photo")
    if window is None and kind == "image" and np.issubdtype(dtype, np.floating):
        if exposure is None:
            exposure = key_exposure(values, valid) if values is not None else 1.0
        return Display(lo=0.0, hi=1.0, exposure=exposure, srgb=True, mapping="exposure")
    if window is None:
        lo, hi = stats.get("window") or stats.get("range") or (0.0, _old_peak(dtype, stats))
        window = (float(lo), float(hi))
    lo, hi = window
    alpha = float(np.iinfo(dtype).max) if np.issubdtype(dtype, np.integer) else 1.0
    if transform and transform.get("type") == "asinh" and kind != "image":
        s = float(transform["scale"])
        lo, hi = float(np.arcsinh(lo / s)), float(np.arcsinh(hi / s))
        if not hi > lo:
            hi = lo + 1.0
        return Display(
            lo=lo, hi=hi, exposure=exposure or 1.0, alpha_peak=alpha, mapping="log-window",
            log_scale=s,
        )  # fmt: skip
    if not hi > lo:
        hi = lo + 1.0
    return Display(lo=lo, hi=hi, exposure=exposure or 1.0, alpha_peak=alpha)


def _old_peak(dtype: np.dtype, stats: dict[str, Any]) -> float:
    """What containers written before ``stats["range"]`` mapped to white."""
    if np.issubdtype(dtype, np.integer):
        return float(np.iinfo(dtype).max)
    return float(stats.get("peak") or 1.0)


KEY = 0.18  # middle grey: where the default exposure puts the median luminance


def key_exposure(values: NDArray[np.floating], valid: NDArray[np.bool_] | None = None) -> float:
    """``KEY / median luminance`` of ``values`` ``(..., C)`` (Rec. 709 weights for 3-4
    channels, channel 0 otherwise) over the ``valid`` finite samples with a positive
    luminance; 1 when there are none."""
    v = np.asarray(values, np.float64)
    if v.shape[-1] >= 3:
        lum = v[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
    else:
        lum = v[..., 0]
    keep = np.isfinite(lum) & (lum > 0)
    if valid is not None:
        keep &= valid
    if not keep.any():
        return 1.0
    return float(KEY / np.median(lum[keep]))


def manifest_nodata(manifest: Any) -> tuple[bool, float | None]:
    """``(has nodata, its value)`` of a manifest (format 3 ``nodata``: ``{"value": V}``, V
    None for NaN; a version 2 file has none)."""
    nodata = getattr(manifest, "nodata", None)
    if nodata is None:
        return False, None
    value = nodata.get("value") if isinstance(nodata, dict) else getattr(nodata, "value", nodata)
    return True, None if value is None else float(value)


def valid_samples(values: NDArray[np.floating], nodata: float | None) -> NDArray[np.bool_]:
    """``(...)`` bool: the samples of decoded ``values`` ``(..., C)`` that carry a value:
    no channel NaN and, when the container's nodata is a number, not every channel equal
    to it (the decoders write it, or NaN, into voids)."""
    v = np.asarray(values)
    valid = np.asarray(~np.isnan(v).any(axis=-1))
    if nodata is not None:
        valid &= ~(v == np.float32(nodata)).all(axis=-1)
    return valid


def parse_window(text: str | None) -> tuple[float, float] | None:
    """``--window LO,HI`` (``wavetex render``, ``wavetex decode``): two finite numbers in
    data units, LO < HI; None stays None."""
    if text is None:
        return None
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"--window {text!r}: expected LO,HI (two numbers)") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise InputError(f"--window {text!r}: needs finite LO < HI")
    return lo, hi


def parse_exposure(value: float | None) -> float | None:
    """``--exposure``: a positive finite number; None stays None."""
    if value is not None and not (np.isfinite(value) and value > 0):
        raise InputError(f"--exposure {value}: must be a positive number")
    return value


def srgb_encode(linear: NDArray[np.float32]) -> NDArray[np.float32]:
    """The sRGB transfer function (IEC 61966-2-1) of values in [0, 1] (inverse:
    :func:`srgb_decode`; ``wt_srgb_encode`` in the scenes' GLSL)."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(
        np.float32
    )


def srgb_decode(encoded: NDArray[np.floating]) -> NDArray[np.float32]:
    """The inverse of :func:`srgb_encode`: sRGB values in [0, 1] to linear."""
    c = np.clip(np.asarray(encoded, np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def to_pixels(
    values: NDArray[np.floating],
    display: Display,
    valid: NDArray[np.bool_] | None = None,
) -> NDArray[np.uint8]:
    """``values`` ``(H, W, C)`` (C in 1..4) -> ``(H, W, 4)`` uint8 RGBA by ``display``; one
    channel is grey, two are red and green; ``valid`` ``(H, W)`` false -> alpha 0."""
    v = np.nan_to_num(np.asarray(values, np.float32), nan=0.0)
    colour = v[..., : min(v.shape[-1], 3)] * np.float32(display.exposure)
    if display.log_scale is not None:
        colour = np.arcsinh(colour / np.float32(display.log_scale))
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
