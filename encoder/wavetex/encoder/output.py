"""Writing files the commands produce: checked output paths, atomic writes, images.

Shared by every command that writes (``wavetex decode``, ``wavetex render``): an output
path is checked before any work (:func:`check_output`), and each file appears whole or not
at all (:func:`atomic_write`: a temporary name beside it, then a rename).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.container import new_file_mode
from wavetex.encoder.display import (
    Display,
    display_for,
    manifest_nodata,
    to_pixels,
    valid_samples,
)
from wavetex.encoder.errors import InputError

__all__ = [
    "atomic_write",
    "check_output",
    "png_display",
    "png_keeps_values",
    "png_uses_display",
    "write_array",
    "write_image",
    "write_memory",
]


def check_output(path: Path, suffixes: tuple[str, ...]) -> None:
    """Refuse ``path`` unless it ends in one of ``suffixes`` and its folder exists."""
    if path.suffix.lower() not in suffixes:
        raise InputError(f"{path}: output must end in one of {', '.join(suffixes)}")
    if not path.parent.resolve().is_dir():
        raise InputError(f"{path}: directory {path.parent} does not exist")


def atomic_write(path: Path, write: Callable[[str], None]) -> None:
    """Write through ``write(tmp)`` to a temporary name beside ``path``, then rename."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, new_file_mode())
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_image(path: str, pixels: NDArray) -> None:
    """Write ``pixels`` ``(H, W, C)`` (uint8, uint16, int8, int16 or float32; row 0 = top)
    through OpenImageIO, the format chosen by ``path``'s extension, values as given (a
    fourth channel is unassociated alpha, as PNG stores it)."""
    import OpenImageIO as oiio

    kinds = {
        np.uint8: oiio.UINT8,
        np.uint16: oiio.UINT16,
        np.int16: oiio.INT16,
        np.int8: oiio.INT8,
        np.float32: oiio.FLOAT,
    }
    height, width, channels = pixels.shape
    out = oiio.ImageOutput.create(path)
    if out is None:
        raise InputError(f"{path}: cannot write ({oiio.geterror()})")
    spec = oiio.ImageSpec(width, height, channels, kinds[pixels.dtype.type])
    # the values as given: without this, PNG and TIFF writers divide colour by alpha
    spec.attribute("oiio:UnassociatedAlpha", 1)
    ok = out.open(path, spec) and out.write_image(np.ascontiguousarray(pixels))
    out.close()
    if not ok:
        raise InputError(f"{path}: cannot write ({out.geterror() or oiio.geterror()})")


def png_keeps_values(source_dtype: np.dtype) -> bool:
    """A PNG holds ``source_dtype`` data as it is (8- and 16-bit unsigned integers); other
    data is written to PNG through a display mapping (:func:`write_array`)."""
    return np.dtype(source_dtype) in (np.dtype(np.uint8), np.dtype(np.uint16))


def png_uses_display(
    path: Path,
    source_dtype: np.dtype,
    window: tuple[float, float] | None = None,
    exposure: float | None = None,
) -> bool:
    """Whether :func:`write_array` writes 2D data to ``path`` through the display mapping:
    a .png of data a PNG does not hold as it is, or with a ``window`` or ``exposure``."""
    keep = window is None and exposure is None and png_keeps_values(source_dtype)
    return path.suffix.lower() == ".png" and not keep


# bytes per texel the display mapping (to_pixels' float32 temporaries) holds; measured at
# most 81 for 1 to 4 channels, uint8 to float32 (tests/encoder/test_input_bounds.py)
DISPLAY_BYTES_PER_TEXEL = 96


def write_memory(path: Path, shape: tuple[int, ...], source_dtype: np.dtype, display: bool) -> int:
    """Bytes :func:`write_array` holds besides the decoded data ``shape`` ``(*spatial, C)``
    float32 it writes: .npy and float images none (the data is written as it is), integer
    images one float32 copy and the result (``4 + itemsize`` per sample), a PNG through the
    display mapping (``display``) :data:`DISPLAY_BYTES_PER_TEXEL` per texel."""
    samples = math.prod(shape)
    texels = samples // max(shape[-1], 1)
    dtype = np.dtype(source_dtype)
    if display:
        return texels * DISPLAY_BYTES_PER_TEXEL
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".exr") and np.issubdtype(dtype, np.integer) and dtype.itemsize <= 2:
        return samples * (4 + dtype.itemsize)
    return 0


def png_display(
    path: Path,
    manifest: Any,
    data: NDArray,
    window: tuple[float, float] | None = None,
    exposure: float | None = None,
) -> tuple[Display | None, NDArray[np.bool_] | None]:
    """``(display, valid)`` for :func:`write_array` of decoded ``data`` ``(H, W, C)`` of a
    container with ``manifest``: for a .png of data a PNG does not hold as it is
    (:func:`png_keeps_values`), or with a ``window`` or ``exposure``, the container's
    display mapping (:func:`wavetex.encoder.display.display_for`; void samples: NaN or the
    nodata value); else ``(None, None)``: the values kept."""
    if not png_uses_display(path, manifest.source_dtype, window, exposure) or data.ndim != 3:
        return None, None
    _, nodata = manifest_nodata(manifest)
    valid = valid_samples(data, nodata)
    display = display_for(
        manifest.kind, manifest.source_dtype, manifest.stats, window=window, exposure=exposure,
        values=data, valid=valid, transform=manifest.transform,
    )  # fmt: skip
    return display, valid


def write_array(
    path: Path,
    data: NDArray,
    source_dtype: np.dtype,
    display: Display | None = None,
    valid: NDArray[np.bool_] | None = None,
) -> None:
    """Write ``data`` ``(*shape, C)`` float32 atomically: .npy as float32 in the original
    shape (a trailing channel axis of 1 dropped); images (2D only) through OpenImageIO in the
    source's integer type (rounded, clipped) or as float32. A PNG with ``display`` is 8-bit
    through :func:`wavetex.encoder.display.to_pixels` (RGB, RGBA when the data has alpha or
    ``valid`` ``(H, W)`` marks void samples, which get alpha 0); without, the data must be
    8/16-bit unsigned (:func:`png_keeps_values`), kept as it is."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        array = data[..., 0] if data.shape[-1] == 1 else data
        atomic_write(path, lambda tmp: np.save(tmp, array.astype(np.float32, copy=False)))
        return
    if data.ndim != 3:
        raise InputError(f"{path}: {data.ndim - 1}D data can be decoded to .npy only")
    if suffix == ".png" and display is not None:
        rgba = to_pixels(data, display, valid)
        keep_alpha = data.shape[-1] == 4 or (valid is not None and not valid.all())
        pixels = rgba if keep_alpha else np.ascontiguousarray(rgba[..., :3])
        atomic_write(path, lambda tmp: write_image(tmp, pixels))
        return
    if suffix == ".png" and not png_keeps_values(source_dtype):
        raise InputError(
            f"{path}: PNG holds 8/16-bit integers; decode {source_dtype} data to .exr, .tif or .npy"
        )
    if suffix != ".exr" and np.issubdtype(source_dtype, np.integer) and source_dtype.itemsize <= 2:
        info = np.iinfo(source_dtype)
        rounded = np.rint(data)  # one float32 copy, clipped in place (write_memory)
        np.clip(rounded, info.min, info.max, out=rounded)
        pixels = rounded.astype(source_dtype)
        del rounded
    else:
        pixels = data.astype(np.float32, copy=False)
    atomic_write(path, lambda tmp: write_image(tmp, pixels))
