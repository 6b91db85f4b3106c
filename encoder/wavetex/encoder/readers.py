"""Read input files into :class:`Dataset`: images, volumes, arrays, raw files, DEMs and BRDFs.

Every reader returns data of shape (*spatial, C), channels last, C in 1..4, in the file's
native dtype (uint8, int8, uint16, int16, uint32, int32, float32, float64; float16 becomes
float32, bool becomes uint8; big-endian data becomes native-endian). Values are neither
normalised nor checked for NaN/Inf. Every bad input raises :class:`InputError` with a one-line
message that starts with the path.

What the file says about its values travels with them: :attr:`Dataset.nodata` is the value
that marks a sample without data (SRTM voids: -32768; a user's ``nodata``), which the encoder
leaves out of the error and fills (:mod:`wavetex.encoder.nodata`); float images (EXR, HDR,
float TIFF) are linear radiance, ``extra["color"] = "linear"``, which the display path
shows through an exposure and the sRGB transfer (:mod:`wavetex.encoder.display`).
"""

from __future__ import annotations

import io
import json
import math
import operator
import os
import sys
import tempfile
import zipfile
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path, PurePosixPath
from typing import Any

import h5py
import nibabel
import numpy as np
import OpenImageIO as oiio
from nibabel.filebasedimages import ImageFileError
from numpy.typing import NDArray

from wavetex.encoder import brdf
from wavetex.encoder.container import KINDS, Kind
from wavetex.encoder.errors import InputError

VOLUME_SUFFIXES = (".nii", ".nii.gz", ".mgz", ".mgh")
RAW_SUFFIXES = (".raw", ".bin")
ALLOWED_DTYPES = frozenset(
    np.dtype(t)
    for t in ("uint8", "int8", "uint16", "int16", "uint32", "int32", "float32", "float64")
)
ARRAY_AXES = {"image": ("y", "x"), "volume": ("x", "y", "z")}
SRTM_SIZES = {2 * n * n: n for n in (1201, 3601)}
SRTM_VOID = -32768
MERL_DIMS = (90, 90, 180)
MERL_SCALE = np.array([1.0 / 1500, 1.15 / 1500, 1.66 / 1500])
NBRDF_ACTIVATIONS = ["relu", "relu", "linear"]
MAX_MODEL_BYTES = 1 << 24  # a member of a neural BRDF zip (the MERL fits: 19 KB at most)
# name -> (BRDF function, grid description from RES, default RES, largest RES, parameters)
ANALYTIC: dict[
    str, tuple[brdf.BrdfFunction, Callable[[int], dict], int, int, Mapping[str, object]]
] = {
    "ward": (brdf.ward_brdf, brdf.anisotropic_info, 32, 64, brdf.WARD),
    "blinn": (brdf.blinn_brdf, lambda r: brdf.isotropic_info(r, r, 2 * r), 90, 256, brdf.BLINN),
}


@dataclass(frozen=True, kw_only=True)
class Dataset:
    """One input dataset.

    data: (*spatial, C), spatial axes in array order, channels last, C in 1..4.
    kind: "image" | "volume" | "brdf" | "array".
    name: short name (file stem, "merl:alum-bronze", "analytic:ward").
    axes: one name per spatial axis; channel_names: one per channel.
    extra: JSON-serialisable metadata for the manifest (source, spacing, BRDF convention, ...).
    nodata: the value of the samples that carry none (in every channel), or None; NaN/Inf in
        float data are nodata anyway. :func:`~wavetex.encoder.encoding.encode_dataset` uses
        it unless its options give one.
    """

    data: NDArray
    kind: Kind
    name: str
    axes: tuple[str, ...]
    channel_names: tuple[str, ...]
    extra: dict[str, Any]
    nodata: float | None = None


def _error(path: str, problem: str) -> InputError:
    return InputError(" ".join(f"{path}: {problem}".split()))


def _suffix(path: str) -> str:
    name = Path(path).name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else Path(name).suffix


def _stem(path: str) -> str:
    name = Path(path).name
    return name[: -len(_suffix(path))] if _suffix(path) else name


def _image_suffixes() -> frozenset[str]:
    """File extensions OpenImageIO has a reader for (without its pseudo-formats)."""
    suffixes: set[str] = set()
    for entry in oiio.get_string_attribute("extension_list").split(";"):
        fmt, _, exts = entry.partition(":")
        if fmt not in ("null", "term"):
            suffixes.update("." + e for e in exts.split(","))
    return frozenset(suffixes)


def _read_bytes(path: str, sizes: Callable[[int], str | None] | None = None) -> bytes:
    """The file's bytes; ``sizes(n)``, when given, says what is wrong with a file of ``n``
    bytes (None: nothing), asked before reading, so that a huge file of a fixed-size
    format is refused without reading it into memory."""
    try:
        if sizes is not None and (problem := sizes(os.stat(path).st_size)):
            raise _error(path, problem)
        return Path(path).read_bytes()
    except OSError as err:
        raise _error(path, f"cannot read file ({err.strerror or err})") from err


def _text(name: bytes | str) -> str:
    return name.decode() if isinstance(name, bytes) else str(name)


def native_dtype(dtype: np.dtype, path: str) -> np.dtype:
    """The dtype data stored as ``dtype`` is read as: native-endian and allowed (float16 ->
    float32, bool -> uint8)."""
    if dtype == np.bool_:
        return np.dtype(np.uint8)
    if dtype == np.float16:
        return np.dtype(np.float32)
    native = dtype.newbyteorder("=")
    if native not in ALLOWED_DTYPES:
        raise _error(path, f"unsupported data type {dtype}")
    return native


def _native(data: NDArray, path: str) -> NDArray:
    """``data`` as :func:`native_dtype` reads it."""
    return np.asarray(data, dtype=native_dtype(data.dtype, path))


def _dataset(path: str, data: NDArray, kind: str, axes: Sequence[str], **fields: Any) -> Dataset:
    """Check ``data`` (*spatial, C) and wrap it; ``fields`` are name, channel_names, extra."""
    if data.ndim < 2 or data.size == 0:
        raise _error(path, f"empty or 0-d data (shape {data.shape})")
    if not 1 <= data.shape[-1] <= 4:
        raise _error(path, f"{data.shape[-1]} channels; 1 to 4 are supported")
    if len(axes) != data.ndim - 1:
        raise _error(path, f"kind {kind!r} needs {len(axes)} spatial axes, got shape {data.shape}")
    if kind not in KINDS:
        raise _error(path, f"unknown kind {kind!r} (expected one of {', '.join(KINDS)})")
    return Dataset(data=_native(data, path), kind=kind, axes=tuple(axes), **fields)


def split_material(text: str) -> tuple[str, str | None]:
    """``fits.zip#NAME`` -> ``("fits.zip", "NAME")``; any other input -> ``(text, None)``."""
    if ".zip#" not in text.lower():
        return text, None
    path, _, material = text.rpartition("#")
    return path, material or None


def read_dataset(
    path: str | os.PathLike,
    *,
    kind: str | None = None,
    shape: Sequence[int] | None = None,
    dtype: str | None = None,
    channels_last: bool = False,
    material: str | None = None,
    nodata: float | None = None,
) -> Dataset:
    """Read ``path`` into a :class:`Dataset`; ``kind=None`` infers the kind from the extension.
    ``nodata`` (a finite number) marks the samples without data, replacing the file's own
    (SRTM: -32768).

    * images (PNG, JPEG, TIFF, EXR, HDR, anything OpenImageIO reads): (H, W, C), row 0 = top.
    * volumes (.nii, .nii.gz, .mgz, .mgh): (X, Y, Z, 1), NIfTI axis order.
    * .npy: all axes spatial (C = 1) unless ``channels_last``; kind "array" unless given.
    * raw (.raw, .bin, or any path when ``shape`` and ``dtype`` are given): ``shape`` in array
      order (including the channel axis when ``channels_last``), numpy ``dtype`` string.
    * SRTM .hgt: (N, N, 1) int16 elevation, row 0 = north edge, nodata -32768 (voids).
    * BRDFs: MERL .binary, neural MERL fits ``fits.zip`` / ``fits.zip#NAME`` (or ``material``),
      and ``analytic:NAME[:RES]`` (NAME in ward, blinn); see :mod:`wavetex.encoder.brdf`.
    """
    text = os.fspath(path)
    suffix = _suffix(text)
    if kind is not None and kind not in KINDS:
        raise _error(text, f"unknown kind {kind!r} (expected one of {', '.join(KINDS)})")
    if (shape is None) != (dtype is None):
        raise _error(text, "raw input needs both shape and dtype")
    if nodata is not None and not math.isfinite(nodata):
        raise _error(text, f"nodata {nodata} is not a finite number (NaN/Inf are nodata anyway)")
    zip_path, zip_material = split_material(text)
    if zip_material and material not in (None, zip_material):
        raise _error(text, f"material {material!r} contradicts the '#{zip_material}' suffix")
    is_zip = _suffix(zip_path) == ".zip"
    if material is not None and not is_zip:
        raise _error(text, "material only applies to a neural BRDF .zip")
    raw = shape is not None or suffix in RAW_SUFFIXES
    if channels_last and not (raw or suffix == ".npy"):
        raise _error(text, "channels_last only applies to .npy and raw files")

    if raw:
        if shape is None or dtype is None:
            raise _error(text, "raw files need shape and dtype")
        dataset = _read_raw(text, kind, shape, dtype, channels_last)
    elif suffix == ".npy":
        dataset = _read_npy(text, kind, channels_last)
    elif text.startswith("analytic:"):
        dataset = _read_analytic(text)
    elif is_zip:
        dataset = _read_neural_brdf(zip_path, zip_material or material)
    elif suffix == ".binary":
        dataset = _read_merl(text)
    elif suffix == ".hgt":
        dataset = _read_hgt(text)
    elif suffix in VOLUME_SUFFIXES:
        dataset = _read_volume(text)
    elif suffix in _image_suffixes() or kind == "image":
        dataset = _mark_linear(_read_image(text))
    else:
        raise _error(text, f"unsupported file extension {suffix or '(none)'!r}")
    if kind not in (None, dataset.kind):
        raise _error(text, f"this file holds kind {dataset.kind!r}, not {kind!r}")
    if nodata is not None:
        dataset = replace(dataset, nodata=float(nodata))
    return dataset


def declared_shape(
    path: str | os.PathLike,
    *,
    kind: str | None = None,
    shape: Sequence[int] | None = None,
    channels_last: bool = False,
) -> tuple[int, ...] | None:
    """The spatial shape ``path`` declares in its header, read without decoding any data
    (an image's spec, a volume's NIfTI/MGH header, a .npy header, a raw ``shape``), so a
    small file that would decode to a huge array (a decompression bomb) can be refused
    first; None where the format declares none up front or the header is unreadable
    (:func:`read_dataset` then says what is wrong). Image axes: (height, width) as stored."""
    declared = _declared(os.fspath(path), kind, shape, channels_last)
    return None if declared is None else declared[0]


def declared_samples(
    path: str | os.PathLike,
    *,
    kind: str | None = None,
    shape: Sequence[int] | None = None,
    channels_last: bool = False,
) -> int | None:
    """The samples (texels times channels) ``path`` declares in its header, read as
    :func:`declared_shape` reads it; None where it declares none."""
    declared = _declared(os.fspath(path), kind, shape, channels_last)
    return None if declared is None else math.prod(declared[0]) * declared[1]


def _declared(
    text: str, kind: str | None, shape: Sequence[int] | None, channels_last: bool
) -> tuple[tuple[int, ...], int] | None:
    """``(spatial shape, channels)`` from the header (:func:`declared_shape`)."""
    suffix = _suffix(text)

    def split(dims: tuple[int, ...]) -> tuple[tuple[int, ...], int] | None:
        spatial, channels = (dims[:-1], dims[-1]) if channels_last and dims else (dims, 1)
        return (spatial, channels) if spatial else None

    if shape is not None or suffix in RAW_SUFFIXES:
        return split(tuple(int(n) for n in shape or ()))
    try:
        if suffix == ".npy":
            with open(text, "rb") as f:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    dims, _, _ = np.lib.format.read_array_header_1_0(f)
                else:
                    dims, _, _ = np.lib.format.read_array_header_2_0(f)
            return split(tuple(int(n) for n in dims))
        if suffix in VOLUME_SUFFIXES:
            img: Any = nibabel.load(text)  # the header only: the data stays on disk
            dims = tuple(int(n) for n in img.header.get_data_shape())
            return (dims[:3] if len(dims) == 4 and dims[3] == 1 else dims), 1
        if text.startswith("analytic:") or suffix in (".zip", ".binary", ".hgt"):
            return None
        if suffix in _image_suffixes() or kind == "image":
            inp = oiio.ImageInput.open(text)
            if inp is None:
                oiio.geterror()  # read_dataset reports it
                return None
            try:
                spec = inp.spec()
                return (int(spec.height), int(spec.width)), int(spec.nchannels)
            finally:
                inp.close()
    except (ImageFileError, OSError, ValueError, EOFError, zlib.error):
        return None
    return None


def _mark_linear(dataset: Dataset) -> Dataset:
    """Float images (EXR, HDR, float TIFF) hold linear radiance: ``extra["color"]``."""
    if dataset.data.dtype.kind != "f":
        return dataset
    return replace(dataset, extra={**dataset.extra, "color": "linear"})


def reorient(data: NDArray, orientation: int) -> NDArray:
    """``data`` ``(H, W, C)`` as stored (row 0 = top) -> as displayed under the EXIF
    ``orientation`` (1-8; as ``oiio.ImageBufAlgo.reorient``): 2 mirrored, 3 turned 180
    degrees, 4 flipped, 5 transposed, 6 turned 90 degrees clockwise, 7 transversed, 8 turned
    90 degrees counter-clockwise. Unknown values leave the data as it is."""
    ops = {
        2: lambda a: a[:, ::-1],
        3: lambda a: a[::-1, ::-1],
        4: lambda a: a[::-1],
        5: lambda a: a.transpose(1, 0, 2),
        6: lambda a: a[::-1].transpose(1, 0, 2),
        7: lambda a: a[::-1, ::-1].transpose(1, 0, 2),
        8: lambda a: a[:, ::-1].transpose(1, 0, 2),
    }
    op = ops.get(orientation)
    return data if op is None else np.ascontiguousarray(op(data))


class _HeldStderr:
    """File descriptor 2 held in a temporary file while a C library decodes: libpng prints
    its errors there besides reporting them to OpenImageIO, which would add a second line
    to the one-line error. :meth:`release` passes on what was written (a read that went
    well); otherwise it is dropped, the error saying it. Where fd 2 cannot be duplicated
    (closed), nothing is held."""

    def __enter__(self) -> _HeldStderr:
        self._saved: int | None = None
        self._file = tempfile.TemporaryFile()
        self._release = False
        try:  # what Python buffered goes out before fd 2 moves
            if sys.stderr is not None:
                sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError):
            return self
        try:
            os.dup2(self._file.fileno(), 2)
        except OSError:
            os.close(saved)
            return self
        self._saved = saved
        return self

    def release(self) -> None:
        self._release = True

    def __exit__(self, *exc: object) -> None:
        with self._file:
            if self._saved is None:
                return
            os.dup2(self._saved, 2)
            os.close(self._saved)
            if self._release:
                self._file.seek(0)
                text = self._file.read()
                if text:
                    os.write(2, text)


def _read_image(path: str) -> Dataset:
    """Subimage 0, miplevel 0 through OpenImageIO, native pixel type (half -> float32).

    Colour values are returned as stored: PNG/TIFF alpha stays unassociated. The EXIF
    ``Orientation`` (2-8) is applied (:func:`reorient`), so the array is the image as
    viewers show it; ``extra["orientation"]`` records the tag it undid.
    """
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # values as stored, alpha not premultiplied
    inp = oiio.ImageInput.open(path, config)
    if inp is None:
        raise _error(path, f"cannot open image ({oiio.geterror() or 'unknown error'})")
    try:
        spec = inp.spec()
        if spec.deep or spec.depth > 1:
            raise _error(path, "deep and volumetric images are not supported")
        # spec.format is the widest channel format when the channels differ
        with _HeldStderr() as held:
            pixels = inp.read_image(0, 0, 0, spec.nchannels, spec.format)
            # libjpeg fills a truncated JPEG with grey and only warns: any error or warning
            # the reader recorded (has_error), with or without pixels, refuses the file
            damaged = pixels is None or inp.has_error
            if not damaged:
                held.release()
        if damaged:
            problem = (inp.geterror() or oiio.geterror() or "unknown error").strip()
            raise _error(path, f"truncated or damaged image file ({problem.splitlines()[0]})")
    finally:
        inp.close()
    data = np.asarray(pixels).reshape(spec.height, spec.width, spec.nchannels)
    extra: dict[str, Any] = {"source": Path(path).name, "pixel_format": str(spec.format)}
    orientation = int(spec.get_int_attribute("Orientation", 1))
    if orientation != 1:
        data = reorient(data, orientation)
        extra["orientation"] = orientation
    return _dataset(
        path, data, "image", ("y", "x"), name=_stem(path),
        channel_names=tuple(spec.channelnames), extra=extra,
    )  # fmt: skip


def _read_volume(path: str) -> Dataset:
    """NIfTI / MGH through nibabel; scl_slope/scl_inter applied (then float32) when non-trivial."""
    try:
        img: Any = nibabel.load(path)  # nibabel types it as the base of all its images
        data = np.asanyarray(img.dataobj)
    except (ImageFileError, OSError, ValueError, EOFError, zlib.error) as err:
        raise _error(path, f"cannot read volume ({err})") from err
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise _error(path, f"expected a 3D volume (or 4D with one frame), got shape {data.shape}")
    if data.dtype != img.get_data_dtype():  # nibabel applied a non-trivial scaling
        data = data.astype(np.float32)
    extra = {
        "source": Path(path).name,
        "spacing": [float(z) for z in img.header.get_zooms()[:3]],
        "affine": np.asarray(img.affine, dtype=np.float64).tolist(),
    }
    return _dataset(
        path, data[..., None], "volume", ("x", "y", "z"), name=_stem(path),
        channel_names=("value",), extra=extra,
    )  # fmt: skip


@dataclass(frozen=True)
class ArrayLayout:
    """How an array of .npy or raw is read: ``shape`` ``(*spatial, C)``, its kind, axes and
    channel names."""

    shape: tuple[int, ...]
    kind: str
    axes: tuple[str, ...]
    channel_names: tuple[str, ...]


def array_layout(
    path: str, dims: Sequence[int], kind: str | None, channels_last: bool, default_kind: str
) -> ArrayLayout:
    """The :class:`ArrayLayout` of an array of ``dims``: all axes spatial (one channel)
    unless ``channels_last``."""
    dims = tuple(int(n) for n in dims)
    if not dims or math.prod(dims) == 0:
        raise _error(path, f"empty or 0-d array (shape {dims})")
    shape = dims if channels_last else (*dims, 1)
    spatial = len(shape) - 1
    if not 1 <= spatial <= 4:
        raise _error(path, f"{spatial} spatial axes in shape {shape}; 1 to 4 are supported")
    kind = kind or default_kind
    if kind == "brdf":
        raise _error(path, "arrays cannot be read as kind 'brdf'")
    axes = ARRAY_AXES.get(kind, tuple(f"a{i}" for i in range(spatial)))
    channels = shape[-1]
    names = ("value",) if channels == 1 else tuple(f"c{i}" for i in range(channels))
    return ArrayLayout(shape, kind, tuple(axes), names)


def raw_layout(
    path: str, shape: Sequence[int], dtype: str
) -> tuple[np.dtype, tuple[int, ...], int]:
    """A raw file's stored dtype, dims and byte size from ``--shape`` and ``--dtype``."""
    try:
        stored = np.dtype(dtype)
        dims = tuple(operator.index(s) for s in shape)
    except TypeError as err:
        raise _error(path, f"bad raw shape {shape!r} or dtype {dtype!r} ({err})") from err
    if any(d <= 0 for d in dims):
        raise _error(path, f"raw shape {dims} has non-positive sizes")
    return stored, dims, math.prod(dims) * stored.itemsize


def _from_array(
    path: str, data: NDArray, kind: str | None, channels_last: bool, default_kind: str
) -> Dataset:
    """Wrap an array read from .npy or raw (:func:`array_layout`)."""
    layout = array_layout(path, data.shape, kind, channels_last, default_kind)
    data = data if channels_last else data[..., None]
    return _dataset(
        path, data, layout.kind, layout.axes, name=_stem(path),
        channel_names=layout.channel_names, extra={"source": Path(path).name},
    )  # fmt: skip


def _read_npy(path: str, kind: str | None, channels_last: bool) -> Dataset:
    try:
        data = np.asarray(np.load(path, mmap_mode="r", allow_pickle=False))
    except (OSError, ValueError) as err:
        raise _error(path, f"cannot read .npy ({err})") from err
    return _from_array(path, data, kind, channels_last, "array")


def _read_raw(
    path: str, kind: str | None, shape: Sequence[int], dtype: str, channels_last: bool
) -> Dataset:
    """Headerless file of exactly prod(shape) * itemsize bytes."""
    dt, dims, expected = raw_layout(path, shape, dtype)

    def sizes(n: int) -> str | None:
        return (
            None
            if n == expected
            else f"file has {n} bytes but shape {dims} of {dt} needs {expected}"
        )

    raw = _read_bytes(path, sizes)
    data = np.frombuffer(raw, dtype=dt).reshape(dims)
    spatial = len(dims) - channels_last
    return _from_array(path, data, kind, channels_last, "volume" if spatial == 3 else "array")


def _read_hgt(path: str) -> Dataset:
    """SRTM tile: square big-endian int16 metres, row 0 = north edge, voids = -32768 (kept)."""

    def sizes(n: int) -> str | None:
        known = n in SRTM_SIZES
        return None if known else f"{n} bytes is not an SRTM tile (1201^2 or 3601^2 int16 samples)"

    raw = _read_bytes(path, sizes)
    n = SRTM_SIZES[len(raw)]
    data = np.frombuffer(raw, ">i2").reshape(n, n)
    extra = {
        "source": Path(path).name,
        "units": "m",
        "void_value": SRTM_VOID,
        "void_count": int(np.count_nonzero(data == SRTM_VOID)),
    }
    return _dataset(
        path, data[..., None], "image", ("y", "x"), name=_stem(path),
        channel_names=("elevation",), extra=extra, nodata=float(SRTM_VOID),
    )  # fmt: skip


def _read_merl(path: str) -> Dataset:
    """MERL .binary: int32 dims (90, 90, 180), then R, G, B planes of float64, scaled.

    Negative (missing) samples become 0; extra["missing_count"] counts the grid cells with at
    least one negative channel.
    """
    table = 12 + 24 * math.prod(MERL_DIMS)

    def sizes(n: int) -> str | None:  # a shorter file is read: its header says more
        return None if n <= table else f"file has {n} bytes, a MERL table has {table}"

    raw = _read_bytes(path, sizes)
    dims = tuple(int(d) for d in np.frombuffer(raw[:12], "<i4")) if len(raw) >= 12 else ()
    if dims != MERL_DIMS:
        raise _error(path, f"MERL header dims {dims} are not {MERL_DIMS}")
    count = math.prod(dims)
    if len(raw) != 12 + 3 * 8 * count:
        raise _error(path, f"file has {len(raw)} bytes, a MERL table has {12 + 24 * count}")
    planes = np.frombuffer(raw, "<f8", 3 * count, offset=12).reshape(3, *dims)
    data = np.moveaxis(planes * MERL_SCALE[:, None, None, None], 0, -1).astype(np.float32)
    missing = data < 0
    data[missing] = 0
    extra = {
        "source": Path(path).name,
        "missing_count": int(np.count_nonzero(missing.any(axis=-1))),
        "brdf": brdf.isotropic_info(*dims),
    }
    return _brdf_dataset(path, data, f"merl:{_stem(path)}", extra)


def _brdf_dataset(path: str, data: NDArray, name: str, extra: dict) -> Dataset:
    axes = [a["name"] for a in extra["brdf"]["axes"]]
    return _dataset(path, data, "brdf", axes, name=name, channel_names=("R", "G", "B"), extra=extra)


def _read_member(path: str, archive: zipfile.ZipFile, name: str) -> bytes:
    """A zip member's bytes, at most :data:`MAX_MODEL_BYTES` inflated (a zip bomb, or a
    directory that understates a member's size, is refused without inflating it all)."""
    with archive.open(name) as member:
        data = member.read(MAX_MODEL_BYTES + 1)
    if len(data) > MAX_MODEL_BYTES:
        raise _error(path, f"{name} inflates to more than {MAX_MODEL_BYTES} bytes")
    return data


def _read_neural_brdf(path: str, material: str | None) -> Dataset:
    """A material of a Neural-BRDF zip (NAME.h5 Keras weights + NAME.json), on the MERL grid."""
    try:
        with zipfile.ZipFile(path) as archive:
            models = {PurePosixPath(n).stem: n for n in archive.namelist() if n.endswith(".h5")}
            if not models:
                raise _error(path, "no NAME.h5 neural BRDF models in the zip")
            name = material or min(models)
            if name not in models:
                known = ", ".join(sorted(models)[:5])
                raise _error(path, f"unknown material {name!r} ({len(models)} available: {known})")
            weights_file = _read_member(path, archive, models[name])
            description = _read_member(path, archive, models[name][:-3] + ".json")
    except (OSError, zipfile.BadZipFile, KeyError) as err:
        raise _error(path, f"cannot read neural BRDF zip ({err})") from err
    weights = _read_keras_weights(f"{path}#{name}", weights_file, description)
    extra = {
        "source": f"{Path(path).name}#{name}",
        "material": name,
        "model": {
            "layers": [6, *(kernel.shape[1] for kernel, _ in weights)],
            "activations": NBRDF_ACTIVATIONS,
            "output": "max(exp(a3 + b3) - 1, 0)",
        },
        "brdf": brdf.isotropic_info(),
    }
    prefix = _stem(path).removesuffix("_nbrdf")
    return _brdf_dataset(path, brdf.tabulate_neural_brdf(weights), f"{prefix}:{name}", extra)


def _read_keras_weights(path: str, h5: bytes, description: bytes) -> list[tuple[NDArray, NDArray]]:
    """[(kernel (in, out), bias (out,)), ...] float32 from a Keras 2 ``save_weights`` file.

    Layout: attrs["layer_names"]; each layer group lists attrs["weight_names"] such as
    "dense_1/kernel:0", stored at LAYER/dense_1/kernel:0. The JSON must describe the
    Dense 6 -> 21 -> 21 -> 3 (relu, relu, linear) network followed by a Lambda (exp(x) - 1).
    """
    try:
        layers = json.loads(description)["config"]["layers"]
        activations = [c["config"]["activation"] for c in layers if c["class_name"] == "Dense"]
        with h5py.File(io.BytesIO(h5), "r") as f:
            weights = []
            for layer in f.attrs["layer_names"]:
                group = f[_text(layer)]
                names = [_text(n) for n in group.attrs["weight_names"]]
                found = {n.rsplit("/", 1)[-1].split(":")[0]: group[n][()] for n in names}
                if found:
                    weights.append((found["kernel"], found["bias"]))
    except (OSError, KeyError, TypeError, ValueError) as err:
        raise _error(path, f"cannot read the network ({err!r})") from err
    shapes = [(k.shape, b.shape) for k, b in weights]
    expected = [((6, 21), (21,)), ((21, 21), (21,)), ((21, 3), (3,))]
    if (
        shapes != expected
        or activations != NBRDF_ACTIVATIONS
        or layers[-1]["class_name"] != "Lambda"
    ):
        raise _error(path, f"not a 6-21-21-3 relu/relu/linear+exp Neural-BRDF network: {shapes}")
    return [(k.astype(np.float32), b.astype(np.float32)) for k, b in weights]


def _read_analytic(spec: str) -> Dataset:
    """``analytic:NAME[:RES]``: an analytic BRDF tabulated with RES samples per axis."""
    _, _, rest = spec.partition(":")
    name, _, res_text = rest.partition(":")
    if name not in ANALYTIC:
        raise _error(spec, f"unknown analytic BRDF {name!r} (available: {', '.join(ANALYTIC)})")
    fn, make_info, default_res, max_res, params = ANALYTIC[name]
    if res_text and not res_text.isdigit():
        raise _error(spec, f"resolution {res_text!r} is not an integer")
    res = int(res_text) if res_text else default_res
    if not 2 <= res <= max_res:
        raise _error(spec, f"resolution {res} is outside 2..{max_res}")
    info = make_info(res)
    extra = {"source": spec, "model": {"name": name, **params}, "brdf": info}
    return _brdf_dataset(spec, brdf.tabulate_brdf(fn, info), f"analytic:{name}", extra)
