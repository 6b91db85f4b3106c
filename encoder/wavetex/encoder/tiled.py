"""The tiled encoder: the tree as subtrees of tiles, encoded apart on Dask, then merged.

A tile of ``2**k`` texels per axis (its first texel a multiple of ``2**k``) owns the whole
subtree of one node of level ``r = h - k``: its Haar pyramid, computed from the tile alone
with the format's per-level edge replication, equals the whole array's there, bit for bit
(:func:`~wavetex.encoder.selection.build_pyramid` with ``levels=k``: a tile cut short by
the data's edge keeps halving to one texel). The tile grid is the shape of level ``r``::

    level 0 .. r-1      the top: the pyramid of the tiles' root averages (level r)
    level r .. h-1      the tiles' subtrees, one root node per tile

Order of the node rows (docs/format.md: roots row-major at the base level b, each level's
groups in the order of their parents). Each tile's nodes of a level are one contiguous
run when ``b <= r``: the level's order is the order of the tiles' roots at level r (the
cut of the top, walked down from the base, so row-major of the base level's nodes, then
Z-order below them), and a level is the tiles' runs concatenated in that order. When
``b > r`` the roots at level b (row-major across the whole level) interleave the tiles:
a tile then holds ``2**(b - r)`` roots per axis, reports each level's nodes per local root,
and the merge gathers those runs in the global row-major order of the roots.

Selection stays global. Pass 1 (survey): each tile computes its pyramid, node norms, keys
and the sparse histograms of its keys per chroma cut (:func:`~wavetex.encoder.selection.
level_histogram`), plus the exact stored counts and dropped energy at a fixed threshold;
the top keys follow from the tiles' root norms and root keys (a stored node keeps all its
ancestors: a parent's key is the largest of its children's). The reduced histograms give
the same plan as the whole-array encode (:class:`_MergedSelector`). Each tile's transform is
kept where it was made (:class:`_Kept`: its details and keys, in the worker's memory up to
``keep_bytes`` in all, the rest spilled to ``.npy`` files), so pass 2 (pack) only cuts the
kept subtrees under stored nodes at the chosen threshold, and each attempt of a PSNR
search re-selects from the reduced histograms and cuts again: every tile is transformed
once. The transform and the measurement read the tile's own slice only.

Equal to :func:`wavetex.encoder.encoding.encode` (held by tests/encoder/test_tiled.py):
every blob byte for byte and the manifest but its ``stats`` for a threshold (and for
lossless); the stats to float64 rounding (sums over tiles in another order); targets
choose the same plan unless a sum so rounded sits exactly on a decision edge.

The error is measured tile by tile (:class:`_TileDecoder`: the tile's region decoded from
the merged container with the float32 operations of
:func:`~wavetex.encoder.decoder.iter_bands`, so every sample's error is the same; only
the sums run in another order).

Values before the transform (float data, or a nodata value given): a scan of the tiles
gives what the whole array's preparation sees (NaN/Inf replaced by ``nonfinite`` when
given, the voids, the valid range) and, for asinh, its scale: the median of the valid
magnitudes, from the tiles' bins of them (:func:`~wavetex.encoder.transform.
scale_from_bins`: the same number). Voids are filled by the whole array's pull-push
(:mod:`wavetex.encoder.nodata`): a tile's pull up to its root is its part of the whole's
(blocks of the edge-padded levels; a tile's first texel is a multiple of its size), so
the tiles send their root sums and counts, the client pulls those to the top and pushes
back down to the tiles' roots, and each tile pushes its root's filled value down through
its own pull: the same filled values, so the same container, validity mask and all.

Memory: bounded by the tile and the workers, not by the input or the container
(:func:`tiled_memory_need`, an upper estimate; ``memory_limit`` refuses up front). The
container is written as it is produced, into blob files in a folder beside the output
(:class:`_BlobFiles`): per attempt, each tile's cut is surveyed (nodes per local root,
stored groups, the largest magnitude per level and slot: :class:`_TileCut`), the client
lays the tree out from those (:func:`~wavetex.encoder.tree.plan_layout`) and reduces the
quantization scales from the peaks, then each tile cuts again, quantizes its runs with
the level's scales and writes them at their rows (the workers write where they see the
folder, else the client writes a tile at a time); the stored flags go to a file of a
byte per inner node, from which the child words are made a chunk at a time. The error is
measured from those files, per tile, in the workers. The chosen attempt's files become
the container (:func:`~wavetex.encoder.container.write_container_files`: hashes and page
digests read back a chunk at a time, the bytes copied file to file, temporary file,
fsync, rename); on any failure nothing is left, neither the output nor a temporary file.
The client holds per tile its survey's facts (the keys' histograms are summed as the
surveys arrive, in tile order: :class:`_HistogramSum`), the top of the tree (the pyramid
of the tiles' roots) and the base (auto bases over :data:`BASE_BYTES` are not tried).
What bounds the peak, all processes summed: the client and cluster themselves, each
worker's tile in work (about 40 bytes per value: its data, float32 pyramid, norms and
keys; later its cut, or its decoded region and errors), the kept transforms
(``keep_bytes``), the base; measured: 16384² RGB u8 on 2 threads 0.92 GiB (was 6.0 GB with
the tree and the container held whole).

Speed: numpy's OpenBLAS runs on one thread during an encode on in-process workers
(:func:`~wavetex.encoder.encoding.one_blas_thread`): the color transforms are
``(n, 3) @ (3, 3)`` products, and
OpenBLAS's own spinning threads on the same two cores made them 15 times slower and the
second worker thread nearly useless (1 -> 2 threads was 1.08x).

Disk: the kept transforms beyond ``keep_bytes`` are spilled while the spill's folder
keeps :data:`DISK_RESERVE` free; the tiles beyond are not kept and are transformed again
by each cut (twice per attempt: slower, never a full disk). The output needs about
twice the container's size beside it while it is written (the blob files, the file).
"""

from __future__ import annotations

import contextlib
import math
import mmap
import operator
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder import quantization
from wavetex.encoder.color import OPPONENT_WEIGHTS, to_opponent
from wavetex.encoder.container import (
    _GL_FORMATS,
    QUANT_DTYPE,
    CoeffTexture,
    Container,
    Kind,
    Manifest,
    Quant,
    base_texture_size,
    from_base_texture,
    node_blob_spec,
    to_base_texture,
    write_container_files,
)
from wavetex.encoder.decoder import format_bytes, to_output
from wavetex.encoder.encoding import (
    CHROMA_CUTS,
    DEFAULT_PSNR,
    Encoded,
    EncodeOptions,
    Progress,
    _base_bytes,
    _candidate_bases,
    _choose,
    _Meta,
    _Plan,
    _Planner,
    _Resolved,
    _size_stats,
    _spec,
    check_reached,
    default_class,
    encode,
    next_attempt,
    one_blas_thread,
    resolve_color,
    resolve_quant,
    selection_record,
    texture_plan,
    transform_kind,
)
from wavetex.encoder.errors import InputError, MemoryLimitError, WavetexError
from wavetex.encoder.haar import (
    MAX_CHANNELS,
    check_range,
    check_shape,
    inverse_level,
    level_count,
)
from wavetex.encoder.metrics import (
    REL_SAMPLES,
    WINDOW_PERCENTILES,
    WINDOW_SAMPLES,
    ErrorSums,
    error_stats,
    error_sums,
    metric_name,
    peak_from_range,
)
from wavetex.encoder.nodata import pull, pull_sums, push, valid_mask
from wavetex.encoder.packing import Cut, cut_levels
from wavetex.encoder.selection import (
    Norms,
    Pyramid,
    Selector,
    _block_reduce,
    _sum_squares,
    build_pyramid,
    mask_groups,
    measure_norms,
)
from wavetex.encoder.transform import (
    IDENTITY,
    MagnitudeBins,
    forward,
    magnitude_bins,
    scale_from_bins,
)
from wavetex.encoder.tree import WORD_BITS, WORD_SHIFT, children_words, plan_layout, word_range

CONNECT_TIMEOUT = "10s"  # to reach a named scheduler
KEEP_BYTES = 1 << 28  # the tiles' transforms kept in memory, the rest spilled
DISK_RESERVE = 8 << 30  # disk left free by the spill (for the output and everyone else)
TILE_ELEMENTS = 1 << 22  # default tile: the largest 2**k per axis within this many values
Histogram = tuple[NDArray, NDArray, NDArray]  # (bins, counts, energies) of one level


class ArraySource(Protocol):
    """What a tile reads from: ``shape``, ``dtype`` and ``[slices]`` giving an array."""

    @property
    def shape(self) -> tuple[int, ...]: ...

    @property
    def dtype(self) -> Any: ...

    def __getitem__(self, index: Any, /) -> Any: ...


@dataclass(frozen=True, kw_only=True)
class _MemmapReader:
    """A C-ordered memory map by name, reopened where the tile runs (a process or another
    machine with the same file): pickling it does not copy the data."""

    filename: str
    dtype: str
    shape: tuple[int, ...]
    offset: int

    def read(self, index: tuple[slice, ...]) -> NDArray:
        mm = np.memmap(self.filename, self.dtype, "r", self.offset, self.shape)
        return np.array(mm[index])


@dataclass(frozen=True)
class _ArrayReader:
    """Any array-like with sliced reads (numpy, zarr, h5py, dask): the tile's slice only."""

    array: Any

    def read(self, index: tuple[slice, ...]) -> NDArray:
        return np.asarray(self.array[index])


def _reader(data: Any) -> _MemmapReader | _ArrayReader:
    if (
        isinstance(data, np.memmap)
        and isinstance(data.base, mmap.mmap)
        and data.flags.c_contiguous
        and data.filename
    ):
        return _MemmapReader(
            filename=os.fspath(data.filename),
            dtype=data.dtype.str,
            shape=tuple(data.shape),
            offset=int(data.offset),
        )
    return _ArrayReader(data)


@dataclass(frozen=True, kw_only=True)
class _Tile:
    """One tile: its place in the tile grid (level r), its slice of the data."""

    index: int  # row-major in the grid
    coords: tuple[int, ...]
    slices: tuple[slice, ...]

    @property
    def extent(self) -> tuple[int, ...]:
        return tuple(s.stop - s.start for s in self.slices)


@dataclass(frozen=True, kw_only=True)
class _Job:
    """What every tile needs to know, the same for all."""

    dims: int
    k: int  # tile levels: 2**k texels per axis
    r: int  # the level of the tiles' roots, h - k
    color: str
    weights: tuple[float, ...]
    short: tuple[int, ...]
    cuts: tuple[int, ...]
    threshold: float | None  # exact counts at this threshold (threshold/lossless modes)
    keep_averages: int = 0  # local levels 1 .. this of averages kept (a base below r)
    transform: dict[str, Any] = field(default_factory=lambda: dict(IDENTITY))
    scan: bool = False  # voids possible: NaN/Inf in float data, or a nodata value
    nodata: float | None = None
    nonfinite: float | None = None
    replace: bool = False  # NaN/Inf replaced by nonfinite somewhere: values as float32
    count_nonfinite: bool = False  # the scan counts NaN/Inf before their replacement
    mask: bool = False  # voids somewhere: the validity mask is the last channel


def _tile_values(reader: Any, tile: _Tile, job: _Job) -> tuple[NDArray, NDArray[np.bool_] | None]:
    """The tile's source values as :func:`~wavetex.encoder.encoding.encode` prepares the
    whole (bool as uint8; NaN/Inf replaced by ``job.nonfinite``, the values then float32,
    when any was replaced anywhere) and the samples that count (None: all of them)."""
    data = reader.read(tile.slices)
    if data.dtype == np.bool_:
        data = data.astype(np.uint8)
    if job.replace:
        bad = ~np.isfinite(data)
        data = data.astype(np.float32)
        data[bad] = np.float32(job.nonfinite)
    if not job.scan:
        return data, None
    valid = valid_mask(data, job.nodata)
    return data, None if valid.all() else valid


def _tile_unfilled(values: NDArray, valid: NDArray[np.bool_] | None, job: _Job) -> NDArray:
    """The coded values of a tile before the fill: the value, then the color transform,
    voids as 0 (the order of ``encoding._coded``)."""
    v = values if valid is None else np.where(valid[..., None], values, 0)
    coded = forward(v, job.transform)
    return to_opponent(coded) if job.color == "opponent" else coded


def _pull_tile(reader: Any, tile: _Tile, job: _Job) -> tuple[int, NDArray, float]:
    """A tile's pull up to its root (:func:`~wavetex.encoder.nodata.pull`): ``(index,
    sums (C,), count)``."""
    values, valid = _tile_values(reader, tile, job)
    if valid is None:
        valid = np.ones(values.shape[:-1], bool)
    sums, counts = pull(_tile_unfilled(values, valid, job), valid, job.k)
    return tile.index, sums[-1].reshape(-1), float(counts[-1].reshape(-1)[0])


def _tile_pyramid(
    reader: Any, tile: _Tile, job: _Job, root_fill: NDArray | None = None
) -> tuple[NDArray, NDArray[np.bool_] | None, Pyramid, Norms, list[NDArray[np.bool_]] | None]:
    """A tile's values, valid samples, pyramid, node norms and forced groups (the mask's,
    with nodata). ``root_fill`` ``(C,)``: the filled value of the tile's root from the pull
    of the tiles' roots (needed where the tile has voids)."""
    values, valid = _tile_values(reader, tile, job)
    if job.transform["type"] == "none" and not job.mask:

        def convert(band: NDArray) -> NDArray[np.float32]:
            band = band.astype(np.float32)
            return to_opponent(band) if job.color == "opponent" else band

        pyr = build_pyramid(values, convert, levels=job.k)
        return values, valid, pyr, measure_norms(pyr, job.weights, job.short), None
    coded = _tile_unfilled(values, valid, job)
    if job.mask:
        if valid is not None:
            assert root_fill is not None
            top = np.asarray(root_fill, np.float64).reshape((1,) * job.dims + (-1,))
            filled = push(*pull(coded, valid, job.k), top)
            coded = np.array(coded)
            coded[~valid] = filled[~valid].astype(np.float32)
        mask = np.ones(values.shape[:-1], np.float32) if valid is None else valid
        coded = np.concatenate([coded, mask[..., None].astype(np.float32)], axis=-1)
    pyr = build_pyramid(coded, lambda b: b.astype(np.float32), levels=job.k)
    forced = mask_groups(pyr, pyr.channels - 1) if job.mask else None
    return values, valid, pyr, measure_norms(pyr, job.weights, job.short), forced


@dataclass(frozen=True, kw_only=True)
class _Scan:
    """A tile's values before the transform: voids, NaN/Inf replaced, the valid range, the
    magnitudes' bins (the asinh scale)."""

    index: int
    voids: int
    nonfinite: int
    lo: float
    hi: float
    bins: MagnitudeBins | None


def _scan_tile(reader: Any, tile: _Tile, job: _Job, magnitudes: bool) -> _Scan:
    values, valid = _tile_values(reader, tile, job)
    raw_bad = 0
    if job.count_nonfinite:
        raw = reader.read(tile.slices)
        raw_bad = int(np.count_nonzero(~np.isfinite(raw)))
    voids = 0 if valid is None else int(valid.size - np.count_nonzero(valid))
    kept = values if valid is None else values[valid]
    lo, hi = (float(np.min(kept)), float(np.max(kept))) if kept.size else (math.inf, -math.inf)
    return _Scan(
        index=tile.index,
        voids=voids,
        nonfinite=raw_bad,
        lo=lo,
        hi=hi,
        bins=magnitude_bins(values, valid) if magnitudes else None,
    )


@dataclass(frozen=True, kw_only=True)
class _CutSurvey:
    """A tile's part of one chroma cut's selector: its root key, per local level its
    histogram and lost chroma, and the exact counts at the job's threshold."""

    root_key: float
    histograms: list[Histogram]
    lost: list[float]
    lost_weight: float
    exact_groups: list[int] = field(default_factory=list)
    exact_dropped: list[float] = field(default_factory=list)


@dataclass(frozen=True, kw_only=True)
class _Survey:
    index: int
    lo: float
    hi: float
    finite: bool
    window: NDArray
    root_mask: bool  # the root node has a nonzero detail of the validity mask
    average: NDArray[np.float32]  # (C,) the root average (level r)
    norm_full: float
    norm_short: float
    cuts: dict[int, _CutSurvey]


def _exact(sel: Selector, levels: range, threshold: float) -> tuple[list[int], list[float]]:
    """Stored groups and dropped energy per parent level at ``threshold`` (not a bin edge)."""
    groups, dropped = [], []
    z = 1 << sel.dims
    for lv in levels:
        stored = sel._stored_mask(lv, threshold)
        groups.append(int(stored.sum()))
        dropped.append(z * _sum_squares(sel.weight[lv][~stored]))
    return groups, dropped


@dataclass(frozen=True, kw_only=True)
class _Kept:
    """A tile's transform, kept from pass 1 for pass 2 and every attempt of a target
    search (so each tile is transformed once): the details of its levels, per chroma cut
    the keys of its parent levels, and its averages of local levels ``1 ..
    job.keep_averages`` (a base below the tiles' roots, to 1/16 of its texels). In the
    worker's memory, or spilled to ``.npy`` files (``details``/``keys`` then hold their
    paths, read back by each cut), or not kept (``details`` None: beyond the memory and
    the disk budget, the tile is transformed again by each cut)."""

    shape: tuple[int, ...]  # the tile's extent
    channels: int
    levels: int
    details: list[Any] | None  # (*S[L], K) float32 per local level, or a .npy path
    keys: dict[int, list[Any]]  # per cut, (*S[L]) float32 per local level, or a path
    averages: list[NDArray[np.float32]]
    root_fill: NDArray | None  # what the tile's pyramid was made with (nodata)

    def pyramid(
        self, chroma_cut: int, reader: Any, tile: _Tile, job: _Job
    ) -> tuple[Pyramid, list[NDArray[np.float32]]]:
        """The tile's pyramid (details only) and the keys of ``chroma_cut``."""
        if self.details is None:  # not kept: the tile's transform again
            _, _, pyr, norms, forced = _tile_pyramid(reader, tile, job, self.root_fill)
            sel = Selector(norms, job.dims, chroma_cut, forced=forced, cumulate=False)
            pyr.averages.clear()
            return pyr, sel.key

        def load(a: Any) -> NDArray:
            return np.load(a) if isinstance(a, str) else a  # a tile's: freed after its cut

        pyr = Pyramid(
            shape=self.shape,
            channels=self.channels,
            levels=self.levels,
            averages=[],
            details=[load(d) for d in self.details],
            convert=lambda a: a,
        )
        return pyr, [load(k) for k in self.keys[chroma_cut]]


def _spill(arrays: Sequence[NDArray], folder: str, stem: str) -> list[str]:
    paths = []
    for i, a in enumerate(arrays):
        path = os.path.join(folder, f"{stem}-{i}.npy")
        np.save(path, a)
        paths.append(path)
    return paths


def _kept_bytes(extent: tuple[int, ...], channels: int, cuts: int) -> int:
    """About what :class:`_Kept` holds for a tile of ``extent``: its details (one float32
    per sample and channel, summed over the levels) and the keys of each cut."""
    n = math.prod(extent)
    return 4 * n * channels + 4 * cuts * n // ((1 << len(extent)) - 1) ** 2


def _survey_tile(
    reader: Any,
    tile: _Tile,
    job: _Job,
    picks: NDArray[np.int64] | None,
    spill: str | None,
    root_fill: NDArray | None,
) -> tuple[_Survey, _Kept]:
    """Pass 1 for one tile (module docstring) and what pass 2 keeps of it; ``picks``
    ``(m, n)``: the local positions of the samples the value window is taken from (None:
    all of them); ``spill``: a folder to write the kept arrays to (None: kept in memory;
    "": not kept)."""
    data, valid, pyr, norms, forced = _tile_pyramid(reader, tile, job, root_fill)
    if data.dtype.kind == "f":
        lo, hi = float(np.min(data)), float(np.max(data))
        finite = math.isfinite(lo) and math.isfinite(hi)
    else:
        lo, hi, finite = float(np.min(data)), float(np.max(data)), True
    channels = data.shape[-1]
    if picks is None:
        window = data.reshape(-1, channels)
        if valid is not None:
            window = window[valid.reshape(-1)]
    else:
        window = data[tuple(picks.T)]
        if valid is not None:
            window = window[valid[tuple(picks.T)]]
    root_mask = False
    if job.mask:
        d = (1 << job.dims) - 1
        root_mask = bool(np.any(pyr.details[0][..., channels * d : (channels + 1) * d] != 0))
    cuts = {}
    keys: dict[int, list[Any]] = {}
    for cut in job.cuts:
        sel = Selector(norms, job.dims, cut, forced=forced, cumulate=False)
        exact_groups: list[int] = []
        exact_dropped: list[float] = []
        if job.threshold is not None:
            exact_groups, exact_dropped = _exact(sel, range(job.k - 1), job.threshold)
        cuts[cut] = _CutSurvey(
            root_key=float(sel.key[0].reshape(-1)[0]),
            histograms=sel.histograms,
            lost=sel.lost,
            lost_weight=sel.lost_weight,
            exact_groups=exact_groups,
            exact_dropped=exact_dropped,
        )
        keys[cut] = sel.key
    survey = _Survey(
        index=tile.index,
        lo=lo,
        hi=hi,
        finite=finite,
        window=np.array(window).reshape(-1),
        root_mask=root_mask,
        average=pyr.average(0).reshape(-1).copy(),
        norm_full=float(norms.full[0].reshape(-1)[0]),
        norm_short=float(norms.short[0].reshape(-1)[0]),
        cuts=cuts,
    )
    details: list[Any] | None = pyr.details
    if spill == "":  # over the memory and the disk budget: transformed again when cut
        details, keys = None, {}
    elif spill is not None:
        details = _spill(pyr.details, spill, f"t{tile.index}-d")
        keys = {c: _spill(kc, spill, f"t{tile.index}-k{c}") for c, kc in keys.items()}
    kept = _Kept(
        shape=pyr.shape,
        channels=pyr.channels,
        levels=pyr.levels,
        details=details,
        keys=keys,
        averages=[pyr.average(lv).copy() for lv in range(1, job.keep_averages + 1)],
        root_fill=root_fill,
    )
    return survey, kept


# The peak of a tiled encode, all processes summed (measured with wavetex.bench.scale's
# harness on this 2-core host, rounded up): the client with a local cluster and no data;
# each worker process beyond the client's; per tile in work, per value (its data, float32
# pyramid, norms and keys; later its cut, quantized, or its decoded region and errors);
# per tile of the grid, what the client keeps of its survey (root facts, the value window)
CLIENT_BYTES = 400 << 20
PROCESS_BYTES = 160 << 20
TILE_BYTES_PER_VALUE = 40
SURVEY_BYTES_PER_TILE = 64 << 10
BASE_BYTES = 1 << 26  # the deepest base the client holds (auto bases beyond are not tried)
STREAM_BYTES = 64 << 20  # the client's buffers writing children and the final file


def tiled_memory_need(
    shape: tuple[int, ...],
    channels: int,
    dtype: Any = np.uint8,
    *,
    tile: int | None = None,
    workers: int | None = None,
    processes: bool = False,
    scheduler: str | None = None,
    keep_bytes: int | None = None,
) -> int:
    """The peak bytes of :func:`encode_tiled` on data ``(*shape, channels)`` of ``dtype``,
    all processes summed (a named ``scheduler``'s workers are not counted; on a local
    cluster ``workers`` threads, or processes), an upper estimate: it grows with the tile
    and the workers, with the tile count only by a survey's facts, and not with the
    container, which is written as it is produced (module docstring, "Memory")."""
    dims = len(shape)
    k = (tile or default_tile(dims, channels)).bit_length() - 1
    h = level_count(shape)
    k = min(k, h)
    tiles = math.prod(-(-s // (1 << k)) for s in shape)
    values = math.prod(min(1 << k, s) for s in shape) * (channels + 1)  # a mask, maybe
    width = max(np.dtype(dtype).itemsize, 4) / 4
    local = 0 if scheduler is not None else workers or os.cpu_count() or 1
    need = CLIENT_BYTES + STREAM_BYTES + tiles * SURVEY_BYTES_PER_TILE
    need += 3 * min(BASE_BYTES, 4 * (channels + 1) * math.prod(shape) * 4 // 3)
    need += int(max(local, 1) * TILE_BYTES_PER_VALUE * width * values)
    if local:
        kept = tiles * _kept_bytes(tuple(min(1 << k, s) for s in shape), channels + 1, 3)
        need += min(kept, KEEP_BYTES if keep_bytes is None else keep_bytes)
        if processes:
            need += local * PROCESS_BYTES
    return need


def default_tile(dims: int, channels: int) -> int:
    """Texels per axis of the default tile: the largest power of two whose tile holds at
    most :data:`TILE_ELEMENTS` values."""
    k = 1
    while ((2 << k) ** dims) * channels <= TILE_ELEMENTS:
        k += 1
    return 1 << k


@contextlib.contextmanager
def _dask_client(scheduler: str | None, processes: bool, workers: int | None) -> Iterator[Any]:
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise InputError(
            "the tiled encoder runs on Dask: pip install 'wavetex[scale]' (dask[distributed])"
        ) from None
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT)
        except OSError as exc:
            raise InputError(f"no Dask scheduler at {scheduler}: {exc}") from None
        with client:
            yield client
        return
    n = workers or os.cpu_count() or 1
    if processes:
        cluster = LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0"
        )
    else:
        cluster = LocalCluster(
            n_workers=1, threads_per_worker=n, processes=False, dashboard_address=":0"
        )
    with cluster, Client(cluster) as client:
        yield client


class WorkerLost(WavetexError, RuntimeError):
    """A Dask worker died running a tile (killed, out of memory) as often as the scheduler
    allows (``distributed.scheduler.allowed-failures``): the encode is abandoned, nothing
    is returned (and so nothing written)."""


@contextlib.contextmanager
def _lost_workers() -> Iterator[None]:
    """Dask's ``KilledWorker`` (a multi-line message naming task keys) as one line."""
    try:
        yield
    except Exception as exc:
        try:
            from distributed import KilledWorker
        except ImportError:  # pragma: no cover - the client needs distributed
            raise exc from None
        if not isinstance(exc, KilledWorker):
            raise
        task = str(getattr(exc, "task", "")).split("-")[0].strip("('\"")
        raise WorkerLost(
            f"a Dask worker died running the tiled encode ({task or 'a task'}, killed or out "
            f"of memory, {getattr(exc, 'allowed_failures', 0) + 1} time(s)): nothing encoded"
        ) from None


def _remove_all(folders: list[str]) -> None:
    for folder in folders:
        shutil.rmtree(folder, ignore_errors=True)


def _grid(shape: tuple[int, ...], k: int) -> list[_Tile]:
    grid = tuple(-(-s // (1 << k)) for s in shape)
    tiles = []
    for index, coords in enumerate(np.ndindex(*grid)):
        slices = tuple(
            slice(c << k, min((c + 1) << k, s)) for c, s in zip(coords, shape, strict=True)
        )
        tiles.append(_Tile(index=index, coords=tuple(int(c) for c in coords), slices=slices))
    return tiles


def _window_picks(
    shape: tuple[int, ...], k: int, tiles: list[_Tile], count: int
) -> list[NDArray[np.int64] | None]:
    """Per tile, the local positions of the samples of
    :func:`~wavetex.encoder.metrics.describe_values`' window (the same fixed-seed draw,
    of which a tile keeps its valid samples; ``count`` valid ones in all); None: every
    valid sample (at most :data:`WINDOW_SAMPLES` in all)."""
    total = math.prod(shape)
    if count <= WINDOW_SAMPLES:
        return [None] * len(tiles)
    draws = WINDOW_SAMPLES if count == total else min(total, -(-WINDOW_SAMPLES * total // count))
    rng = np.random.default_rng(0)
    where = np.sort(rng.integers(0, total, draws))
    coords = np.stack(np.unravel_index(where, shape), axis=1).astype(np.int64)
    grid = tuple(-(-s // (1 << k)) for s in shape)
    owner = np.ravel_multi_index(tuple((coords >> k).T), grid)
    order = np.argsort(owner, kind="stable")
    bounds = np.searchsorted(owner[order], np.arange(len(tiles) + 1))
    return [
        coords[order[bounds[t.index] : bounds[t.index + 1]]] - (np.array(t.coords) << k)
        for t in tiles
    ]


def _place(
    level_shape: tuple[int, ...],
    channels: int,
    parts: dict[int, NDArray],
    tiles: list[_Tile],
    scale: int,
) -> NDArray[np.float32]:
    """Assemble a global level from the tiles' parts, tile ``t`` at ``coords * scale``."""
    out = np.zeros((*level_shape, channels), np.float32)
    for t in tiles:
        if t.index in parts:
            part = parts[t.index]
            at = tuple(
                slice(c * scale, c * scale + n)
                for c, n in zip(t.coords, part.shape[:-1], strict=True)
            )
            out[at] = part
    return out


class _MergedSelector(Selector):
    """A :class:`Selector` from the reduced parts of a tiled encode: its histograms and
    lost chroma per level, and the exact counts at one threshold that is no bin edge."""

    def __init__(
        self,
        *,
        levels: int,
        dims: int,
        chroma_cut: int,
        lost: list[float],
        lost_weight: float,
        histograms: list[Histogram],
        exact: tuple[float, list[int], list[float]] | None,
    ) -> None:
        self.levels, self.dims, self.chroma_cut = levels, dims, chroma_cut
        self.lost, self.lost_weight = lost, lost_weight
        self.histograms = histograms
        self.exact = exact
        self._cumulate(histograms)

    def _exact_at(self, threshold: float) -> tuple[list[int], list[float]]:
        if self.exact is None or self.exact[0] != threshold:
            raise AssertionError(f"no exact counts at threshold {threshold}")
        return self.exact[1], self.exact[2]

    def groups(self, base_levels: int, threshold: float) -> list[int]:
        if self._edge(threshold) is not None:
            return super().groups(base_levels, threshold)
        return self._exact_at(threshold)[0][base_levels : self.levels - 1]

    def dropped(self, base_levels: int, threshold: float) -> float:
        if self._edge(threshold) is not None:
            return super().dropped(base_levels, threshold)
        total = sum(self.lost[base_levels:])
        for d in self._exact_at(threshold)[1][base_levels : self.levels - 1]:
            total += d
        return total


class _HistogramSum:
    """One parent level's histograms summed over the tiles, added one at a time in tile
    order, so that no tile's need be kept: the sums of :func:`_merge_histograms` of them
    all (a bin's counts and energies added in the same order, from zero), in arrays of
    every bin (:data:`~wavetex.encoder.selection.BINS`)."""

    def __init__(self) -> None:
        self.first: Histogram | None = None
        self.counts: NDArray[np.int64] | None = None
        self.energies: NDArray[np.float64] | None = None

    def add(self, part: Histogram) -> None:
        if self.first is None:
            self.first = part
            return
        if self.counts is None:
            self.counts = np.zeros(Selector.BINS, np.int64)
            self.energies = np.zeros(Selector.BINS, np.float64)
            self.add_dense(self.first)
        self.add_dense(part)

    def add_dense(self, part: Histogram) -> None:
        assert self.counts is not None and self.energies is not None
        bins = part[0].astype(np.int64)
        self.counts[bins] += part[1]
        self.energies[bins] += part[2]

    def result(self) -> Histogram:
        if self.counts is None or self.energies is None:  # one tile: its own
            assert self.first is not None
            return self.first
        used = np.flatnonzero(self.counts)
        return used, self.counts[used], self.energies[used]


def _merge_histograms(parts: Sequence[Histogram]) -> Histogram:
    if len(parts) == 1:
        return parts[0]
    bins = np.concatenate([p[0] for p in parts])
    used, inverse = np.unique(bins, return_inverse=True)
    counts = np.bincount(inverse, weights=np.concatenate([p[1] for p in parts]))
    energies = np.bincount(inverse, weights=np.concatenate([p[2] for p in parts]))
    return used, counts.astype(np.int64), energies


class _TileDecoder:
    """Decodes one tile's region of a container at the finest level, as
    :func:`~wavetex.encoder.decoder.iter_bands` does (the same float32 operations per
    texel: :func:`~wavetex.encoder.haar.inverse_level` node by node), reading and
    dequantizing only the node rows of the tile's subtree."""

    def __init__(self, container: Container | _BlobFiles) -> None:
        m = container.manifest
        assert m is not None
        self.c, self.m = container, m
        self.z = m.zero_nodes
        self.scales = m.scale_array()
        self.words = container.blob("children").reshape(-1, 2)
        self.textures = [
            (container.blob(t.blob).reshape(-1, t.components), t) for t in m.coeff_textures
        ]

    def coeffs(self, rows: NDArray[np.int64], level: int) -> NDArray[np.float32]:
        """``(len(rows), K)`` dequantized coefficients of node rows of ``level``."""
        m = self.m
        out = np.zeros((rows.size, m.coefficients), np.float32)
        i = level - m.base_levels
        for texels, t in self.textures:
            if i < t.levels:
                part = texels[rows].astype(np.float32)
                out[:, t.first : t.first + t.components] = (
                    part * self.scales[i, t.first : t.first + t.components]
                )
        return out

    def first_child(self, rows: NDArray[np.int64]) -> NDArray[np.int64]:
        """The first child row of inner node rows (0: none), from the masks and ranks."""
        w = self.words[rows >> WORD_SHIFT]
        mask = w[:, 0].astype(np.uint32)
        bit = (rows & (WORD_BITS - 1)).astype(np.uint32)
        has = (mask >> bit) & 1
        below = mask & ((np.uint32(1) << bit) - np.uint32(1))
        rank = w[:, 1].astype(np.int64) + np.bitwise_count(below).astype(np.int64)
        return np.where(has == 1, self.m.first_group + self.z * rank, 0)

    def decode(self, tile: _Tile, r: int) -> NDArray[np.float32]:
        """The tile's texels at the finest level, ``(*extent, C)`` coded values."""
        m = self.m
        dims, h, b, z = m.dims, m.levels, m.base_levels, self.z
        extent = tile.extent
        coords = np.array(tile.coords, np.int64)
        base = self.c.base_level(b)
        if b >= r:  # the tile's roots: its region of the base level
            d = b - r
            lo = coords << d
            local = tuple(-(-e // (1 << (h - b))) for e in extent)
            averages = base[
                tuple(slice(int(a), int(a) + n) for a, n in zip(lo, local, strict=True))
            ]
            grid = np.indices(local).reshape(dims, -1).T + lo
            rows = z + np.ravel_multi_index(tuple(grid.T), m.level_shape(b))
            if b == h:
                return np.array(averages, np.float32)
            rows = rows.reshape(local)
        else:  # walk from the base texel down to the tile's root, one node per level
            p = coords >> (r - b)
            averages = base[tuple(slice(int(a), int(a) + 1) for a in p)]
            row = np.array([z + int(np.ravel_multi_index(tuple(p), m.level_shape(b)))])
            for level in range(b, r):
                shape = m.level_shape(level + 1)
                crop = tuple(min(2, s - 2 * int(a)) for s, a in zip(shape, p, strict=True))
                details = self.coeffs(row, level).reshape((1,) * dims + (-1,))
                children = inverse_level(averages, details, crop)
                o = (coords >> (r - level - 1)) & 1
                averages = children[tuple(slice(int(a), int(a) + 1) for a in o)]
                q = int(sum(int(a) << (dims - 1 - i) for i, a in enumerate(o)))
                row = self.first_child(row) + q
                p = 2 * p + o
            rows = row.reshape((1,) * dims)
        for level in range(max(b, r), h):
            local = rows.shape
            details = self.coeffs(rows.reshape(-1), level).reshape(*local, -1)
            finer = tuple(-(-e // (1 << (h - level - 1))) for e in extent)
            averages = inverse_level(averages, details, finer)
            if level < h - 1:
                first = self.first_child(rows.reshape(-1)).reshape(local)
                kids = first[..., None] + np.arange(z)
                kids = kids.reshape(*local, *(2,) * dims)
                order = [ax for i in range(dims) for ax in (i, dims + i)]
                kids = kids.transpose(order).reshape([2 * n for n in local])
                rows = kids[tuple(slice(0, n) for n in finer)]
        return averages


def _gather(client: Any, futures: list[Any]) -> dict[int, Any]:
    """The results of tile tasks by their ``index``, as they complete."""
    from dask.distributed import as_completed

    out = {}
    for done in as_completed(futures):
        result = done.result()
        out[result.index] = result
    return out


@dataclass(frozen=True, kw_only=True)
class _TileCut:
    """What the client needs of one tile's cut to lay the tree out (module docstring,
    "Memory"): per node level from the merge level down, the nodes under each local root
    and the stored groups; per level and slot the largest magnitude (the quantization
    scales are reduced from these); with ``b > r`` its base averages."""

    index: int
    counts: list[NDArray[np.int64]]
    groups: list[int]
    peaks: NDArray[np.float32]  # (levels, K)
    averages: list[NDArray[np.float32]]


def _cut_tile(
    kept: _Kept,
    reader: Any,
    tile: _Tile,
    job: _Job,
    chroma_cut: int,
    base_levels: int,
    threshold: float,
) -> tuple[Cut, list[NDArray[np.float32]]]:
    """One tile's cut at ``threshold`` from its kept transform: its nodes from the merge
    level ``max(b, r)`` down, per level and local root; with ``b > r`` its averages down
    to b."""
    pyr, key = kept.pyramid(chroma_cut, reader, tile, job)
    first = max(base_levels - job.r, 0)  # the local level of the tile's roots
    roots = np.arange(math.prod(pyr.level_shape(first)), dtype=np.int64)
    cut = cut_levels(pyr, key, range(first, job.k), roots, threshold)
    averages = kept.averages[:first]
    if len(averages) < first:  # a base finer than the kept averages: transform again
        _, _, again, _, _ = _tile_pyramid(reader, tile, job, kept.root_fill)
        averages = [again.average(lv).copy() for lv in range(1, first + 1)]
    return cut, averages


def _survey_cut(
    kept: _Kept,
    reader: Any,
    tile: _Tile,
    job: _Job,
    chroma_cut: int,
    base_levels: int,
    threshold: float,
) -> _TileCut:
    """Pass 2, first half, for one tile: :class:`_TileCut` of its cut (the cut freed)."""
    cut, averages = _cut_tile(kept, reader, tile, job, chroma_cut, base_levels, threshold)
    kc = ((1 << job.dims) - 1) * kept.channels
    peaks = np.zeros((len(cut.coeffs), kc), np.float32)
    for j, c in enumerate(cut.coeffs):
        if len(c):
            peaks[j] = np.abs(c).max(axis=0)
    return _TileCut(
        index=tile.index,
        counts=cut.counts,
        groups=[int(s.sum()) for s in cut.stored],
        peaks=peaks,
        averages=averages,
    )


@dataclass(frozen=True, kw_only=True)
class _BlobFiles:
    """The blobs of one attempt as files in a folder (``paths``: name -> file), and what
    writing node rows into them needs: the coefficient textures ``(first, components,
    levels)``, the quantization, the peaks the scales are made of, the file of the stored
    flags (one byte per inner node). A :class:`~wavetex.encoder.container.BlobSource`
    over the files (unverified: this process wrote them) for the measurement."""

    paths: dict[str, str]
    has_path: str
    textures: tuple[tuple[int, int, int], ...]
    quant: Quant
    peaks: NDArray[np.float32]  # (node levels, K), zero beyond a texture's levels
    manifest: Manifest | None = None

    def blob(self, name: str) -> NDArray:
        assert self.manifest is not None
        spec = self.manifest.blobs[name]
        if name == "base":
            return _map(self.paths[name], spec.dtype, (-1, spec.components))
        return _map(self.paths[name], spec.dtype, (-1, spec.width, spec.components))

    def base_level(self, level: int) -> NDArray[np.float32]:
        assert self.manifest is not None
        m = self.manifest
        start, end = m.blobs["base"].level_ranges[level]
        flat = _map(self.paths["base"], "<f4", (-1,))[start // 4 : end // 4]
        return from_base_texture(flat.reshape(-1, m.channels), m.level_shape(level))

    def write_rows(
        self,
        level: int,
        rows: slice | NDArray[np.int64],
        coeffs: NDArray[np.float32],
        stored: NDArray[np.bool_] | None,
    ) -> None:
        """Quantize node rows of node level ``b + level`` (``coeffs`` ``(n, K)``) with the
        whole level's scales and write them, and their stored flags, at ``rows``."""
        if not len(coeffs):
            return
        kept = [t for t in self.textures if level < t[2]]
        coeffs = np.array(coeffs, np.float32)
        for first, comps, levels in self.textures:  # nothing beyond a texture's levels
            if level >= levels:
                coeffs[:, first : first + comps] = 0
        # quantization.quantize's scales are those of the level's largest magnitudes: a
        # row of them appended makes the tile's scales the whole level's
        both = np.concatenate([coeffs, self.peaks[level][None]])
        values = quantization.quantize(both, ((0, len(both)),), self.quant)[0][:-1]
        for t, (first, comps, _) in enumerate(self.textures):
            if (first, comps, _) in kept:
                tex = _map(self.paths[f"coeffs{t}"], values.dtype, (-1, comps), "r+")
                tex[rows] = values[:, first : first + comps]
                del tex
        if stored is not None:
            has = _map(self.has_path, np.uint8, (-1,), "r+")
            has[rows] = stored
            del has


def _map(path: str, dtype: Any, shape: tuple[int, ...], mode: Any = "r") -> NDArray:
    """A file as an array of ``shape`` (-1: from the size), mapped for this use only (so
    its pages do not stay resident)."""
    dtype = np.dtype(dtype)
    size = os.path.getsize(path)
    if size == 0:
        return np.zeros((0, *shape[1:]), dtype)
    n = size // (dtype.itemsize * math.prod(shape[1:]))
    return np.memmap(path, dtype, mode, shape=(n, *shape[1:]))


def _write_tile(
    kept: _Kept,
    reader: Any,
    tile: _Tile,
    job: _Job,
    chroma_cut: int,
    base_levels: int,
    threshold: float,
    starts: list[NDArray[np.int64]],
    files: _BlobFiles | None,
) -> tuple[int, Cut | None]:
    """Pass 2, second half, for one tile: its cut again, quantized and written at its
    rows (``starts``: per level, the first row under each local root) into ``files``;
    ``files`` None: the cut is returned for the client to write (workers that do not see
    the output's folder)."""
    cut, _ = _cut_tile(kept, reader, tile, job, chroma_cut, base_levels, threshold)
    if files is None:
        return tile.index, cut
    _write_cut(files, cut, starts, max(base_levels, job.r) - base_levels)
    return tile.index, None


def _write_cut(files: _BlobFiles, cut: Cut, starts: list[NDArray[np.int64]], level0: int) -> None:
    for j, coeffs in enumerate(cut.coeffs):
        count = cut.counts[j]
        if count.size == 1:
            rows: slice | NDArray[np.int64] = slice(int(starts[j][0]), int(starts[j][0] + count[0]))
        else:
            seg = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
            rows = np.repeat(starts[j] - seg, count) + np.arange(int(count.sum()), dtype=np.int64)
        files.write_rows(level0 + j, rows, coeffs, cut.stored[j] if j < len(cut.stored) else None)
        cut.coeffs[j] = coeffs[:0]  # written: free the run


def _blob_file(path: str, nbytes: int) -> str:
    """A new file of ``nbytes`` zero bytes (sparse until written)."""
    with open(path, "wb") as f:
        f.truncate(nbytes)
    return path


def _write_children(has_path: str, words: int, width: int, out: str) -> NDArray[np.uint32]:
    """The ``children`` blob (RG32UI, ``width`` texels a row) from the stored flags' file
    (a byte per inner node), a chunk of words at a time: its file ``out``; returns a map of
    it ``(rows, width, 2)``."""
    rows = -(-words // width) if words else 0
    _blob_file(out, rows * width * 2 * 4)
    chunk = 1 << 20  # words per step
    rank = 0
    with open(has_path, "rb") as f, open(out, "r+b") as o:
        for w0 in range(0, words, chunk):
            n = min(chunk, words - w0)
            bits = np.frombuffer(f.read(n * WORD_BITS), np.uint8).astype(bool)
            part = children_words(bits, n)
            part[:, 1] += np.uint32(rank)
            rank += int(np.count_nonzero(bits))
            o.write(part.astype("<u4").tobytes())
    return _map(out, "<u4", (-1, width, 2))


def _measure_tile(files: _BlobFiles, reader: Any, tile: _Tile, job: _Job, stride: int) -> Any:
    """One tile's :class:`~wavetex.encoder.metrics.ErrorSums` (its relative errors every
    ``stride``-th) against the attempt's blob files, and its index."""
    assert files.manifest is not None
    decoded = to_output(files.manifest, _TileDecoder(files).decode(tile, job.r))
    src, valid = _tile_values(reader, tile, job)
    if valid is not None:
        decoded, src = decoded[valid], src[valid]
    sums = error_sums(decoded, src, job.transform)
    return tile.index, replace(sums, rel=sums.rel[::stride].copy())


def _shared_folder(client: Any, folder: str) -> bool:
    """Whether every worker of ``client`` sees ``folder`` (a token file written here is
    read back by each of them), so they can write the output's blobs themselves."""
    token = os.urandom(16).hex()
    probe = os.path.join(folder, f"probe-{token}")
    with open(probe, "w") as f:
        f.write(token)
    try:
        seen = client.run(_read_probe, probe)
    finally:
        os.unlink(probe)
    return bool(seen) and all(v == token for v in seen.values())


def _read_probe(path: str) -> str | None:
    try:
        with open(path) as f:
            return f.read()
    except OSError:
        return None


def _search_files(
    r: _Resolved,
    planner: _Planner,
    bases: list[int],
    samples: int,
    report: Progress,
    pack: Callable[[_Plan], tuple[Manifest, _BlobFiles]],
    measure: Callable[[_BlobFiles], dict[str, Any]],
) -> tuple[_Plan, Manifest, _BlobFiles, dict[str, Any]]:
    """:func:`~wavetex.encoder.encoding._search`'s steps over blob files: choose a plan,
    pack it into files, measure those; for a PSNR target again with less dropped while
    quantization pushed the measured PSNR below it, by the same rule
    (:func:`~wavetex.encoder.encoding.next_attempt`; ``_search`` measures a container made
    in memory, which this encoder never holds)."""
    target_sq = (r.peak / 10 ** (r.value / 20)) ** 2 * samples if r.mode == "psnr" else 0.0
    allowed = target_sq
    for attempt in range(8):
        plan = _choose(planner, r.mode, r.value, allowed, bases)
        report(0.5, "pack")
        manifest, files = pack(plan)
        report(0.7, "measure")
        stats = measure(files)
        step = next_attempt(r, plan, stats, bases, samples, target_sq, attempt)
        if step is None:
            break
        bases, allowed = step
        if not bases:
            break
    check_reached(r, stats)
    return plan, manifest, files, stats


def _mapped_blobs(path: str, manifest: Manifest) -> dict[str, NDArray]:
    """The blobs of the container file ``path`` as read-only maps, shaped as
    :func:`~wavetex.encoder.encoding.encode` gives them (base flat, node blobs
    ``(height, width, components)``)."""
    out: dict[str, NDArray] = {}
    for name, spec in manifest.blobs.items():
        dtype = np.dtype(spec.dtype)
        n = spec.nbytes // dtype.itemsize
        shape = (n,) if name == "base" else (-1, spec.width, spec.components)
        flat = (
            np.memmap(path, dtype, "r", offset=spec.offset, shape=(n,)) if n else np.zeros(0, dtype)
        )
        out[name] = flat.reshape(shape)
    return out


def encode_tiled(
    data: ArraySource,
    options: EncodeOptions | None = None,
    *,
    tile: int | None = None,
    scheduler: str | None = None,
    processes: bool = False,
    workers: int | None = None,
    kind: Kind = "array",
    name: str = "array",
    axes: tuple[str, ...] | None = None,
    channel_names: tuple[str, ...] | None = None,
    extra: dict[str, Any] | None = None,
    progress: Progress | None = None,
    keep_bytes: int | None = None,
    output: str | os.PathLike[str] | None = None,
    memory_limit: int | None = None,
) -> Encoded:
    """Encode ``data`` ``(*shape, C)`` tile by tile on Dask; the result equals
    :func:`wavetex.encoder.encoding.encode`'s (module docstring).

    data      : any array-like with sliced reads (numpy array or memory map, zarr array):
                each tile reads its own slice only
    tile      : texels per axis of a tile, a power of two (default :func:`default_tile`)
    scheduler : address of a running ``dask.distributed`` scheduler (``tcp://HOST:PORT``);
                None: a local cluster of ``workers`` (default: the CPU count) threads, or
                processes with ``processes=True``
    keep_bytes: the tiles' transforms kept in memory between the passes, at most about
                this many bytes (default :data:`KEEP_BYTES`); the other tiles' go to a
                temporary folder as ``.npy`` files (a local cluster only), as far as the
                disk allows (:data:`DISK_RESERVE`); the rest are transformed again by
                each cut
    output    : the container file to write (atomically: nothing there, nor any
                temporary file, on failure); the returned blobs are read-only maps of
                it. None: the blobs are returned in memory (written to a temporary
                folder first, the same way)
    memory_limit: refuse up front (:class:`~wavetex.encoder.errors.MemoryLimitError`,
                one line, before any tile is read) when :func:`tiled_memory_need` is over
                this many bytes
    """
    started = time.perf_counter()
    options = options or EncodeOptions()
    report = progress or (lambda fraction, stage: None)
    shape = tuple(int(s) for s in data.shape[:-1])
    if len(data.shape) < 2:
        raise InputError(f"array of shape {tuple(data.shape)}: expected (*spatial, channels)")
    check_shape(shape)
    channels = int(data.shape[-1])
    if not 1 <= channels <= MAX_CHANNELS:
        raise InputError(f"{channels} channels: wavetex takes 1 to {MAX_CHANNELS}")
    dtype = np.dtype(data.dtype)
    if not (np.issubdtype(dtype, np.number) or dtype == np.bool_) or dtype.kind == "c":
        raise InputError(f"unsupported dtype {dtype}")
    if options.nodata is not None and not math.isfinite(options.nodata):
        raise InputError(f"nodata {options.nodata} is not finite (NaN/Inf are nodata already)")
    if options.fine_levels != 0:
        raise InputError(
            f"fine levels ({options.fine_levels}) are not supported by the tiled encoder yet:"
            " encode the whole array (--tile none) or without --fine-levels"
        )
    mode, value = options.mode()
    defaulted = mode == "psnr" and options.target_psnr is None
    quant = resolve_quant(options, mode, dtype)
    color = resolve_color(options, mode, channels)
    source_dtype = np.dtype(np.uint8) if dtype == np.bool_ else dtype
    chosen = transform_kind(options, kind, source_dtype)

    h = level_count(shape)
    if tile is not None and (tile < 2 or tile & (tile - 1)):
        raise InputError(f"tile {tile}: texels per axis must be a power of two, at least 2")
    if h == 0:  # one texel: nothing to tile
        one = encode(
            np.asarray(data[...]),
            options,
            kind=kind,
            name=name,
            axes=axes,
            channel_names=channel_names,
            extra=extra,
            progress=progress,
        )
        if output is not None:
            one.write(os.fspath(output))
        return one
    k = min((tile or default_tile(len(shape), channels)).bit_length() - 1, h)
    if memory_limit is not None:
        need = tiled_memory_need(
            shape,
            channels,
            dtype,
            tile=1 << k,
            workers=workers,
            processes=processes,
            scheduler=scheduler,
            keep_bytes=keep_bytes,
        )
        if need > memory_limit:
            raise MemoryLimitError(
                f"a tiled encode of {math.prod(shape) * channels} samples (tiles of {1 << k} "
                f"texels per axis) needs about {format_bytes(need)}, over the memory limit "
                f"of {format_bytes(memory_limit)}: smaller tiles or fewer workers need less"
            )
    r = h - k
    dims = len(shape)
    weights = OPPONENT_WEIGHTS[:channels] if color == "opponent" else (1.0,) * channels
    short = (1, 2) if color == "opponent" else ()
    cuts = tuple(c for c in (CHROMA_CUTS if color == "opponent" else (0,)) if c <= h)
    fixed = value if mode in ("threshold", "lossless") else None
    outline = Pyramid(
        shape=shape,
        channels=channels,
        levels=h,
        averages=[],
        details=[],
        convert=lambda a: a,
    )
    bases = _candidate_bases(outline, options)
    if options.base_levels == "auto":  # the base is held in the client: BASE_BYTES at most
        bases = [b for b in bases if _base_bytes(outline, b) <= BASE_BYTES] or bases[:1]
    job = _Job(
        dims=dims,
        k=k,
        r=r,
        color=color,
        weights=tuple(float(w) for w in weights),
        short=short,
        cuts=cuts,
        threshold=fixed,
        # the averages of a base below the tiles' roots, at most 1/16 of the tile's texels
        # (a finer base is rare, and its tiles are transformed again)
        keep_averages=max(min(max(bases) - r, k - 2), 0),
        scan=dtype.kind == "f" or options.nodata is not None,
        nodata=options.nodata,
        nonfinite=options.nonfinite,
    )
    tiles = _grid(shape, k)
    grid = tuple(-(-s // (1 << k)) for s in shape)
    reader = _reader(data)
    report(0.0, "transform")

    with contextlib.ExitStack() as stack:
        stack.enter_context(_lost_workers())
        if not processes:  # this process's threads run tiles (or a named scheduler's)
            stack.enter_context(one_blas_thread())
        spill_dirs: list[str] = []  # removed once the cluster is closed (no writer left)
        stack.callback(_remove_all, spill_dirs)
        out_dir = None if output is None else os.path.dirname(os.path.abspath(output))
        name_of = "wavetex" if output is None else os.path.basename(os.fspath(output))
        work = tempfile.mkdtemp(prefix=f".{name_of}.", suffix=".parts", dir=out_dir)
        spill_dirs.append(work)  # the attempts' blob files
        client = stack.enter_context(_dask_client(scheduler, processes, workers))
        from dask.distributed import as_completed

        src = reader
        if isinstance(reader, _ArrayReader) and isinstance(reader.array, np.ndarray):
            src = client.scatter(reader, broadcast=True, hash=False)
        total = math.prod(shape)
        notes: dict[str, Any] = {}
        valid_count = total
        lo = hi = math.nan
        transform = dict(IDENTITY)
        if job.scan or chosen == "asinh":
            # the values before the transform, as encoding._prepare sees the whole
            if job.nonfinite is not None and dtype.kind == "f":
                job = replace(job, count_nonfinite=True)
                counted = _gather(
                    client,
                    [client.submit(_scan_tile, src, t, job, False, pure=False) for t in tiles],
                )
                bad = sum(sc.nonfinite for sc in counted.values())
                if bad:
                    notes["nonfinite_replaced"] = bad
                job = replace(job, count_nonfinite=False, replace=bad > 0)
            scans = _gather(
                client,
                [
                    client.submit(_scan_tile, src, t, job, chosen == "asinh", pure=False)
                    for t in tiles
                ],
            )
            voids = sum(sc.voids for sc in scans.values())
            valid_count = total - voids
            lo = min(sc.lo for sc in scans.values())
            hi = max(sc.hi for sc in scans.values())
            if lo > hi:
                lo = hi = 0.0
            if voids:
                notes["void_samples"] = voids
                if channels == MAX_CHANNELS:
                    raise InputError(
                        f"{voids} void samples in {MAX_CHANNELS}-channel data: the "
                        f"validity mask needs a channel of its own; drop a channel or fill the "
                        f"voids"
                    )
            if dtype.kind == "f" or job.replace:
                check_range(lo, hi)
            if chosen == "asinh":
                parts = [scans[t.index].bins for t in tiles]
                transform = {"type": "asinh", "scale": scale_from_bins([p for p in parts if p])}
            job = replace(job, transform=transform, mask=voids > 0)
            del scans
        coded_channels = channels + job.mask
        if job.mask:
            job = replace(job, weights=(*job.weights, 0.0))
            outline = replace(outline, channels=coded_channels)
        fills: list[NDArray | None] = [None] * len(tiles)
        if job.mask:  # the pull of every tile, then of their roots, pushed down to them
            pulled = as_completed(
                [client.submit(_pull_tile, src, t, job, pure=False) for t in tiles]
            )
            sums = np.zeros((*grid, channels), np.float64)
            counts = np.zeros(grid, np.float64)
            for done in pulled:
                i, part_sums, part_count = done.result()
                sums[tiles[i].coords] = part_sums
                counts[tiles[i].coords] = part_count
            roots = push(*pull_sums(sums, counts))
            fills = [roots[t.coords] for t in tiles]
        picks = _window_picks(shape, k, tiles, valid_count)
        # the tiles' transforms stay where they were made, up to keep_bytes in memory and
        # the rest spilled to a local folder (a named scheduler's workers keep them all:
        # Dask's own spilling applies there)
        budget = (
            math.inf
            if scheduler is not None
            else (keep_bytes if keep_bytes is not None else KEEP_BYTES)
        )
        held = 0
        spilled = 0
        room: int | None = None  # the disk the spill may take, once it is needed
        spill_dir = ""
        transformed = []
        for t, p, fill in zip(tiles, picks, fills, strict=True):
            nbytes = _kept_bytes(t.extent, coded_channels, len(cuts))
            held += nbytes
            spill = None
            if held > budget:
                if room is None:
                    spill_dir = tempfile.mkdtemp(prefix="wavetex-tiles-")
                    spill_dirs.append(spill_dir)
                    room = shutil.disk_usage(spill_dir).free - DISK_RESERVE
                spilled += nbytes
                spill = spill_dir if spilled <= room else ""  # "": not kept, made again
            transformed.append(client.submit(_survey_tile, src, t, job, p, spill, fill, pure=False))
        # the two halves of each survey, their keys named after it: a worker lost while
        # one runs is reported as the survey's (the one-line WorkerLost names the stage)
        kept = [client.submit(operator.getitem, f, 1, key=f"{f.key}-kept") for f in transformed]
        futures = [client.submit(operator.getitem, f, 0, key=f"{f.key}-part") for f in transformed]
        del transformed
        surveys: dict[int, _Survey] = {}
        reduced = {cut: [_HistogramSum() for _ in range(k - 1)] for cut in cuts}
        folded = 0  # the tiles whose histograms are summed: in tile order, then dropped
        for done in as_completed(futures):
            s = done.result()
            surveys[s.index] = s
            while folded < len(tiles) and folded in surveys:
                s = surveys[folded]
                for cut, part in s.cuts.items():
                    for lv, hist in enumerate(part.histograms):
                        reduced[cut][lv].add(hist)
                    part.histograms.clear()
                folded += 1
            report(0.35 * len(surveys) / len(tiles), "transform")
        del futures

        # the values: the same statistics describe_values gives the whole array
        if not job.scan:
            lo = min(s.lo for s in surveys.values())
            hi = max(s.hi for s in surveys.values())
        picked = np.concatenate([surveys[t.index].window for t in tiles])
        if picked.size:
            window = [float(v) for v in np.percentile(picked, WINDOW_PERCENTILES)]
        else:
            window = [lo, hi]
        values = {
            "range": [lo, hi],
            "window": window,
            "valid_samples": valid_count,
            "void_samples": total - valid_count,
        }
        nodata = {"value": options.nodata} if job.mask else None
        peak = peak_from_range(kind, source_dtype, lo, hi, transform)
        metric = metric_name(kind, source_dtype, hi, transform)
        cls = default_class(kind, metric) if defaulted else None
        if cls is not None:
            value = DEFAULT_PSNR[cls]
        res = _Resolved(
            mode=mode,
            value=value,
            quant=quant,
            color=color,
            source=data,  # type: ignore[arg-type]  # read in bands by the measurement
            source_dtype=source_dtype,
            peak=peak,
            notes=notes,
            metric=metric,
            values=values,
            default_class=cls,
            valid=None,
            transform=transform,
            nodata=nodata,
        )

        # the top: the pyramid of the root averages, its norms and keys (per cut)
        ident: Callable[[NDArray], NDArray[np.float32]] = lambda a: a  # noqa: E731
        top_avg = np.stack([surveys[t.index].average for t in tiles]).reshape(*grid, coded_channels)
        top = build_pyramid(top_avg.astype(np.float32), ident, levels=r)
        top_norms = measure_norms(top, job.weights, short, extent=(shape, h))
        root_full = np.array([surveys[t.index].norm_full for t in tiles], np.float32)
        root_short = np.array([surveys[t.index].norm_short for t in tiles], np.float32)
        norms = Norms(
            full=[*top_norms.full, root_full.reshape(grid)],
            short=[*top_norms.short, root_short.reshape(grid)],
        )
        top_forced = None
        if job.mask:  # the mask's groups: the top's, and those of the tiles' roots
            root_mask = np.array([surveys[t.index].root_mask for t in tiles]).reshape(grid)
            top_forced = mask_groups(top, coded_channels - 1)
            if r:
                top_forced.append(_block_reduce(root_mask, dims, np.any))
        top_selectors: dict[int, Selector] = {}
        selectors: dict[int, Selector] = {}
        for cut in cuts:
            keys = np.array([surveys[t.index].cuts[cut].root_key for t in tiles], np.float32)
            tsel = Selector(norms, dims, cut, top_forced, levels=h, below=keys.reshape(grid))
            top_selectors[cut] = tsel
            parts = [surveys[t.index].cuts[cut] for t in tiles]
            lost = list(tsel.lost[:r])
            for lv in range(k):
                lost.append(sum(p.lost[lv] for p in parts))
            histograms = list(tsel.histograms) + [h.result() for h in reduced.pop(cut)]
            exact = None
            if fixed is not None:
                g_top, d_top = _exact(tsel, range(r), fixed)
                g = g_top + [sum(p.exact_groups[lv] for p in parts) for lv in range(k - 1)]
                d = d_top + [sum(p.exact_dropped[lv] for p in parts) for lv in range(k - 1)]
                exact = (fixed, g, d)
            selectors[cut] = _MergedSelector(
                levels=h,
                dims=dims,
                chroma_cut=cut,
                lost=lost,
                lost_weight=max([tsel.lost_weight] + [p.lost_weight for p in parts]),
                histograms=histograms,
                exact=exact,
            )
        del surveys
        report(0.4, "select")

        source_bytes = total * channels * source_dtype.itemsize
        planner = _Planner(outline, selectors, replace(options, quant=quant), color, source_bytes)
        meta = _Meta.named(
            kind, name, dims, channels, axes, channel_names, {**(extra or {}), **notes}
        )
        pack_job = replace(job, threshold=None)
        shared = scheduler is None or _shared_folder(client, work)
        pyr_coded = replace(outline, channels=coded_channels)
        quant_dtype = np.dtype(QUANT_DTYPE[quant]).newbyteorder("<")

        def pack(plan: _Plan) -> tuple[Manifest, _BlobFiles]:
            """The plan's blobs written into files of ``work`` as they are produced: the
            tiles' cuts surveyed (counts, groups, peaks), the layout and the scales from
            those, then each tile's runs quantized and written at their rows."""
            b, t = plan.base_levels, plan.threshold
            tsel = top_selectors[plan.chroma_cut]
            z = 1 << dims
            kc = ((1 << dims) - 1) * coded_channels
            head_coeffs: list[NDArray[np.float32]] = [np.zeros((z, kc), np.float32)]
            head_stored: list[NDArray[np.bool_]] = [np.zeros(z, bool)]
            if b < r:  # the top's cut, walked from the base's roots to the tiles' roots
                top_cut = cut_levels(
                    top,
                    tsel.key,
                    range(b, r),
                    np.arange(math.prod(top.level_shape(b)), dtype=np.int64),
                    t,
                    finest=h - 1,
                )
                head_coeffs += top_cut.coeffs
                head_stored += top_cut.stored
                order = top_cut.below  # tile index per root at level r, tree order
                present = [tiles[i] for i in np.unique(order[order >= 0])]
            else:
                present = tiles
            m = max(b, r)
            levels = h - m  # the tiles' node levels
            args = (pack_job, plan.chroma_cut, b, t)
            cuts: dict[int, _TileCut] = {}
            if m < h or b > r:
                cuts = _gather(
                    client,
                    [
                        client.submit(_survey_cut, kept[tl.index], src, tl, *args, pure=False)
                        for tl in present
                    ],
                )
            slot = np.full(len(tiles), -1, np.int64)  # tile index -> place in present
            slot[[tl.index for tl in present]] = np.arange(len(present))
            nroots = np.array(
                [cuts[tl.index].counts[0].size if levels else 0 for tl in present], np.int64
            )
            if not levels:
                roots_order = np.zeros(0, np.int64)
            elif b < r:
                roots_order = np.where(order >= 0, slot[np.maximum(order, 0)], -1)
            else:  # the roots of level b, row-major, each in its tile's local order
                lshape = outline.level_shape(b)
                g = np.stack(np.unravel_index(np.arange(math.prod(lshape)), lshape), axis=1)
                d = b - r
                tcoord = g >> d
                tid = np.ravel_multi_index(tuple(tcoord.T), grid)
                local = g - (tcoord << d)
                ext = np.array([tiles[i].extent for i in range(len(tiles))], np.int64)
                lsh = -(-ext[tid] // (1 << (k - d)))
                lflat = np.zeros(len(tid), np.int64)
                for ax in range(dims):
                    lflat = lflat * lsh[:, ax] + local[:, ax]
                first_root = np.concatenate([[0], np.cumsum(nroots)[:-1]])
                roots_order = first_root[slot[tid]] + lflat
            # the rows: per level the tiles' runs per root in roots_order (-1: a padding
            # node, one row of level r), after the zero group and the top's levels
            root_base = np.concatenate([[0], np.cumsum(nroots)]).astype(np.int64)
            valid = roots_order >= 0
            entry = np.zeros(int(root_base[-1]), np.int64)
            entry[roots_order[valid]] = np.flatnonzero(valid)
            head_rows = sum(len(c) for c in head_coeffs)
            groups = [int(st.sum()) for st in head_stored[1:]]
            for j in range(levels - 1):  # levels with stored flags: all but the finest
                groups.append(sum(cuts[tl.index].groups[j] for tl in present))
            roots = math.prod(outline.level_shape(b)) if b < h else 0
            layout = plan_layout(dims, roots, groups, options.max_width)
            starts: dict[int, list[NDArray[np.int64]]] = {tl.index: [] for tl in present}
            pos = head_rows
            for j in range(levels):
                per_root = np.concatenate(
                    [np.zeros(0, np.int64)] + [cuts[tl.index].counts[j] for tl in present]
                )
                lens = np.where(valid, per_root[np.where(valid, roots_order, 0)], j == 0)
                dst = pos + np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
                for i, tl in enumerate(present):
                    starts[tl.index].append(dst[entry[root_base[i] : root_base[i + 1]]])
                pos += int(lens.sum())
            assert layout.node_count == pos
            node_levels = len(layout.level_nodes)
            textures = texture_plan(pyr_coded, color, node_levels, plan.chroma_cut)
            peaks = np.zeros((node_levels, kc), np.float32)
            for i, c in enumerate(head_coeffs[1:]):
                if len(c):
                    peaks[i] = np.abs(c).max(axis=0)
            for tc in cuts.values():
                for j in range(len(tc.peaks)):
                    np.maximum(peaks[m - b + j], tc.peaks[j], out=peaks[m - b + j])
            for first, comps, tlevels in textures:  # nothing beyond a texture's levels
                peaks[tlevels:, first : first + comps] = 0
            w = layout.width
            paths = {name: os.path.join(work, f"{name}.blob") for name in ("base", "children")}
            for i, (_, comps, tlevels) in enumerate(textures):
                rows = layout.rows(layout.nodes_through(tlevels))
                nbytes = w * rows * comps * quant_dtype.itemsize
                paths[f"coeffs{i}"] = _blob_file(os.path.join(work, f"coeffs{i}.blob"), nbytes)
            files = _BlobFiles(
                paths=paths,
                has_path=_blob_file(os.path.join(work, "has.bits"), layout.inner_node_count),
                textures=tuple(textures),
                quant=quant,
                peaks=peaks,
            )
            for i, c in enumerate(head_coeffs[1:]):  # the top's rows, from the client
                lo, hi = layout.level_nodes[i]
                files.write_rows(i, slice(lo, hi), c, head_stored[1 + i])
            if levels:
                futs = [
                    client.submit(
                        _write_tile,
                        kept[tl.index],
                        src,
                        tl,
                        *args,
                        starts[tl.index],
                        files if shared else None,
                        pure=False,
                    )
                    for tl in present
                ]
                for done in as_completed(futs):  # a tile at a time through the client
                    index, cut = done.result()
                    if cut is not None:
                        _write_cut(files, cut, starts[index], m - b)
                del futs
            children = _write_children(
                files.has_path, layout.children_words, layout.children_width, paths["children"]
            )
            averages: list[NDArray] = [top.averages[lv] for lv in range(min(b, r) + 1)]
            for lv in range(r + 1, b + 1):
                parts = {i: c.averages[lv - r - 1] for i, c in cuts.items()}
                averages.append(
                    _place(outline.level_shape(lv), coded_channels, parts, tiles, 1 << (lv - r))
                )
            base_parts = [to_base_texture(averages[lv]) for lv in range(b + 1)]
            offsets = np.cumsum([0] + [p.nbytes for p in base_parts])
            with open(paths["base"], "wb") as f:
                for part in base_parts:
                    f.write(np.ascontiguousarray(part, "<f4").tobytes())
            del averages, base_parts
            bw, bh, bd = base_texture_size(outline.level_shape(b))
            specs = {
                "base": _spec(
                    dtype="<f4",
                    components=coded_channels,
                    width=bw,
                    height=bh,
                    depth=bd,
                    gl_internal_format=_GL_FORMATS["<f4"][coded_channels - 1],
                    level_ranges=tuple(
                        zip(map(int, offsets[:-1]), map(int, offsets[1:]), strict=True)
                    ),
                ),
                "children": _spec(
                    **node_blob_spec(children, [word_range(n) for n in layout.level_nodes[:-1]])
                ),
            }
            del children
            coeff_textures = []
            for i, (first, comps, tlevels) in enumerate(textures):
                tex = _map(paths[f"coeffs{i}"], quant_dtype, (-1, w, comps))
                specs[f"coeffs{i}"] = _spec(**node_blob_spec(tex, layout.level_nodes[:tlevels]))
                del tex
                coeff_textures.append(
                    CoeffTexture(blob=f"coeffs{i}", first=first, components=comps, levels=tlevels)
                )
            scales = quantization.level_scales(
                peaks, tuple((i, i + 1) for i in range(node_levels)), quant
            )
            manifest = Manifest(
                kind=meta.kind,
                name=meta.name,
                shape=shape,
                channels=coded_channels,
                axes=meta.axes,
                channel_names=(*meta.channel_names, "valid") if nodata else meta.channel_names,
                source_dtype=np.dtype(source_dtype).name,
                levels=h,
                base_levels=b,
                quant=quant,
                texture_width=w,
                node_count=layout.node_count,
                inner_node_count=layout.inner_node_count,
                level_nodes=layout.level_nodes,
                scales=tuple(tuple(float(v) for v in row) for row in scales),
                coeff_textures=tuple(coeff_textures),
                color_transform=color,
                blobs=specs,
                transform=dict(transform),
                nodata=nodata,
                selection=selection_record(res, plan),
                extra=meta.extra,
            )
            return manifest, replace(files, manifest=manifest)

        asinh = job.transform["type"] == "asinh"
        samples = valid_count * channels

        def measure(files: _BlobFiles) -> dict[str, Any]:
            """The errors of the attempt's blob files, tile by tile in the workers (in the
            client's threads where the workers do not see the files): the whole encode's
            per-sample errors, summed in tile order (:func:`_measure_tile`)."""
            stride = max(1, -(-samples // REL_SAMPLES))
            if shared:
                futs = [
                    client.submit(_measure_tile, files, src, tl, job, stride, pure=False)
                    for tl in tiles
                ]
                parts = dict(f.result() for f in as_completed(futs))
                del futs
            else:
                with ThreadPoolExecutor(max_workers=workers or os.cpu_count() or 1) as pool:
                    parts = dict(
                        pool.map(lambda tl: _measure_tile(files, reader, tl, job, stride), tiles)
                    )
            sums = [parts[tl.index] for tl in tiles]
            n = sum(p.n for p in sums)
            total = ErrorSums(
                sum(p.sq for p in sums), max((p.worst for p in sums), default=0.0), n,
                sum(p.coded_sq for p in sums), sum(p.rel_sq for p in sums), np.zeros(0),
            )  # fmt: skip
            rels = [p.rel for p in sums] if asinh else []
            return error_stats(total, rels, peak, n // max(channels, 1), job.transform, metric)

        plan, manifest, files, stats = _search_files(
            res, planner, bases, samples, report, pack, measure
        )
        # no cut is left: the kept transforms go before the container is written (their
        # spilled files deleted before the output's fsync, so never written back)
        kept.clear()
        _remove_all(spill_dirs[1:])
        sized = {name: _map(p, np.uint8, (-1,)) for name, p in files.paths.items()}
        stats.update(_size_stats(sized, plan, res, source_bytes))
        del sized
        stats["encode_seconds"] = time.perf_counter() - started
        target = os.fspath(output) if output is not None else os.path.join(work, "out.wct")
        manifest = write_container_files(target, replace(manifest, stats=stats), files.paths)
        blobs = _mapped_blobs(target, manifest)
        if output is None:  # asked for in memory: read back before the folder goes
            blobs = {name: np.array(a) for name, a in blobs.items()}
    report(1.0, "done")
    return Encoded(manifest, blobs)
