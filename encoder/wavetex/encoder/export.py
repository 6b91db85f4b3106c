"""Exports of a container to formats that other tools read.

``wavetex export FILE.wct|URL -o OUT.ome.zarr`` writes OME-Zarr 0.5 (a Zarr v3 group,
read by napari, Neuroglancer, Viv, ome-zarr-py): a multiscale pyramid of the decoded
levels, finest first::

    OUT.ome.zarr/
        zarr.json           attributes["ome"]: version "0.5", multiscales (axes, datasets)
        0/                  level h (the finest), (C, *shape) float32, chunked
        1/                  level h - 1: texels of 2 per axis, scale 2, translation 0.5
        ...                 down to the first level within 32 texels per axis

Values are those of :func:`wavetex.encoder.decoder.decode` at each level (float32, source
units, the nodata value at voids), channels first as OME-Zarr orders axes (channel, then
space). Level ``h - k`` has texels of ``2**k`` finest texels per axis (the box filter of
:mod:`wavetex.encoder.haar`), so its ``scale`` is ``2**k`` and its ``translation`` puts a
texel's centre at the centre of the texels it averages, ``(2**k - 1) / 2`` (times the
voxel spacing where the dataset has one). OME-Zarr holds 2 or 3 space axes: 4D BRDFs and
1D arrays are refused in one line.

``-o OUT.ktx2`` writes a 2D image as KTX 2.0 (Khronos): the levels as mip levels, in an
uncompressed Vulkan format (8-bit sources: ``R8..._SRGB`` for images, ``_UNORM`` for
other data; 16-bit: ``R16..._UNORM``; float: ``R32..._SFLOAT``). A mip level of KTX2 (as
of GL and Vulkan) is ``max(1, floor(size / 2**i))`` texels, a wavetex level
``ceil(size / 2**k)``: they agree for powers of two, and otherwise down to the first level
where an odd size is halved; the file holds the mips while they agree (``levelCount``
says how many) and the command names where it stopped.

Both are written beside the output under a temporary name and renamed into place, so a
failure leaves nothing; an existing output is refused (nothing is overwritten).
"""

from __future__ import annotations

import math
import os
import shutil
import struct
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.container import Manifest, new_file_mode
from wavetex.encoder.decoder import check_memory, iter_bands, memory_limit
from wavetex.encoder.errors import InputError

OME_VERSION = "0.5"
CHUNK_2D = 512  # texels per axis of a chunk: 2D images
CHUNK_3D = 64  # volumes
THUMBNAIL = 32  # the pyramid stops at the first level within this many texels per axis
FORMATS = (".ome.zarr", ".ktx2")


def export_format(path: str | os.PathLike[str]) -> str:
    """The format an output path names: ``ome-zarr`` or ``ktx2`` (else one-line error)."""
    name = Path(path).name.lower()
    if name.endswith(".ome.zarr") or name.endswith(".ome.zarr/"):
        return "ome-zarr"
    if name.endswith(".ktx2"):
        return "ktx2"
    raise InputError(f"{path}: unknown export format; name it OUT.ome.zarr or OUT.ktx2")


def _check_new(out: Path) -> None:
    if out.exists() or out.is_symlink():
        raise InputError(f"{out} exists; remove it or choose another output")
    if not out.parent.is_dir():
        raise InputError(f"{out.parent}: no such folder for the output")


def _levels_down(m: Manifest) -> list[int]:
    """Levels h, h-1, ... down to the first within :data:`THUMBNAIL` texels per axis."""
    out = []
    for level in range(m.levels, -1, -1):
        out.append(level)
        if max(m.level_shape(level)) <= THUMBNAIL:
            break
    return out


def _spacing(m: Manifest) -> list[float]:
    spacing = m.extra.get("spacing")
    if (
        isinstance(spacing, list)
        and len(spacing) == m.dims
        and all(isinstance(v, int | float) and math.isfinite(v) and v > 0 for v in spacing)
    ):
        return [float(v) for v in spacing]
    return [1.0] * m.dims


def ome_multiscales(m: Manifest, levels: list[int]) -> dict[str, Any]:
    """The ``ome`` attributes of the group: axes (channel, then the dataset's space axes
    in array order) and one dataset per level with its scale and translation."""
    names = list(m.axes) if len(set(m.axes)) == m.dims else [f"a{i}" for i in range(m.dims)]
    axes: list[dict[str, Any]] = [{"name": "c", "type": "channel"}]
    axes += [{"name": n, "type": "space"} for n in names]
    spacing = _spacing(m)
    datasets = []
    for i, level in enumerate(levels):
        step = float(1 << (m.levels - level))
        scale = [1.0] + [s * step for s in spacing]
        shift = [0.0] + [s * (step - 1) / 2 for s in spacing]
        transforms: list[dict[str, Any]] = [{"type": "scale", "scale": scale}]
        if step > 1:
            transforms.append({"type": "translation", "translation": shift})
        datasets.append({"path": str(i), "coordinateTransformations": transforms})
    window = m.stats.get("values", {}).get("window") if isinstance(m.stats, dict) else None
    value_range = m.stats.get("values", {}).get("range") if isinstance(m.stats, dict) else None
    channels = []
    for c, label in enumerate(m.channel_names[: m.data_channels]):
        entry: dict[str, Any] = {"label": str(label), "active": True}
        if window and value_range and None not in (*window, *value_range):
            entry["window"] = {
                "min": float(value_range[0]),
                "max": float(value_range[1]),
                "start": float(window[0]),
                "end": float(window[1]),
            }
        if m.data_channels in (3, 4) and c < 3:
            entry["color"] = ("FF0000", "00FF00", "0000FF")[c]
        else:
            entry["color"] = "FFFFFF"
        channels.append(entry)
    return {
        "version": OME_VERSION,
        "multiscales": [{"name": m.name, "axes": axes, "datasets": datasets}],
        "omero": {"channels": channels},
    }


def _temporary(out: Path, directory: bool) -> Path:
    prefix = f".{out.name}."
    if directory:
        return Path(tempfile.mkdtemp(prefix=prefix, suffix=".part", dir=out.parent))
    fd, name = tempfile.mkstemp(prefix=prefix, suffix=".part", dir=out.parent)
    os.close(fd)
    os.chmod(name, new_file_mode())
    return Path(name)


def export_ome_zarr(
    container: Any, out: str | os.PathLike[str], *, max_memory: int | None = None
) -> list[int]:
    """Write ``container`` as OME-Zarr 0.5 at ``out`` (module docstring); the levels
    written, finest first."""
    try:
        import zarr
    except ImportError:
        raise InputError("OME-Zarr export needs zarr: pip install 'wavetex[export]'") from None

    out = Path(out)
    m: Manifest = container.manifest
    if not 2 <= m.dims <= 3:
        raise InputError(
            f"{out}: a {m.dims}D {m.kind} does not fit OME-Zarr (2 or 3 space axes); "
            "use wavetex decode -o OUT.npy"
        )
    _check_new(out)
    limit = memory_limit() if max_memory is None else max_memory
    check_memory(m, m.levels, limit, path=getattr(container, "path", out))
    chunk = CHUNK_2D if m.dims == 2 else CHUNK_3D
    levels = _levels_down(m)
    container.require(m.levels)  # a URL: fetch the tree (every level is decoded)
    attrs = ome_multiscales(m, levels)
    names = [a["name"] for a in attrs["multiscales"][0]["axes"]]
    tmp = _temporary(out, directory=True)
    try:
        group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        for i, level in enumerate(levels):
            shape = m.level_shape(level)
            array = group.create_array(
                str(i),
                shape=(m.data_channels, *shape),
                chunks=(1, *(min(chunk, s) for s in shape)),
                dtype="float32",
                fill_value=float("nan") if m.nodata is not None else 0.0,
                dimension_names=names,
            )
            for first, band in iter_bands(container, level):
                rows = band.shape[0]
                array[:, first : first + rows] = np.moveaxis(band, -1, 0)
        group.attrs["ome"] = attrs
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return levels


# ---- KTX 2.0 ----
KTX2_IDENTIFIER = b"\xabKTX 20\xbb\r\n\x1a\n"
# (dtype kind+size, channels, srgb) -> VkFormat
_VK_UNORM8 = (9, 16, 23, 37)
_VK_SRGB8 = (15, 22, 29, 43)
_VK_UNORM16 = (70, 77, 84, 91)
_VK_SFLOAT32 = (100, 103, 106, 109)
_RGBSDA = (0, 1, 2, 15)  # DFD channel ids of R, G, B, A in the RGBSDA colour model


def ktx2_levels(m: Manifest) -> list[int]:
    """The wavetex levels that are KTX2 mip levels 0, 1, ...: while ``ceil`` and
    ``floor`` halving agree (module docstring)."""
    levels = []
    for i, level in enumerate(range(m.levels, -1, -1)):
        mip = tuple(max(1, s >> i) for s in m.shape)
        if m.level_shape(level) != mip:
            break
        levels.append(level)
    return levels


def _ktx2_format(m: Manifest) -> tuple[int, np.dtype, int, bool]:
    """(VkFormat, stored dtype, bytes per channel, sRGB) for the image's data channels."""
    dtype = np.dtype(m.source_dtype)
    n = m.data_channels
    srgb = m.kind == "image" and dtype == np.uint8 and m.transform.get("type") == "none"
    if dtype in (np.dtype(np.uint8), np.dtype(np.bool_)) and m.nodata is None:
        table = _VK_SRGB8 if srgb else _VK_UNORM8
        return table[n - 1], np.dtype(np.uint8), 1, srgb
    if dtype == np.uint16 and m.nodata is None:
        return _VK_UNORM16[n - 1], np.dtype("<u2"), 2, False
    return _VK_SFLOAT32[n - 1], np.dtype("<f4"), 4, False


def _dfd(channels: int, size: int, floating: bool, srgb: bool) -> bytes:
    """The basic data format descriptor of an uncompressed format (KDFS 1.3, section 5)."""
    samples = b""
    for c in range(channels):
        bits = 8 * size
        ctype = _RGBSDA[c]
        if floating:
            ctype |= 0x80 | 0x40  # float, signed
            lower, upper = 0xBF800000, 0x3F800000  # -1.0f, 1.0f
        else:
            lower, upper = 0, (1 << bits) - 1
        samples += struct.pack("<HBBBBBBII", c * bits, bits - 1, ctype, 0, 0, 0, 0, lower, upper)
    block = 24 + len(samples)
    transfer = 2 if srgb else 1
    head = struct.pack("<IHH", 0, 2, block)
    head += bytes([1, 1, transfer, 0, 0, 0, 0, 0, channels * size, 0, 0, 0, 0, 0, 0, 0])
    body = head + samples
    return struct.pack("<I", 4 + len(body)) + body


def _kv(pairs: dict[str, str]) -> bytes:
    out = b""
    for key in sorted(pairs):
        entry = key.encode() + b"\0" + pairs[key].encode() + b"\0"
        out += struct.pack("<I", len(entry)) + entry + b"\0" * (-len(entry) % 4)
    return out


def _as_stored(values: NDArray[np.float32], dtype: np.dtype) -> NDArray:
    if dtype.kind == "f":
        return values.astype(dtype)
    top = np.iinfo(dtype).max
    return np.clip(np.rint(values), 0, top).astype(dtype)


def export_ktx2(
    container: Any, out: str | os.PathLike[str], *, max_memory: int | None = None
) -> list[int]:
    """Write a 2D image container as KTX2 at ``out`` (module docstring); the wavetex
    levels written as mips 0, 1, ..."""
    out = Path(out)
    m: Manifest = container.manifest
    if m.dims != 2:
        raise InputError(f"{out}: KTX2 export takes 2D images; this is a {m.dims}D {m.kind}")
    _check_new(out)
    limit = memory_limit() if max_memory is None else max_memory
    check_memory(m, m.levels, limit, path=getattr(container, "path", out))
    levels = ktx2_levels(m)
    vk, dtype, size, srgb = _ktx2_format(m)
    n = m.data_channels
    container.require(m.levels)
    height, width = m.shape
    lengths = [math.prod(m.level_shape(lv)) * n * size for lv in levels]
    dfd = _dfd(n, size, dtype.kind == "f", srgb)
    kvd = _kv({"KTXorientation": "rd", "KTXwriter": "wavetex export"})
    header = 12 + 9 * 4 + 4 * 4 + 2 * 8 + 24 * len(levels)  # identifier, header, index, levels
    dfd_offset = header
    kvd_offset = dfd_offset + len(dfd)
    data_start = kvd_offset + len(kvd)
    align = math.lcm(n * size, 4)
    # mip data from the smallest level to the largest (the format's order)
    offsets = [0] * len(levels)
    pos = data_start
    for i in reversed(range(len(levels))):
        pos += -pos % align
        offsets[i] = pos
        pos += lengths[i]
    head = KTX2_IDENTIFIER + struct.pack("<9I", vk, size, width, height, 0, 0, 1, len(levels), 0)
    head += struct.pack("<IIIIQQ", dfd_offset, len(dfd), kvd_offset, len(kvd), 0, 0)
    for i in range(len(levels)):
        head += struct.pack("<QQQ", offsets[i], lengths[i], lengths[i])
    assert len(head) == header
    tmp = _temporary(out, directory=False)
    try:
        with open(tmp, "wb") as f:
            f.write(head + dfd + kvd)
            for i in reversed(range(len(levels))):
                f.write(b"\0" * (offsets[i] - f.tell()))
                for _, band in iter_bands(container, levels[i]):
                    f.write(_as_stored(band, dtype).tobytes())
                assert f.tell() == offsets[i] + lengths[i]
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return levels


def export_main(argv: list[str]) -> int:
    """Export a container (a file or a dataset URL) as OME-Zarr 0.5 or KTX2.

    ``wavetex export FILE.wct|URL -o OUT.ome.zarr|OUT.ktx2 [--max-memory BYTES]``."""
    from wavetex.encoder.cli import (
        MAX_MEMORY_HELP,
        PIN_HELP,
        CommandParser,
        close_container,
        open_container,
        parse_bytes,
        run_command,
    )

    p = CommandParser(prog="wavetex export", description=export_main.__doc__)
    p.add_argument("file", help="a .wct file, or a dataset URL http://HOST/v1/datasets/ID")
    p.add_argument("-o", "--output", required=True, type=Path, help="OUT.ome.zarr or OUT.ktx2")
    p.add_argument("--max-memory", metavar="BYTES", help=MAX_MEMORY_HELP)
    p.add_argument("--manifest-sha256", metavar="HEX", help=PIN_HELP)
    args = p.parse_args(argv)

    def body() -> int:
        fmt = export_format(args.output)
        _check_new(args.output)
        limit = None if args.max_memory is None else parse_bytes(args.max_memory)
        container = open_container(args.file, args.manifest_sha256)
        try:
            write = export_ome_zarr if fmt == "ome-zarr" else export_ktx2
            levels = write(container, args.output, max_memory=limit)
            m = container.manifest
        finally:
            close_container(container)
        sizes = ", ".join("x".join(map(str, m.level_shape(lv))) for lv in levels)
        stop = ""
        if fmt == "ktx2" and levels[-1] > 0:
            stop = f" (mips stop at level {levels[-1]}: the next size is odd, so KTX2's floor "
            stop += "halving and wavetex's ceil halving differ)"
        print(f"{args.output}: levels {levels[0]}..{levels[-1]} ({sizes}){stop}")
        return 0

    return run_command(body)
