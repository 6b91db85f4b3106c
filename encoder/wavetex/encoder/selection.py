"""Which coefficients to keep: the pyramid, node energies, and the tree-consistent cut.

Decisions use orthonormal energies: a detail ``d`` of a node at level ``L`` adds
``w_c * d**2 * V`` to the squared L2 error when dropped, ``V`` the number of valid finest
samples under the node and ``w_c`` the weight of its channel (1, or the opponent -> RGB error
weights). The basis functions are orthogonal, so for nodes inside the data this is exact;
nodes straddling the padded boundary use their valid volume.

The unit of selection is a *group*: the ``2**n`` children of a node, stored together or
not at all. A group's *weight* is ``sqrt(E / 2**n)``, ``E`` the energy of all its
coefficients: in data units, so a group holding one finest-level detail ``d`` weighs
``|d|``. The key ``G[L][p]`` of the group under node ``p`` of level ``L`` is the largest
weight of that group and of every group below it; the group is stored iff
``G >= T`` and ``G > 0``. A parent's key is at least its children's, so every threshold
gives a consistent tree (a kept node keeps its ancestors), and lowering ``T`` only adds
groups: byte cost and error are monotone in ``T``, and targets are met by bisection.

No float32 square is ever formed: node norms ``sqrt(sum w d**2 V)`` are summed in float64
(:func:`measure_norms`) and group weights combine them scaled by the block's largest norm
(:func:`group_weights`), so a group holding any nonzero coefficient has a positive key,
however tiny (subnormal) it is. Threshold 0, and lossless mode, keep every such group.

Channel classes: *full* channels keep details down to the finest level; *short* channels
(opponent-color chroma) stop ``chroma_cut`` levels earlier, their finer details always dropped.

Kept at every threshold: a key in the top histogram bin (``KEEP_EDGE``, about 3.39e38, and
above) is stored whatever ``T`` is, infinity included (:func:`keep_threshold`). Node norms
clipped to float32's largest value land there, and so do *forced* groups: with nodata, each
group holding a nonzero detail of the validity mask (:func:`mask_groups`) gets the key
``F32_MAX``, so the decoded mask is the source's validity at every threshold and target
(the mask channel itself weighs 0 in the error).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.haar import child_offsets, forward_level, level_count, level_shape


@dataclass(frozen=True, kw_only=True)
class Pyramid:
    """The full transform of a dataset.

    averages : list of ``h + 1`` arrays, ``averages[L]`` is ``(*S[L], C)`` float32, except
               ``averages[h]``: the input as given (see :meth:`average`)
    details  : list of ``h`` arrays, ``details[L]`` is ``(*S[L], K)`` float32
    convert  : input band -> float32 values the transform works on (type, color)
    """

    shape: tuple[int, ...]
    channels: int
    levels: int
    averages: list[NDArray]
    details: list[NDArray[np.float32]]
    convert: Callable[[NDArray], NDArray[np.float32]]

    @property
    def dims(self) -> int:
        return len(self.shape)

    def level_shape(self, level: int) -> tuple[int, ...]:
        return level_shape(self.shape, self.levels, level)

    def average(self, level: int) -> NDArray[np.float32]:
        """Level ``level`` as float32 transform values ``(*S[level], C)``."""
        a = self.averages[level]
        return self.convert(a) if level == self.levels else a


def build_pyramid(
    data: NDArray,
    convert: Callable[[NDArray], NDArray[np.float32]],
    progress: Callable[[float], None] | None = None,
    levels: int | None = None,
) -> Pyramid:
    """Transform ``data`` ``(*shape, C)`` down to one texel per axis; ``convert`` maps bands
    of ``data`` to the float32 values to transform, so no float32 copy of it is made.

    ``levels``: at least :func:`level_count` of the shape (the default); more levels keep
    halving, edge-replicated, down to one texel: the subtree of a tile of ``2**levels``
    texels per axis cut short by the data's edge (:mod:`wavetex.encoder.tiled`)."""
    shape = data.shape[:-1]
    levels = level_count(shape) if levels is None else levels
    averages: list[NDArray] = [data]
    details: list[NDArray[np.float32]] = []
    for step in range(levels):
        a, d = forward_level(averages[0], convert if step == 0 else None)
        averages.insert(0, a)
        details.insert(0, d)
        if progress:
            progress((step + 1) / max(levels, 1))
    return Pyramid(
        shape=shape,
        channels=data.shape[-1],
        levels=levels,
        averages=averages,
        details=details,
        convert=convert,
    )


def _block_reduce(x: NDArray, dims: int, op: Callable) -> NDArray:
    """Reduce each 2x..x2 block of ``x`` ``(*S)`` with ``op`` (zero-padded to even)."""
    widths = [(0, s & 1) for s in x.shape]
    x = np.pad(x, widths) if any(w for _, w in widths) else x
    x = x.reshape([v for s in x.shape for v in (s // 2, 2)])
    return op(x, axis=tuple(2 * i + 1 for i in range(dims)))


F32_MAX = float(np.finfo(np.float32).max)
F32_TINY = np.float32(2.0**-149)  # the smallest positive float32
BAND_NODES = 1 << 16  # nodes per band of measure_norms: float64 temporaries stay small
# the lowest float32 of F32_MAX's histogram bin (Selector.BIN_SHIFT = 15): keys from here up
# are kept at every threshold (module docstring)
KEEP_EDGE = float(np.array((0x7F7FFFFF >> 15) << 15, np.uint32).view(np.float32))


def keep_threshold(threshold: float) -> np.float32:
    """The float32 threshold a group's key is compared with: ``threshold``, at most
    ``KEEP_EDGE`` (so forced and clipped groups stay at ``T = inf``)."""
    return np.float32(min(float(threshold), KEEP_EDGE))


def mask_groups(pyr: Pyramid, channel: int) -> list[NDArray[np.bool_]]:
    """Per parent level ``L < h - 1``: ``(*S[L])`` bool, the groups (children at ``L + 1``)
    holding a nonzero detail of channel ``channel`` (the validity mask)."""
    d = (1 << pyr.dims) - 1
    out = []
    for level in range(pyr.levels - 1):
        slots = pyr.details[level + 1][..., channel * d : (channel + 1) * d]
        nonzero = np.any(slots != 0, axis=-1)
        out.append(_block_reduce(nonzero, pyr.dims, np.any))
    return out


@dataclass(frozen=True, kw_only=True)
class Norms:
    """Per node level ``L < h``: each node's weighted detail norm ``sqrt(sum w d**2 V)``,
    ``(*S[L])`` float32 in data units, split into the full-extent and the short-extent
    (chroma) channels.

    Norms, not energies: a float32 ``d**2`` underflows for ``|d| < 2**-75`` (and overflows
    above ``2**64``), a norm is at least ``|d|`` (``w, V >= 1``), so every node with a
    nonzero detail has a positive norm. Norms beyond float32 (``|d| sqrt(V) > 3.4e38``,
    data near the encoder's limit) are clipped to its largest finite value.
    """

    full: list[NDArray[np.float32]]
    short: list[NDArray[np.float32]]
    _energy: dict[int, float] = field(default_factory=dict, compare=False, repr=False)

    def short_energy(self, level: int) -> float:
        """``sum short[level]**2`` (float64), once per level (every chroma cut asks)."""
        if level not in self._energy:
            self._energy[level] = _sum_squares(self.short[level])
        return self._energy[level]


def measure_norms(
    pyr: Pyramid,
    weights: Sequence[float],
    short_channels: Sequence[int] = (),
    *,
    extent: tuple[tuple[int, ...], int] | None = None,
) -> Norms:
    """Node norms ``sqrt(sum_k w_c(k) * d_k**2 * V)`` over the full and the short channels,
    summed in float64 over bands of axis-0 rows (no float64 copy of a level).

    ``extent``: ``(shape, levels)`` of the tree whose top ``pyr`` is, when ``pyr`` is the
    pyramid of coarser averages (the top levels of a tiled encode): ``V`` counts the
    finest samples of that tree."""
    finest, top = extent if extent is not None else (pyr.shape, pyr.levels)
    d_per = (1 << pyr.dims) - 1
    w = np.asarray(weights, np.float64)
    short = np.zeros(pyr.channels, bool)
    short[list(short_channels)] = True
    full_n, short_n = [], []
    for level in range(pyr.levels):
        d = pyr.details[level]
        shape = d.shape[:-1]
        size = 1 << (top - level)
        counts = []  # valid finest samples per node along each axis
        for s, n in zip(finest, shape, strict=True):
            lo = np.arange(n, dtype=np.int64) * size
            counts.append((np.minimum(lo + size, s) - lo).astype(np.float64))
        full = np.empty(shape, np.float32)
        part = np.empty(shape, np.float32) if short.any() else None
        row = max(1, math.prod(shape[1:]))
        rows = max(1, BAND_NODES // row)
        for r0 in range(0, shape[0], rows):
            band = d[r0 : r0 + rows]
            c = band.reshape(*band.shape[:-1], pyr.channels, d_per)
            per_channel = np.einsum("...cd,...cd->...c", c, c, dtype=np.float64)
            vol = counts[0][r0 : r0 + rows]
            for extra in counts[1:]:
                vol = np.multiply.outer(vol, extra)
            for out, sel in ((full, ~short), (part, short)):
                if out is not None:
                    norm = np.sqrt(per_channel[..., sel] @ w[sel] * vol)
                    out[r0 : r0 + rows] = np.minimum(norm, F32_MAX)
        full_n.append(full)
        short_n.append(part if part is not None else np.zeros(shape, np.float32))
    return Norms(full=full_n, short=short_n)


def _blocks(x: NDArray, dims: int) -> NDArray:
    """``x`` ``(*S)`` zero-padded to even as ``(*ceil(S/2), 2, ..., 2)``: its 2x..x2 blocks."""
    widths = [(0, s & 1) for s in x.shape]
    x = np.pad(x, widths) if any(w for _, w in widths) else x
    x = x.reshape([v for s in x.shape for v in (s // 2, 2)])
    return x.transpose(*range(0, 2 * dims, 2), *range(1, 2 * dims, 2))


def _block_sum(x: NDArray[np.float32], dims: int) -> NDArray[np.float32]:
    """Sum each 2x..x2 block of ``x`` ``(*S)`` (zero-padded to even), its entries added in
    child order: a fixed order, so a block sums the same in a tile as in the whole level
    (numpy's reductions order their additions by the array's layout)."""
    widths = [(0, s & 1) for s in x.shape]
    x = np.pad(x, widths) if any(w for _, w in widths) else x
    total = None
    for offsets in child_offsets(dims):
        part = x[tuple(slice(int(o), None, 2) for o in offsets)]
        total = part.copy() if total is None else np.add(total, part, out=total)
    assert total is not None
    return total


def group_weights(norms: NDArray[np.float32], dims: int) -> NDArray[np.float32]:
    """Per 2x..x2 block of node ``norms`` ``(*S)``: the group weight ``sqrt(sum n**2 / 2**dims)``
    (zero-padded to even), positive wherever the block holds a positive norm.

    The squares are taken with the level's largest norm scaled to ``[2**59, 2**60)`` (a
    power of two: exact), so none overflows; blocks whose weight falls below ``2**-120``
    of it, where squares turn subnormal or vanish, are redone each scaled by its own
    largest norm. Typical data has none, so this costs one scaled sum of squares."""
    z = np.float32(1 << dims)
    top = float(norms.max(initial=0))
    if top == 0:
        return np.zeros(tuple(-(-s // 2) for s in norms.shape), np.float32)
    shift = 60 - math.frexp(top)[1]
    sq = np.ldexp(norms, shift)
    np.square(sq, out=sq)
    own = np.ldexp(np.sqrt(_block_sum(sq, dims) / z), -shift).astype(np.float32)
    suspect = own < np.float32(math.ldexp(top, -120))
    if np.count_nonzero(sq) == np.count_nonzero(norms):
        suspect &= own > 0  # no square vanished: zero weights are zero blocks
    if suspect.any():
        block = _blocks(norms, dims)[suspect].reshape(-1, 1 << dims)
        peak = block.max(axis=1)
        exp = np.frexp(peak)[1]
        ratio = np.ldexp(block, -exp[:, None])
        redo = np.ldexp(np.sqrt(np.square(ratio).sum(axis=1) / z), exp).astype(np.float32)
        redo[(redo == 0) & (peak > 0)] = F32_TINY  # rounded below the smallest float32
        own[suspect] = redo
    return own


def _sum_squares(x: NDArray[np.float32]) -> float:
    """``sum x**2`` in float64, in chunks (no float64 copy of ``x``)."""
    flat = x.reshape(-1)
    total = 0.0
    for i in range(0, flat.size, BAND_NODES):
        part = flat[i : i + BAND_NODES].astype(np.float64)
        total += float(np.dot(part, part))
    return total


BIN_SHIFT = 15  # histogram bins of the keys: float32 bit patterns >> BIN_SHIFT
BINS = (0x7F800000 >> BIN_SHIFT) + 1  # positive finite float32 bit patterns


def level_histogram(
    key: NDArray[np.float32], weight: NDArray[np.float32], dims: int
) -> tuple[NDArray, NDArray, NDArray]:
    """The histogram of one parent level's positive ``key`` s, sparse: ``(bins, counts,
    energies)`` of the bins that hold keys (bin = float32 bits >> :data:`BIN_SHIFT`), the
    energy of a group ``2**dims * weight**2``. Histograms of separate parts of a tree (the
    tiles of a tiled encode) add up."""
    k = key.reshape(-1)
    positive = k > 0
    bins = k[positive].view(np.uint32) >> BIN_SHIFT
    e = np.square(weight.reshape(-1)[positive], dtype=np.float64) * (1 << dims)
    counts = np.bincount(bins, minlength=BINS)
    energies = np.bincount(bins, weights=e, minlength=BINS)
    used = np.flatnonzero(counts)
    return used, counts[used], energies[used]


class Selector:
    """Keys, group counts and dropped energy for any (base level, threshold) at one chroma
    cut. Thresholds are searched over ``candidates``, the lower edges of the histogram bins
    that hold keys; a query costs O(levels) after one O(n) pass, with no sorted copy."""

    BIN_SHIFT = BIN_SHIFT
    BINS = BINS

    def __init__(
        self,
        norms: Norms,
        dims: int,
        chroma_cut: int = 0,
        forced: Sequence[NDArray[np.bool_]] | None = None,
        *,
        levels: int | None = None,
        below: NDArray[np.float32] | None = None,
        cumulate: bool = True,
    ) -> None:
        """``forced``: per parent level, groups kept at every threshold (module docstring).

        ``levels`` and ``below`` select the top of a tree (a tiled encode): ``norms`` hold
        node levels ``0 .. n-1`` of a tree of ``levels`` levels (default: ``n``), and
        ``below`` ``(*S[n-1])`` the keys of level ``n - 1``, computed in its tiles; the
        histograms then cover parent levels ``0 .. n-2``. ``cumulate=False``: the keys and
        histograms only (a tile's part, reduced elsewhere), no queries."""
        n = len(norms.full)
        h = n if levels is None else levels
        z = 1 << dims
        self.levels, self.dims, self.chroma_cut = h, dims, chroma_cut
        # chroma energy dropped whatever the cut, per level (the details beyond the extent)
        self.lost = [norms.short_energy(lv) if lv >= h - chroma_cut else 0.0 for lv in range(n)]
        # the heaviest node's chroma dropped by the cut, in group-weight units
        self.lost_weight = max(
            (
                float(norms.short[lv].max()) / math.sqrt(z)
                for lv in range(max(h - chroma_cut, 0), n)
                if norms.short[lv].size
            ),
            default=0.0,
        )
        self.key: list[NDArray[np.float32]] = [np.zeros(0, np.float32)] * n
        # per parent level, each group's own weight sqrt(E / Z) (its energy: Z * weight**2)
        weight: list[NDArray[np.float32]] = [np.zeros(0, np.float32)] * n
        last = below  # the keys of level n - 1 (None: the finest node level, keys 0)
        for lv in range(n - 2, -1, -1):
            child = norms.full[lv + 1]
            if lv + 1 < h - chroma_cut:
                child = np.hypot(child, norms.short[lv + 1])
            weight[lv] = group_weights(child, dims)
            own = weight[lv]
            if forced is not None:
                own = np.where(forced[lv], np.float32(F32_MAX), own)
            self.key[lv] = (
                own if below is None else np.maximum(own, _block_reduce(below, dims, np.max))
            )
            below = self.key[lv]
        if n:
            self.key[n - 1] = (
                np.zeros(norms.full[n - 1].shape, np.float32) if last is None else last
            )
        self.weight = weight
        self.histograms = [level_histogram(self.key[lv], weight[lv], dims) for lv in range(n - 1)]
        if cumulate:
            self._cumulate(self.histograms)

    def _cumulate(self, histograms: Sequence[tuple[NDArray, NDArray, NDArray]]) -> None:
        """Candidates and, per level, stored groups and dropped energy at each of them, from
        per-level sparse histograms ``(bins, counts, energies)`` (:func:`level_histogram`)."""
        counts = [np.bincount(b, weights=c, minlength=self.BINS) for b, c, _ in histograms]
        energies_hist = [np.bincount(b, weights=e, minlength=self.BINS) for b, _, e in histograms]
        used = np.flatnonzero(np.any(counts, axis=0)) if counts else np.zeros(0, np.int64)
        self.candidates: NDArray[np.float32] = (used.astype(np.uint32) << self.BIN_SHIFT).view(
            np.float32
        )
        # per level, threshold candidates[i] (i = 0..E, E meaning inf): stored groups and
        # dropped energy (groups of key 0 have no energy)
        self.stored_at = [
            np.concatenate([np.cumsum(c[::-1])[::-1][used], [0]]).astype(np.int64) for c in counts
        ]
        self.dropped_at = [
            np.concatenate([[0.0], np.cumsum(eh)])[np.concatenate([used, [self.BINS]])]
            for eh in energies_hist
        ]

    def _edge(self, threshold: float) -> int | None:
        """Index i with candidates[i] == threshold (E: nothing stored, as inf where no key
        reaches ``KEEP_EDGE``), or None for other values."""
        if threshold == 0:
            return 0
        t = keep_threshold(threshold)
        i = int(np.searchsorted(self.candidates, t))
        if i < self.candidates.size and self.candidates[i] == t:
            return i
        return self.candidates.size if float(t) == KEEP_EDGE else None

    def _stored_mask(self, level: int, threshold: float) -> NDArray[np.bool_]:
        k = self.key[level]
        return (k >= keep_threshold(threshold)) & (k > 0)

    def groups(self, base_levels: int, threshold: float) -> list[int]:
        """Stored groups for parents at levels ``base_levels .. h-2``."""
        i = self._edge(threshold)
        return [
            int(self.stored_at[lv][i])
            if i is not None
            else int(self._stored_mask(lv, threshold).sum())
            for lv in range(base_levels, self.levels - 1)
        ]

    def dropped(self, base_levels: int, threshold: float) -> float:
        """Squared error of what is not stored: unstored groups and chroma beyond its cut."""
        i = self._edge(threshold)
        total = sum(self.lost[base_levels:])
        for lv in range(base_levels, self.levels - 1):
            if i is not None:
                total += float(self.dropped_at[lv][i])
            else:
                dropped = self.weight[lv][~self._stored_mask(lv, threshold)]
                total += (1 << self.dims) * _sum_squares(dropped)
        return total
