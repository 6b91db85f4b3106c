"""What a view shows: the finest level of a quad view (the view itself, its box of array
coordinates and the bytes each needs: :mod:`wavetex.encoder.plan`).

**Level of a quad view.** A ``(width, height)`` view of the region ``(x0, y0, x1, y1)``
(normalized, texture order: x = the last array axis, y = the one before) spans
``t_x = (x1 - x0) * shape[-1]`` finest-level texels over ``width`` pixels, so
``r = max(t_x / width, t_y / height)`` texels per pixel along the worst axis (1D data: x
only). Level ``L`` has ``2**(h - L)`` times fewer texels, and the view shows

    L = h - max(0, ceil(log2 r)),   clamped to [0, h],

the finest level with at most one texel per pixel on both axes: any finer level would put
more than one texel under some pixel, and a pixel-centre sample would skip texels. (A zoom
in, ``r <= 1``, shows the finest level.) Leading axes of 3D/4D slices do not count.
"""

from __future__ import annotations

import math

from wavetex.encoder.container import Manifest
from wavetex.encoder.plan import FULL_REGION, Region


def texels_per_pixel(m: Manifest, size: tuple[int, int], region: Region = FULL_REGION) -> float:
    """Finest-level texels per pixel along the worst displayed axis of a ``(width, height)``
    view of ``region`` ``(x0, y0, x1, y1)``."""
    x0, y0, x1, y1 = region
    ratios = [(x1 - x0) * m.shape[-1] / size[0]]
    if m.dims > 1:
        ratios.append((y1 - y0) * m.shape[-2] / size[1])
    return max(ratios)


def quad_level(m: Manifest, size: tuple[int, int], region: Region = FULL_REGION) -> int:
    """The finest level a ``(width, height)`` view of ``region`` shows (module docstring)."""
    mantissa, exponent = math.frexp(texels_per_pixel(m, size, region))  # r = mantissa * 2**e
    steps = exponent - 1 if mantissa == 0.5 else exponent  # ceil(log2 r), exactly
    return min(max(m.levels - max(steps, 0), 0), m.levels)


def texel_size(m: Manifest, level: int, region: Region = FULL_REGION) -> tuple[int, int]:
    """``(width, height)`` of a view of ``region`` with one texel of ``level`` per pixel
    (rounded up; at least 1; height 1 for 1D data)."""
    x0, y0, x1, y1 = region
    scale = 2.0 ** (level - m.levels)

    def count(extent: float, texels: int) -> int:  # the 1e-9 absorbs float rounding
        return max(1, math.ceil(extent * texels * scale - 1e-9))

    return count(x1 - x0, m.shape[-1]), count(y1 - y0, m.shape[-2]) if m.dims > 1 else 1
