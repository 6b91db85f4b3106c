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

Memory is not yet bounded by the tile: the merged
tree (float32) and the container are held whole in the client; the measurement runs in
the client (threads, one tile each).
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

from wavetex.encoder.color import OPPONENT_WEIGHTS, to_opponent
from wavetex.encoder.container import Container, Kind, Manifest, finalize_manifest
from wavetex.encoder.decoder import to_output
from wavetex.encoder.encoding import (
    CHROMA_CUTS,
    DEFAULT_PSNR,
    Encoded,
    EncodeOptions,
    Progress,
    _assemble,
    _candidate_bases,
    _Meta,
    _Plan,
    _Planner,
    _Resolved,
    _search,
    _size_stats,
    default_class,
    encode,
    resolve_color,
    resolve_quant,
    selection_record,
    transform_kind,
)
from wavetex.encoder.errors import InputError, WavetexError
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
from wavetex.encoder.packing import Cut, Tree, cut_levels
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
from wavetex.encoder.tree import WORD_BITS, WORD_SHIFT, plan_layout

CONNECT_TIMEOUT = "10s"  # to reach a named scheduler
KEEP_BYTES = 1 << 28  # the tiles' transforms kept in memory, the rest spilled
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
    paths, read back by each cut)."""

    shape: tuple[int, ...]  # the tile's extent
    channels: int
    levels: int
    details: list[Any]  # (*S[L], K) float32 per local level, or a .npy path
    keys: dict[int, list[Any]]  # per cut, (*S[L]) float32 per local level, or a path
    averages: list[NDArray[np.float32]]
    root_fill: NDArray | None  # what the tile's pyramid was made with (nodata)

    def pyramid(self, chroma_cut: int) -> tuple[Pyramid, list[NDArray[np.float32]]]:
        """The tile's pyramid (details only) and the keys of ``chroma_cut``."""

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
    all of them); ``spill``: a folder to write the kept arrays to (None: kept in memory)."""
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
    details: list[Any] = pyr.details
    if spill is not None:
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


@dataclass(frozen=True, kw_only=True)
class _Packed:
    index: int
    cut: Cut
    averages: list[NDArray[np.float32]]  # local levels 1 .. b - r, when b > r


def _pack_tile(
    kept: _Kept,
    reader: Any,
    tile: _Tile,
    job: _Job,
    chroma_cut: int,
    base_levels: int,
    threshold: float,
) -> _Packed:
    """Pass 2 for one tile, from its kept transform: its nodes from the merge level
    ``max(b, r)`` down, cut at ``threshold``, per level and local root; with ``b > r`` its
    averages down to b."""
    pyr, key = kept.pyramid(chroma_cut)
    first = max(base_levels - job.r, 0)  # the local level of the tile's roots
    roots = np.arange(math.prod(pyr.level_shape(first)), dtype=np.int64)
    cut = cut_levels(pyr, key, range(first, job.k), roots, threshold)
    averages = kept.averages[:first]
    if len(averages) < first:  # a base finer than the kept averages: transform again
        _, _, again, _, _ = _tile_pyramid(reader, tile, job, kept.root_fill)
        averages = [again.average(lv).copy() for lv in range(1, first + 1)]
    return _Packed(index=tile.index, cut=cut, averages=averages)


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

    def __init__(self, container: Container) -> None:
        self.c, self.m = container, container.manifest
        m = self.m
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


def _measure_tiles(
    container: Container,
    reader: Any,
    tiles: list[_Tile],
    job: _Job,
    peak: float,
    metric: str,
    threads: int,
) -> dict[str, Any]:
    """:func:`~wavetex.encoder.metrics.measure_error`'s errors, measured tile by tile on
    ``threads`` threads of the client (which holds the container), over the valid samples:
    the same per-sample errors, summed over tiles in tile order. With asinh the median
    relative error is taken from every ``stride``-th error of each tile (the whole-array
    encode strides over bands of rows): the same median wherever all are taken (at most
    ``REL_SAMPLES`` errors), else one of as many samples."""
    dec = _TileDecoder(container)
    m = container.manifest
    asinh = job.transform["type"] == "asinh"

    def one(t: _Tile) -> ErrorSums:
        decoded = to_output(m, dec.decode(t, job.r))
        src, valid = _tile_values(reader, t, job)
        if valid is not None:
            decoded, src = decoded[valid], src[valid]
        return error_sums(decoded, src, job.transform)

    with ThreadPoolExecutor(max_workers=threads) as pool:
        parts = list(pool.map(one, tiles))  # summed in tile order
    n = sum(p.n for p in parts)
    stride = max(1, -(-n // REL_SAMPLES))
    total = ErrorSums(
        sum(p.sq for p in parts), max((p.worst for p in parts), default=0.0), n,
        sum(p.coded_sq for p in parts), sum(p.rel_sq for p in parts), np.zeros(0),
    )  # fmt: skip
    rels = [p.rel[::stride] for p in parts] if asinh else []
    return error_stats(total, rels, peak, n // max(m.data_channels, 1), job.transform, metric)


def _gather(client: Any, futures: list[Any]) -> dict[int, Any]:
    """The results of tile tasks by their ``index``, as they complete."""
    from dask.distributed import as_completed

    out = {}
    for done in as_completed(futures):
        result = done.result()
        out[result.index] = result
    return out


def _merge_tree(
    dims: int,
    roots: int,
    head_coeffs: list[NDArray[np.float32]],
    head_stored: list[NDArray[np.bool_]],
    cuts: list[Cut],
    order: NDArray[np.int64],
    levels: int,
    max_width: int,
) -> Tree:
    """The tree of the zero group and the top's levels (``head_*``), then ``levels`` node
    levels from the tiles' ``cuts``: each level the tiles' runs per local root, taken in
    ``order`` (per root of the first tile level in tree order: its index in the tiles'
    roots, concatenated; -1 a padding node). Written into one array, each tile's runs
    freed once placed; the finest node level has no stored flags."""
    kc = head_coeffs[0].shape[1]
    nroots = np.array([c.counts[0].size if c.counts else 0 for c in cuts], np.int64)
    root_base = np.concatenate([[0], np.cumsum(nroots)]).astype(np.int64)
    valid = order >= 0
    entry = np.zeros(int(root_base[-1]), np.int64)
    entry[order[valid]] = np.flatnonzero(valid)
    sizes = []
    for j in range(levels):
        per_root = np.concatenate([np.zeros(0, np.int64)] + [c.counts[j] for c in cuts])
        sizes.append(np.where(valid, per_root[np.where(valid, order, 0)], 1 if j == 0 else 0))
    head_rows = sum(len(c) for c in head_coeffs)
    total = head_rows + sum(int(n.sum()) for n in sizes)
    out = np.zeros((total, kc), np.float32)
    has = np.zeros(total, bool)
    pos = 0
    for c, st in zip(head_coeffs, head_stored, strict=True):
        out[pos : pos + len(c)] = c
        has[pos : pos + len(c)] = st
        pos += len(c)
    groups = [int(st.sum()) for st in head_stored[1:]]
    inner = levels - 1  # levels with stored flags: all but the finest node level
    for j in range(levels):
        lens = sizes[j]
        dst = pos + np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
        for i, cut in enumerate(cuts):
            count = cut.counts[j]
            starts = dst[entry[root_base[i] : root_base[i + 1]]]
            seg = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
            rows = np.repeat(starts - seg, count) + np.arange(int(count.sum()), dtype=np.int64)
            out[rows] = cut.coeffs[j]
            cut.coeffs[j] = out[:0]  # placed: free the tile's run
            if j < inner:
                has[rows] = cut.stored[j]
        level_rows = int(lens.sum())
        if j < inner:
            groups.append(int(has[pos : pos + level_rows].sum()))
        pos += level_rows
    layout = plan_layout(dims, roots, groups, max_width)
    assert layout.node_count == total and pos == total
    return Tree(layout=layout, coeffs=out, has_children=has[: layout.inner_node_count])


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
                temporary folder as ``.npy`` files (a local cluster only)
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
        return encode(
            np.asarray(data[...]),
            options,
            kind=kind,
            name=name,
            axes=axes,
            channel_names=channel_names,
            extra=extra,
            progress=progress,
        )
    k = min((tile or default_tile(len(shape), channels)).bit_length() - 1, h)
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
        spill_dirs: list[str] = []  # removed once the cluster is closed (no writer left)
        stack.callback(_remove_all, spill_dirs)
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
        transformed = []
        for t, p, fill in zip(tiles, picks, fills, strict=True):
            held += _kept_bytes(t.extent, coded_channels, len(cuts))
            spill = None
            if held > budget:
                if not spill_dirs:
                    spill_dirs.append(tempfile.mkdtemp(prefix="wavetex-tiles-"))
                spill = spill_dirs[0]
            transformed.append(client.submit(_survey_tile, src, t, job, p, spill, fill, pure=False))
        kept = [client.submit(operator.getitem, f, 1, pure=False) for f in transformed]
        futures = [client.submit(operator.getitem, f, 0, pure=False) for f in transformed]
        del transformed
        surveys: dict[int, _Survey] = {}
        for done in as_completed(futures):
            s = done.result()
            surveys[s.index] = s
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
            histograms = list(tsel.histograms)
            for lv in range(k - 1):
                histograms.append(_merge_histograms([p.histograms[lv] for p in parts]))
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
        meta = _Meta(
            kind=kind,
            name=name,
            axes=tuple(axes) if axes else tuple(f"a{i}" for i in range(dims)),
            channel_names=tuple(channel_names)
            if channel_names
            else tuple(f"c{i}" for i in range(channels)),
            extra={**(extra or {}), **notes},
        )
        pack_job = replace(job, threshold=None)

        def pack(plan: _Plan) -> tuple[Manifest, dict[str, NDArray]]:
            b, t = plan.base_levels, plan.threshold
            tsel = top_selectors[plan.chroma_cut]
            z = 1 << dims
            kc = ((1 << dims) - 1) * coded_channels
            coeffs: list[NDArray[np.float32]] = [np.zeros((z, kc), np.float32)]
            stored: list[NDArray[np.bool_]] = [np.zeros(z, bool)]
            if b < r:  # the top's cut, walked from the base's roots to the tiles' roots
                top_cut = cut_levels(
                    top,
                    tsel.key,
                    range(b, r),
                    np.arange(math.prod(top.level_shape(b)), dtype=np.int64),
                    t,
                    finest=h - 1,
                )
                coeffs += top_cut.coeffs
                stored += top_cut.stored
                order = top_cut.below  # tile index per root at level r, tree order
                wanted = [tiles[i] for i in np.unique(order[order >= 0])]
            else:
                wanted = tiles
            m = max(b, r)
            packed: dict[int, _Packed] = {}
            if m < h or b > r:
                futs = [
                    client.submit(
                        _pack_tile,
                        kept[tl.index],
                        src,
                        tl,
                        pack_job,
                        plan.chroma_cut,
                        b,
                        t,
                        pure=False,
                    )
                    for tl in wanted
                ]
                for done in as_completed(futs):
                    p = done.result()
                    packed[p.index] = p
                del futs
            present = wanted
            slot = np.full(len(tiles), -1, np.int64)  # tile index -> place in present
            slot[[tl.index for tl in present]] = np.arange(len(present))
            if m < h:
                if b < r:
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
                    nroots = np.array(
                        [packed[tl.index].cut.counts[0].size for tl in present], np.int64
                    )
                    base = np.concatenate([[0], np.cumsum(nroots)[:-1]])
                    roots_order = base[slot[tid]] + lflat
            else:
                roots_order = np.zeros(0, np.int64)
            roots = math.prod(outline.level_shape(b)) if b < h else 0
            tree = _merge_tree(
                dims,
                roots,
                coeffs,
                stored,
                [packed[tl.index].cut for tl in present],
                roots_order,
                h - m,
                options.max_width,
            )
            averages: list[NDArray] = [top.averages[lv] for lv in range(min(b, r) + 1)]
            for lv in range(r + 1, b + 1):
                parts = {i: p.averages[lv - r - 1] for i, p in packed.items()}
                averages.append(
                    _place(outline.level_shape(lv), coded_channels, parts, tiles, 1 << (lv - r))
                )
            whole = replace(outline, averages=averages + [np.zeros(0)] * (h - b))
            return _assemble(
                whole,
                tree,
                plan,
                quant,
                color,
                meta=meta,
                source_dtype=source_dtype,
                transform=transform,
                nodata=nodata,
                selection=selection_record(res, plan),
            )

        plan, manifest, blobs, stats = _search(
            res,
            planner,
            bases,
            meta,
            options.max_width,
            report,
            pack=pack,
            measure=lambda c: _measure_tiles(
                c, reader, tiles, job, peak, metric, workers or os.cpu_count() or 1
            ),
        )
    stats.update(_size_stats(blobs, plan, res, source_bytes))
    stats["encode_seconds"] = time.perf_counter() - started
    manifest, _ = finalize_manifest(replace(manifest, stats=stats), blobs)
    report(1.0, "done")
    return Encoded(manifest, blobs)
