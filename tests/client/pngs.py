"""Reading the 8-bit PNGs the render tests write, as stored."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def read_png(path: Path) -> np.ndarray:
    """``(H, W, C)`` uint8 of an 8-bit PNG, colour as stored (not multiplied by alpha)."""
    import OpenImageIO as oiio

    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # colour as stored, not times alpha
    image = oiio.ImageInput.open(str(path), config)
    assert image is not None and image.spec().format == oiio.UINT8
    pixels = image.read_image(oiio.UINT8)
    image.close()
    assert isinstance(pixels, np.ndarray)
    return pixels
