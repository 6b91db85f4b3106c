"""Inputs read a region at a time, never whole (issue 14, item 2).

A :class:`ChunkedSource` is an array-like of shape ``(*spatial, C)``, channels last, in the
dtype :mod:`wavetex.encoder.readers` gives the same file (native-endian; float16 ->
float32, bool -> uint8), whose ``source[index]`` (or :meth:`~ChunkedSource.read`) reads
that region from the file and nothing much more: what
:func:`wavetex.encoder.tiled.encode_tiled` takes as its data (each tile reads its slice,
the error measurement reads bands of rows). It pickles as its path and options, so a Dask
worker process reopens the file itself. :func:`open_source` picks the reader::

    Zarr v2/v3 array  folder (zarr.json / .zarray, or *.zarr); s3://... through zarr's
                      fsspec store (needs s3fs; ``storage_options`` passed on)
    TIFF / BigTIFF    tiled or striped, through tifffile's zarr store: only the tiles or
                      strips a region touches are read and decoded
    .npy and raw      numpy memory maps (raw: ``shape`` and ``dtype`` given)
    NIfTI / MGH       nibabel's array proxy (``img.dataobj[slices]``), axes x, y, z as
                      stored, scaling applied as readers.py applies it
    SRTM .hgt tiles   a folder, glob or single file: one DEM in geographic arrangement
                      (:class:`HgtMosaic`), missing tiles -32768 (the SRTM void)

Anything else is refused in one line that says it cannot be read in chunks and what
reading it whole needs (from the header, where it declares its shape). Index forms: a
tuple of slices (step 1) and integers, at most one ``...``; fewer indices than axes take
the rest whole.
"""

from __future__ import annotations

import glob as globbing
import importlib.util
import math
import operator
import os
import re
import threading
import weakref
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder import readers
from wavetex.encoder.container import KINDS
from wavetex.encoder.errors import InputError

TIFF_SUFFIXES = (".tif", ".tiff", ".btf", ".tf8", ".tf2")
ZARR_MARKERS = ("zarr.json", ".zarray")
MAX_CHUNK_BYTES = 1 << 28  # one stored chunk (a TIFF strip or tile) decoded, at most
HGT_NAME = re.compile(r"^([NS])(\d{2})([EW])(\d{3})$", re.IGNORECASE)
# EXIF orientation -> (flip rows, flip columns, then transpose) taking the stored image
# to the displayed one, as readers.reorient does
ORIENTATIONS = {
    1: (False, False, False),
    2: (False, True, False),
    3: (True, True, False),
    4: (True, False, False),
    5: (False, False, True),
    6: (True, False, True),
    7: (True, True, True),
    8: (False, True, True),
}
TIFF_CHANNEL_NAMES = {1: ("Y",), 2: ("Y", "A"), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


@runtime_checkable
class ChunkedSource(Protocol):
    """An input read a region at a time: ``shape`` ``(*spatial, C)``, ``dtype`` (native,
    one of readers.ALLOWED_DTYPES), ``channels`` (C), ``chunks`` (the stored chunk shape a
    read is best aligned to; None: any), and ``read(index)`` / ``[index]`` giving the
    region as an ndarray. What :func:`wavetex.encoder.tiled.encode_tiled` reads from."""

    @property
    def shape(self) -> tuple[int, ...]: ...

    @property
    def dtype(self) -> np.dtype: ...

    @property
    def channels(self) -> int: ...

    @property
    def chunks(self) -> tuple[int, ...] | None: ...

    def read(self, index: Any) -> NDArray: ...

    def __getitem__(self, index: Any, /) -> NDArray: ...


def _error(path: str, problem: str) -> InputError:
    return InputError(" ".join(f"{path}: {problem}".split()))


def _suffix(path: str) -> str:
    name = Path(path).name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else Path(name).suffix


def _stem(path: str) -> str:
    name = Path(path.rstrip("/")).name
    suffix = _suffix(path.rstrip("/"))
    return name[: -len(suffix)] if suffix else name


def _regions(index: Any, shape: tuple[int, ...]) -> tuple[tuple[slice, ...], tuple[int, ...]]:
    """``index`` -> one slice (step 1, within bounds) per axis, and the axes an integer
    index drops."""
    items = index if isinstance(index, tuple) else (index,)
    ellipses = [i for i, item in enumerate(items) if item is Ellipsis]
    if len(ellipses) > 1:
        raise IndexError("an index can only have a single ellipsis ('...')")
    if ellipses:
        at = ellipses[0]
        fill = (slice(None),) * (len(shape) - len(items) + 1)
        items = items[:at] + fill + items[at + 1 :]
    if len(items) > len(shape):
        raise IndexError(f"too many indices ({len(items)}) for shape {shape}")
    items = items + (slice(None),) * (len(shape) - len(items))
    slices: list[slice] = []
    dropped: list[int] = []
    for axis, (item, n) in enumerate(zip(items, shape, strict=True)):
        if isinstance(item, slice):
            start, stop, step = item.indices(n)
            if step != 1:
                raise IndexError("a chunked source reads regions: slice steps must be 1")
            slices.append(slice(start, max(start, stop)))
            continue
        i = operator.index(item)
        if not -n <= i < n:
            raise IndexError(f"index {i} is out of bounds for axis {axis} with size {n}")
        i %= n
        slices.append(slice(i, i + 1))
        dropped.append(axis)
    return tuple(slices), tuple(dropped)


class FileSource:
    """A :class:`ChunkedSource` read from a file, with the fields of
    :class:`readers.Dataset` but its data (kind, name, axes, channel_names, extra,
    nodata): what every reader shares, indexing to regions, pickling as its parameters
    (open handles are per process and thread, closed by :meth:`close` or collection)."""

    path: str
    kind: str
    name: str
    axes: tuple[str, ...]
    channel_names: tuple[str, ...]
    extra: dict[str, Any]
    nodata: float | None = None
    chunks: tuple[int, ...] | None = None
    _shape: tuple[int, ...]
    _dtype: np.dtype

    @property
    def shape(self) -> tuple[int, ...]:
        return self._shape

    @property
    def dtype(self) -> np.dtype:
        return self._dtype

    @property
    def channels(self) -> int:
        return self._shape[-1]

    @property
    def ndim(self) -> int:
        return len(self._shape)

    @property
    def size(self) -> int:
        return math.prod(self._shape)

    @property
    def nbytes(self) -> int:
        return self.size * self._dtype.itemsize

    def read(self, index: Any) -> NDArray:
        """The region ``index`` selects, read from the file (module docstring)."""
        slices, dropped = _regions(index, self._shape)
        extent = tuple(s.stop - s.start for s in slices)
        if math.prod(extent) == 0:
            out = np.empty(extent, self._dtype)
        else:
            out = np.asarray(self._region(slices), dtype=self._dtype)
            if out.shape != extent:  # a reader that returned something else: a bug
                raise AssertionError(f"{self.path}: read {out.shape} for region {extent}")
        return out.reshape(tuple(n for a, n in enumerate(extent) if a not in dropped))

    def __getitem__(self, index: Any, /) -> NDArray:
        return self.read(index)

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> NDArray:
        """The whole array (np.asarray(source)): an explicit whole read, always a copy."""
        if copy is False:
            raise ValueError("a chunked source has no array to view: its reads are copies")
        data = self.read(...)
        return data if dtype is None else data.astype(dtype)

    def _region(self, slices: tuple[slice, ...]) -> NDArray:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.path!r}, shape={self._shape}, dtype={self._dtype})"

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in ("_local", "_opened")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._init_handles()

    def _init_handles(self) -> None:
        self._local = threading.local()
        self._opened: list[Any] = []  # closed by close(), or when the source is collected
        weakref.finalize(self, _close_all, self._opened)

    def close(self) -> None:
        """Close the files this process opened (they reopen on the next read)."""
        self._local = threading.local()
        _close_all(self._opened)

    def __enter__(self) -> FileSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _close_all(handles: list[Any]) -> None:
    while handles:
        handles.pop().close()


def _array_fields(
    source: FileSource, path: str, dims: tuple[int, ...], kind: str | None, channels_last: bool,
    default_kind: str,
) -> None:  # fmt: skip
    """Shape and metadata of an array read as readers.py reads .npy and raw
    (:func:`readers.array_layout`), checked up front as its ``_dataset`` checks them."""
    layout = readers.array_layout(path, dims, kind, channels_last, default_kind)
    shape, spatial = layout.shape, len(layout.shape) - 1
    if not 1 <= shape[-1] <= 4:
        raise _error(path, f"{shape[-1]} channels; 1 to 4 are supported")
    if len(layout.axes) != spatial:
        raise _error(
            path, f"kind {layout.kind!r} needs {len(layout.axes)} spatial axes, got shape {shape}"
        )
    source._shape = shape
    source.kind = layout.kind
    source.axes = layout.axes
    source.channel_names = layout.channel_names
    source.name = _stem(path)
    source.extra = {"source": Path(path.rstrip("/")).name}


class MemmapSource(FileSource):
    """A .npy file or a raw file (``shape`` and ``dtype``, C order) through a memory map:
    a region maps and copies only its own pages."""

    def __init__(
        self,
        path: str,
        *,
        dims: tuple[int, ...],
        stored: np.dtype,
        offset: int,
        fortran: bool,
        kind: str | None,
        channels_last: bool,
        default_kind: str,
    ) -> None:
        self.path = path
        self._dims, self._stored, self._offset, self._fortran = dims, stored, offset, fortran
        _array_fields(self, path, dims, kind, channels_last, default_kind)
        self._dtype = readers.native_dtype(stored, path)
        self._init_handles()

    def _region(self, slices: tuple[slice, ...]) -> NDArray:
        mm = np.memmap(
            self.path, self._stored, "r", self._offset, self._dims, "F" if self._fortran else "C"
        )
        data = mm if len(self._dims) == len(self._shape) else mm[..., None]  # C = 1: a view
        return np.array(data[slices], dtype=self._dtype)


def _open_npy(path: str, kind: str | None, channels_last: bool) -> MemmapSource:
    try:
        mm = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as err:
        raise _error(path, f"cannot read .npy ({err})") from err
    if not isinstance(mm, np.memmap):  # a 0-d array is loaded, not mapped
        raise _error(path, f"empty or 0-d array (shape {np.shape(mm)})")
    fortran = bool(mm.flags.f_contiguous and not mm.flags.c_contiguous)
    source = MemmapSource(
        path, dims=tuple(mm.shape), stored=mm.dtype, offset=int(mm.offset), fortran=fortran,
        kind=kind, channels_last=channels_last, default_kind="array",
    )  # fmt: skip
    del mm
    return source


def _open_raw(
    path: str, kind: str | None, shape: Sequence[int], dtype: str, channels_last: bool
) -> MemmapSource:
    """A headerless file of exactly prod(shape) * itemsize bytes (readers' ``_read_raw``)."""
    stored, dims, expected = readers.raw_layout(path, shape, dtype)
    try:
        size = os.stat(path).st_size
    except OSError as err:
        raise _error(path, f"cannot read file ({err.strerror or err})") from err
    if size != expected:
        raise _error(path, f"file has {size} bytes but shape {dims} of {stored} needs {expected}")
    spatial = len(dims) - channels_last
    return MemmapSource(
        path, dims=dims, stored=stored, offset=0, fortran=False, kind=kind,
        channels_last=channels_last, default_kind="volume" if spatial == 3 else "array",
    )  # fmt: skip


class ZarrSource(FileSource):
    """A Zarr array (v3, or v2), local or at an fsspec URL (``s3://``): a region reads the
    chunks it touches."""

    def __init__(
        self,
        path: str,
        *,
        kind: str | None,
        channels_last: bool,
        storage_options: dict[str, Any] | None,
    ) -> None:
        self.path = path
        self._storage_options = storage_options
        self._init_handles()
        array = self._array()
        _array_fields(self, path, tuple(array.shape), kind, channels_last, "array")
        self._stored = np.dtype(array.dtype)
        self._dtype = readers.native_dtype(self._stored, path)
        chunks = tuple(int(c) for c in array.shards or array.chunks)  # a shard: one object
        self.chunks = chunks if channels_last else (*chunks, 1)
        self.extra["zarr_format"] = int(array.metadata.zarr_format)

    def _array(self) -> Any:
        array = getattr(self._local, "array", None)
        if array is not None:
            return array
        try:
            import zarr
        except ImportError:
            raise _error(self.path, "reading Zarr needs zarr: pip install 'zarr>=3'") from None
        is_url = "://" in self.path
        if is_url and self.path.startswith("s3://") and importlib.util.find_spec("s3fs") is None:
            raise _error(self.path, "reading s3:// needs s3fs: pip install s3fs")
        options = self._storage_options if is_url else None
        try:
            array = zarr.open_array(store=self.path, mode="r", storage_options=options)
        except Exception as err:  # zarr's errors (a group, no metadata) share no base
            raise _error(self.path, self._open_problem(zarr, err, options)) from err
        self._local.array = array
        return array

    def _open_problem(self, zarr: Any, err: Exception, options: Any) -> str:
        """Why the array did not open: a group names its arrays."""
        try:
            group = zarr.open_group(store=self.path, mode="r", storage_options=options)
            names = sorted(group.array_keys())
        except Exception:
            return f"cannot open Zarr array ({type(err).__name__}: {err})"
        listed = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
        return f"a Zarr group, not an array: name one of its arrays ({listed or 'none'})"

    def _region(self, slices: tuple[slice, ...]) -> NDArray:
        array = self._array()
        stored = slices if len(array.shape) == len(slices) else slices[:-1]  # C = 1 added
        data = np.asarray(array[stored])
        return data.reshape(tuple(s.stop - s.start for s in slices))


class TiffSource(FileSource):
    """A tiled or striped TIFF / BigTIFF image (series 0, full resolution) through
    tifffile's zarr store: a region decodes only the tiles or strips it touches. Axes as
    readers.py gives images: (height, width, C) as displayed, row 0 = top: the EXIF
    orientation (tag 274, 2-8) undone as :func:`readers.reorient` undoes it."""

    def __init__(self, path: str, *, max_chunk_bytes: int = MAX_CHUNK_BYTES) -> None:
        self.path = path
        self._init_handles()
        import tifffile

        try:
            with tifffile.TiffFile(path) as tif:
                series = tif.series[0]
                page = tif.pages.first  # the series' first page: its tags and chunking
                axes, dims = series.axes, tuple(int(n) for n in series.shape)
                stored = np.dtype(series.dtype)
                orientation = page.tags.valueof(274, 1)
                chunk = tuple(int(n) for n in page.chunks)
                photometric = int(page.photometric)
        except (tifffile.TiffFileError, OSError, ValueError, IndexError) as err:
            raise _error(path, f"cannot read TIFF ({err})") from err
        kept = "".join(a for a, n in zip(axes, dims, strict=True) if n != 1 or a in "YX")
        if kept not in ("YX", "YXS", "SYX"):
            raise _error(
                path, f"TIFF axes {axes} {dims}: only 2-D images (YX, YXS, SYX) are read in chunks"
            )
        self._orient = ORIENTATIONS.get(int(orientation), (False, False, False))
        if photometric == 3:
            raise _error(path, "palette TIFF: only direct colour is read in chunks")
        self._axes = axes
        sizes = {a: n for a, n in zip(axes, dims, strict=True) if a in "YXS"}
        self._stored_shape = (sizes["Y"], sizes["X"], sizes.get("S", 1))
        turned = self._orient[2]
        self._shape = (sizes["X"], sizes["Y"], sizes.get("S", 1)) if turned else self._stored_shape
        if not 1 <= self._shape[-1] <= 4:
            raise _error(path, f"{self._shape[-1]} channels; 1 to 4 are supported")
        self._dtype = readers.native_dtype(stored, path)
        stored_chunks = tuple(int(n) for n in self._array().chunks)  # what one read decodes
        chunk_bytes = math.prod(stored_chunks) * stored.itemsize
        if chunk_bytes > max_chunk_bytes:
            self.close()
            raise _error(
                path,
                f"one strip or tile of this TIFF ({chunk}) decodes to {chunk_bytes} bytes, "
                f"over {max_chunk_bytes}: it cannot be read in chunks (rewrite it tiled)",
            )
        per_axis = dict(zip(axes, stored_chunks, strict=True))
        rows, cols = per_axis["Y"], per_axis["X"]
        self.chunks = (
            (cols, rows, per_axis.get("S", 1)) if turned else (rows, cols, per_axis.get("S", 1))
        )
        self.kind, self.axes, self.name = "image", ("y", "x"), _stem(path)
        self.channel_names = TIFF_CHANNEL_NAMES[self._shape[-1]]
        self.extra = {"source": Path(path).name, "pixel_format": self._dtype.name}
        if self._dtype.kind == "f":  # readers' _mark_linear
            self.extra["color"] = "linear"
        if orientation != 1:  # undone, as readers.reorient undoes it
            self.extra["orientation"] = int(orientation)
        try:  # a compression tifffile cannot decode says so now, not in a tile
            self.read((slice(0, 1), slice(0, 1)))
        except Exception as err:
            self.close()
            raise _error(path, f"cannot decode TIFF ({type(err).__name__}: {err})") from err

    def _array(self) -> Any:
        array = getattr(self._local, "array", None)
        if array is None:
            import tifffile
            import zarr

            tif = tifffile.TiffFile(self.path)
            store = tif.series[0].aszarr(level=0)
            self._opened += [tif, store]  # closed store first
            array = self._local.array = zarr.open_array(store, mode="r")
        return array

    def _region(self, slices: tuple[slice, ...]) -> NDArray:
        """The displayed region: the stored one under it, flipped and turned."""
        flip_rows, flip_cols, turned = self._orient
        rows, cols, channels = slices
        if turned:
            rows, cols = cols, rows
        height, width, _ = self._stored_shape
        if flip_rows:
            rows = slice(height - rows.stop, height - rows.start)
        if flip_cols:
            cols = slice(width - cols.stop, width - cols.start)
        data = self._stored_region((rows, cols, channels))
        if flip_rows:
            data = data[::-1]
        if flip_cols:
            data = data[:, ::-1]
        return data.transpose(1, 0, 2) if turned else data

    def _stored_region(self, slices: tuple[slice, ...]) -> NDArray:
        where = dict(zip("YXS", slices, strict=True))
        array = self._array()
        # axes other than Y, X, S have one sample (the constructor checked): dropped
        data = np.asarray(array[tuple(where.get(a, slice(None)) for a in self._axes)])
        kept = [a for a in self._axes if a in "YXS"]
        data = data.reshape(tuple(where[a].stop - where[a].start for a in kept))
        if "S" not in kept:
            return data[..., None]
        return np.moveaxis(data, kept.index("S"), -1)


class NiftiSource(FileSource):
    """A NIfTI / MGH volume through nibabel's array proxy: (X, Y, Z, 1), the array as
    stored (no reorientation), scaling applied and then float32 where nibabel scales, as
    readers.py's ``_read_volume`` gives it."""

    def __init__(self, path: str) -> None:
        import nibabel
        from nibabel.filebasedimages import ImageFileError

        self.path = path
        self._init_handles()
        try:
            img: Any = nibabel.load(path)
            dims = tuple(int(n) for n in img.dataobj.shape)
            if len(dims) not in (3, 4) or dims[3:] not in ((), (1,)):
                problem = f"expected a 3D volume (or 4D with one frame), got shape {dims}"
                raise _error(path, problem)
            # the dtype nibabel gives (scaled or not) from one voxel, not the data
            probe = np.asanyarray(img.dataobj[(slice(0, 1),) * len(dims)])
        except InputError:
            raise
        except (ImageFileError, OSError, ValueError, EOFError, zlib.error) as err:
            raise _error(path, f"cannot read volume ({err})") from err
        self._frame = len(dims) == 4
        self._scaled = probe.dtype != img.get_data_dtype()
        self._dtype = (
            np.dtype(np.float32) if self._scaled else readers.native_dtype(probe.dtype, path)
        )
        self._shape = (*dims[:3], 1)
        self.kind, self.axes, self.name = "volume", ("x", "y", "z"), _stem(path)
        self.channel_names = ("value",)
        self.extra = {
            "source": Path(path).name,
            "spacing": [float(z) for z in img.header.get_zooms()[:3]],
            "affine": np.asarray(img.affine, dtype=np.float64).tolist(),
        }
        self._local.img = img

    def _region(self, slices: tuple[slice, ...]) -> NDArray:
        img: Any = getattr(self._local, "img", None)
        if img is None:
            import nibabel

            img = self._local.img = nibabel.load(self.path)
        index = slices[:3] + ((slice(0, 1),) if self._frame else ())
        data = np.asanyarray(img.dataobj[index])  # read() casts a scaled read to float32
        return data.reshape(tuple(s.stop - s.start for s in slices[:3]))[..., None]


class HgtMosaic(FileSource):
    """SRTM ``.hgt`` tiles as one DEM (H, W, 1) int16 metres, north up (row 0 = the north
    edge), west to east, each tile's samples as readers.py reads the tile alone (big-endian
    int16 made native, voids -32768 kept: :attr:`nodata`). A tile named ``N37W118`` has
    its south-west corner at 37 N, 118 W and holds n x n samples (1201: 3 arc-seconds,
    3601: 1) from its north-west corner; its edge rows and columns lie on its neighbours'
    too, so a row of N tiles is N * (n - 1) + 1 samples. The mosaic spans the tiles'
    bounding box; a tile missing from it reads -32768 (the SRTM void).

    A sample on a shared edge comes from the southernmost, then easternmost tile that
    holds it: a tile gives all its samples but its south row and east column where a
    neighbour lies there. (Neighbours' shared edges are meant to be equal; in the
    Viewfinder Panoramas tiles of ../shared/data they differ by 1 m in 3 to 14 % of an
    edge's samples.) ``extra`` has no ``void_count`` (counting needs a whole read)."""

    def __init__(self, path: str, files: Sequence[str]) -> None:
        self.path = path
        self._init_handles()
        if not files:
            raise _error(path, "no .hgt tiles found")
        tiles: dict[tuple[int, int], str] = {}
        sizes: set[int] = set()
        for file in sorted(files):
            match = HGT_NAME.match(_stem(file))
            if match is None:
                raise _error(
                    file, "not an SRTM tile name (like N37W118.hgt: the south-west corner)"
                )
            ns, lat, ew, lon = match.groups()
            north, east = ns.upper() == "N", ew.upper() == "E"
            corner = (int(lat) if north else -int(lat), int(lon) if east else -int(lon))
            if corner in tiles:
                raise _error(file, f"the same tile as {tiles[corner]}")
            try:
                size = os.stat(file).st_size
            except OSError as err:
                raise _error(file, f"cannot read file ({err.strerror or err})") from err
            if size not in readers.SRTM_SIZES:
                raise _error(
                    file, f"{size} bytes is not an SRTM tile (1201^2 or 3601^2 int16 samples)"
                )
            sizes.add(readers.SRTM_SIZES[size])
            tiles[corner] = file
        if len(sizes) > 1:
            raise _error(
                path,
                f"tiles of different resolutions ({sorted(sizes)} samples) cannot be mosaicked",
            )
        n = self._n = sizes.pop()
        step = n - 1
        lats = [c[0] for c in tiles]
        lons = [c[1] for c in tiles]
        self._north, self._west = max(lats) + 1, min(lons)
        self._grid = (max(lats) - min(lats) + 1, max(lons) - min(lons) + 1)  # tile rows, cols
        # by (tile row from the north, tile column from the west)
        self._tiles = {(self._north - 1 - la, lo - self._west): f for (la, lo), f in tiles.items()}
        self._shape = (self._grid[0] * step + 1, self._grid[1] * step + 1, 1)
        self._dtype = np.dtype(np.int16)
        self.chunks = (n, n, 1)
        self.nodata = float(readers.SRTM_VOID)
        self.kind, self.axes, self.channel_names = "image", ("y", "x"), ("elevation",)
        folder = path if os.path.isdir(path) else os.path.dirname(path)
        single = len(files) == 1 and not os.path.isdir(path)
        self.name = _stem(files[0]) if single else Path(os.path.abspath(folder)).name
        self.extra = {
            "source": Path(files[0]).name if single else Path(path.rstrip("/")).name,
            "units": "m",
            "void_value": readers.SRTM_VOID,
            "tiles": len(tiles),
            "missing_tiles": math.prod(self._grid) - len(tiles),
            "bounds": {
                "south": min(lats), "north": self._north,
                "west": self._west, "east": max(lons) + 1,
            },
            "samples_per_degree": step,
        }  # fmt: skip

    def tile_offset(self, file: str) -> tuple[int, int]:
        """Row and column of ``file``'s north-west sample in the mosaic."""
        step = self._n - 1
        for (row, col), f in self._tiles.items():
            if f == file:
                return row * step, col * step
        raise KeyError(file)

    def _region(self, slices: tuple[slice, ...]) -> NDArray:
        ys, xs, _ = slices
        n, step = self._n, self._n - 1
        out = np.full((ys.stop - ys.start, xs.stop - xs.start, 1), readers.SRTM_VOID, np.int16)

        def span(s: slice, count: int) -> range:  # tiles whose n samples meet [start, stop)
            return range(max(0, (s.start - n) // step + 1), min(count, (s.stop - 1) // step + 1))

        for row in span(ys, self._grid[0]):
            for col in span(xs, self._grid[1]):
                file = self._tiles.get((row, col))
                if file is None:
                    continue
                y0, x0 = row * step, col * step
                a, b = max(ys.start, y0), min(ys.stop, y0 + n)
                c, d = max(xs.start, x0), min(xs.stop, x0 + n)
                tile = np.memmap(file, ">i2", "r", 0, (n, n))
                out[a - ys.start : b - ys.start, c - xs.start : d - xs.start, 0] = tile[
                    a - y0 : b - y0, c - x0 : d - x0
                ]
                del tile
        return out


def _hgt_files(text: str) -> list[str] | None:
    """The .hgt files ``text`` names (a folder holding them, a glob, one file), or None."""
    if os.path.isdir(text):
        files = sorted(
            os.path.join(text, f) for f in os.listdir(text) if f.lower().endswith(".hgt")
        )
        return files or None
    if globbing.has_magic(text):
        return sorted(f for f in globbing.glob(text) if f.lower().endswith(".hgt")) or []
    if _suffix(text) == ".hgt":
        return [text]
    return None


def _is_zarr(text: str) -> bool:
    if "://" in text:
        return True
    if os.path.isdir(text):
        return any(os.path.exists(os.path.join(text, m)) for m in ZARR_MARKERS)
    return _suffix(text) == ".zarr"


def open_source(
    path_or_url: str | os.PathLike,
    *,
    kind: str | None = None,
    shape: Sequence[int] | None = None,
    dtype: str | None = None,
    channels_last: bool = False,
    storage_options: dict[str, Any] | None = None,
    max_chunk_bytes: int = MAX_CHUNK_BYTES,
    nodata: float | None = None,
) -> FileSource:
    """Open ``path_or_url`` as a :class:`ChunkedSource` (module docstring), reading its
    header only; ``kind``, ``shape``, ``dtype``, ``channels_last`` as
    :func:`wavetex.encoder.readers.read_dataset` takes them; ``storage_options`` for an
    fsspec URL (s3://: key, secret, endpoint_url, ...); ``max_chunk_bytes``: the most one
    stored TIFF strip or tile may decode to; ``nodata`` (finite) replaces the input's own
    (SRTM: -32768), as read_dataset's does. An input that cannot be read in chunks raises
    :class:`InputError` saying so and what reading it whole needs."""
    text = os.fspath(path_or_url)
    if kind is not None and kind not in KINDS:
        raise _error(text, f"unknown kind {kind!r} (expected one of {', '.join(KINDS)})")
    if (shape is None) != (dtype is None):
        raise _error(text, "raw input needs both shape and dtype")
    if nodata is not None and not math.isfinite(nodata):
        raise _error(text, f"nodata {nodata} is not a finite number (NaN/Inf are nodata anyway)")
    suffix = _suffix(text)
    array_like = shape is not None or suffix in readers.RAW_SUFFIXES or suffix == ".npy"
    if channels_last and not (array_like or _is_zarr(text)):
        raise _error(text, "channels_last only applies to .npy, raw and Zarr inputs")
    source: FileSource
    if shape is not None or suffix in readers.RAW_SUFFIXES:
        if shape is None or dtype is None:
            raise _error(text, "raw files need shape and dtype")
        source = _open_raw(text, kind, shape, dtype, channels_last)
    elif suffix == ".npy":
        source = _open_npy(text, kind, channels_last)
    elif _is_zarr(text):
        source = ZarrSource(
            text, kind=kind, channels_last=channels_last, storage_options=storage_options
        )
    elif (files := _hgt_files(text)) is not None:
        source = HgtMosaic(text, files)
    elif suffix in TIFF_SUFFIXES:
        source = TiffSource(text, max_chunk_bytes=max_chunk_bytes)
    elif suffix in readers.VOLUME_SUFFIXES:
        source = NiftiSource(text)
    else:
        raise _unchunked(text, kind)
    if kind not in (None, source.kind):
        raise _error(text, f"this input holds kind {source.kind!r}, not {kind!r}")
    if nodata is not None:
        source.nodata = float(nodata)
    return source


def _unchunked(text: str, kind: str | None) -> InputError:
    """The one-line refusal of an input with no chunked reader: what a whole read needs."""
    from wavetex.encoder.cli import ENCODE_BYTES_PER_SAMPLE
    from wavetex.encoder.decoder import format_bytes

    what = _suffix(text) or "(no extension)"
    if os.path.isdir(text):
        return _error(text, "a folder that is neither a Zarr array nor SRTM .hgt tiles")
    if not os.path.exists(text):
        return _error(text, "no such file")
    samples = readers.declared_samples(text, kind=kind)
    if samples is None:
        need = "its size is known only once it is read whole"
    else:
        need = (
            f"it declares {samples} samples: reading and encoding it whole needs at least "
            f"{format_bytes(samples * ENCODE_BYTES_PER_SAMPLE)} of memory"
        )
    return _error(text, f"{what} input cannot be read in chunks; {need}")


__all__ = [
    "ChunkedSource",
    "FileSource",
    "HgtMosaic",
    "MemmapSource",
    "NiftiSource",
    "TiffSource",
    "ZarrSource",
    "open_source",
]
