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

Channel classes: *full* channels keep details down to the finest level; *short* channels
(opponent-color chroma) stop ``chroma_cut`` levels earlier, their finer details always dropped.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.haar import forward_level, level_count, level_shape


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
) -> Pyramid:
    """Transform ``data`` ``(*shape, C)`` down to one texel per axis; ``convert`` maps bands
    of ``data`` to the float32 values to transform, so no float32 copy of it is made."""
    shape = data.shape[:-1]
    levels = level_count(shape)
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


def valid_volume(shape: tuple[int, ...], levels: int, level: int) -> NDArray[np.float64]:
    """``S[level]`` float64: how many valid finest samples each node of ``level`` covers."""
    size = 1 << (levels - level)
    vol = np.ones((), dtype=np.float64)
    for s, n in zip(shape, level_shape(shape, levels, level), strict=True):
        lo = np.arange(n, dtype=np.int64) * size
        vol = np.multiply.outer(vol, np.minimum(lo + size, s) - lo)
    return vol


def _block_reduce(x: NDArray, dims: int, op: Callable) -> NDArray:
    """Reduce each 2x..x2 block of ``x`` ``(*S)`` with ``op`` (zero-padded to even)."""
    widths = [(0, s & 1) for s in x.shape]
    x = np.pad(x, widths) if any(w for _, w in widths) else x
    x = x.reshape([v for s in x.shape for v in (s // 2, 2)])
    return op(x, axis=tuple(2 * i + 1 for i in range(dims)))


@dataclass(frozen=True, kw_only=True)
class Energies:
    """Per node level ``L < h``: the weighted energy of each node's details, ``(*S[L])``
    float32, split into the full-extent and the short-extent (chroma) channels."""

    full: list[NDArray[np.float32]]
    short: list[NDArray[np.float32]]


def measure_energies(
    pyr: Pyramid, weights: Sequence[float], short_channels: Sequence[int] = ()
) -> Energies:
    """Node energies: ``sum_k w_c(k) * d_k**2 * V`` over the full and the short channels."""
    d_per = (1 << pyr.dims) - 1
    w = np.asarray(weights, np.float32)
    short = np.zeros(pyr.channels, bool)
    short[list(short_channels)] = True
    full_e, short_e = [], []
    for level in range(pyr.levels):
        d = pyr.details[level]
        per_channel = np.einsum("...cd,...cd->...c", *(d.reshape(*d.shape[:-1], -1, d_per),) * 2)
        vol = valid_volume(pyr.shape, pyr.levels, level).astype(np.float32)
        full_e.append(per_channel[..., ~short] @ w[~short] * vol)
        short_e.append(
            per_channel[..., short] @ w[short] * vol if short.any() else np.zeros_like(vol)
        )
    return Energies(full=full_e, short=short_e)


class Selector:
    """Keys, group counts and dropped energy for any (base level, threshold) at one chroma
    cut. Thresholds are searched over ``candidates``, the lower edges of the histogram bins
    that hold keys; a query costs O(levels) after one O(n) pass, with no sorted copy."""

    BIN_SHIFT = 15
    BINS = (0x7F800000 >> BIN_SHIFT) + 1  # positive finite float32 bit patterns

    def __init__(self, energies: Energies, dims: int, chroma_cut: int = 0) -> None:
        h = len(energies.full)
        self.levels, self.dims, self.chroma_cut = h, dims, chroma_cut
        # chroma energy dropped whatever the cut, per level (the details beyond the extent)
        self.lost = [
            float(energies.short[lv].sum(dtype=np.float64)) if lv >= h - chroma_cut else 0.0
            for lv in range(h)
        ]
        # the heaviest node's chroma dropped by the cut, in group-weight units
        self.lost_weight = max(
            (
                float(np.sqrt(energies.short[lv].max() / (1 << dims)))
                for lv in range(max(h - chroma_cut, 0), h)
                if energies.short[lv].size
            ),
            default=0.0,
        )
        self.key: list[NDArray[np.float32]] = [np.zeros(0, np.float32)] * h
        group_energy: list[NDArray[np.float32]] = [np.zeros(0, np.float32)] * h
        below: NDArray[np.float32] | None = None
        for lv in range(h - 2, -1, -1):
            child_e = energies.full[lv + 1]
            if lv + 1 < h - chroma_cut:
                child_e = child_e + energies.short[lv + 1]
            group_energy[lv] = _block_reduce(child_e, dims, np.sum)
            own = np.sqrt(group_energy[lv] / np.float32(1 << dims))
            self.key[lv] = (
                own if below is None else np.maximum(own, _block_reduce(below, dims, np.max))
            )
            below = self.key[lv]
        if h:
            self.key[h - 1] = np.zeros(energies.full[h - 1].shape, np.float32)
        self.group_energy = group_energy
        # Histograms over the bit patterns of the float32 keys (monotone for positive
        # floats): bin = bits >> BIN_SHIFT, a relative resolution of 2**-8. A threshold
        # at a bin's lowest float stores exactly the keys of that bin and above, so counts
        # are exact; histograms of separate parts of a tree simply add up.
        counts, energies_hist = [], []
        for lv in range(h - 1):
            k = self.key[lv].reshape(-1)
            e = group_energy[lv].reshape(-1)
            positive = k > 0
            bins = k[positive].view(np.uint32) >> self.BIN_SHIFT
            counts.append(np.bincount(bins, minlength=self.BINS))
            energies_hist.append(np.bincount(bins, weights=e[positive], minlength=self.BINS))
        used = np.flatnonzero(np.any(counts, axis=0)) if counts else np.zeros(0, np.int64)
        self.candidates: NDArray[np.float32] = (used.astype(np.uint32) << self.BIN_SHIFT).view(
            np.float32
        )
        # per level, threshold candidates[i] (i = 0..E, E meaning inf): stored groups and
        # dropped energy (groups of key 0 have no energy)
        self.stored_at = [np.concatenate([np.cumsum(c[::-1])[::-1][used], [0]]) for c in counts]
        self.dropped_at = [
            np.concatenate([[0.0], np.cumsum(eh)])[np.concatenate([used, [self.BINS]])]
            for eh in energies_hist
        ]

    def _edge(self, threshold: float) -> int | None:
        """Index i with candidates[i] == threshold (E for inf), or None for other values."""
        if threshold == math.inf:
            return self.candidates.size
        if threshold == 0:
            return 0
        i = int(np.searchsorted(self.candidates, np.float32(threshold)))
        exact = i < self.candidates.size and self.candidates[i] == np.float32(threshold)
        return i if exact else None

    def _stored_mask(self, level: int, threshold: float) -> NDArray[np.bool_]:
        k = self.key[level]
        return (k >= np.float32(threshold)) & (k > 0)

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
                mask = ~self._stored_mask(lv, threshold)
                total += float(self.group_energy[lv][mask].sum(dtype=np.float64))
        return total
