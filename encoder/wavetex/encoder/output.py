"""Writing files the commands produce: checked output paths, atomic writes, images.

Shared by every command that writes (``wavetex decode``, ``wavetex render``): an output
path is checked before any work (:func:`check_output`), and each file appears whole or not
at all (:func:`atomic_write`: a temporary name beside it, then a rename).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.container import new_file_mode
from wavetex.encoder.errors import InputError

__all__ = ["atomic_write", "check_output", "write_array", "write_image"]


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
    through OpenImageIO, the format chosen by ``path``'s extension."""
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
    ok = out.open(path, spec) and out.write_image(np.ascontiguousarray(pixels))
    out.close()
    if not ok:
        raise InputError(f"{path}: cannot write ({out.geterror() or oiio.geterror()})")


def write_array(path: Path, data: NDArray, source_dtype: np.dtype) -> None:
    """Write ``data`` ``(*shape, C)`` float32 atomically: .npy as float32 in the original
    shape (a trailing channel axis of 1 dropped); images (2D only) through OpenImageIO in the
    source's integer type (rounded, clipped) or as float32."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        array = data[..., 0] if data.shape[-1] == 1 else data
        atomic_write(path, lambda tmp: np.save(tmp, array.astype(np.float32)))
        return
    if data.ndim != 3:
        raise InputError(f"{path}: {data.ndim - 1}D data can be decoded to .npy only")
    if suffix == ".png" and source_dtype not in (np.dtype(np.uint8), np.dtype(np.uint16)):
        raise InputError(
            f"{path}: PNG holds 8/16-bit integers; decode {source_dtype} data to .exr, .tif or .npy"
        )
    if suffix == ".exr":
        pixels = data.astype(np.float32)
    elif np.issubdtype(source_dtype, np.integer) and source_dtype.itemsize <= 2:
        info = np.iinfo(source_dtype)
        pixels = np.clip(np.rint(data), info.min, info.max).astype(source_dtype)
    else:
        pixels = data.astype(np.float32)
    atomic_write(path, lambda tmp: write_image(tmp, pixels))
