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

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.haar import forward_level, level_count, level_shape


@dataclass(frozen=True, kw_only=True)
class Pyramid:
    """The full transform of a dataset.

    averages : list of ``h + 1`` arrays, ``averages[L]`` is ``(*S[L], C)`` float32
    details  : list of ``h`` arrays, ``details[L]`` is ``(*S[L], K)`` float32
    """

    shape: tuple[int, ...]
    channels: int
    levels: int
    averages: list[NDArray[np.float32]]
    details: list[NDArray[np.float32]]

    @property
    def dims(self) -> int:
        return len(self.shape)

    def level_shape(self, level: int) -> tuple[int, ...]:
        return level_shape(self.shape, self.levels, level)


def build_pyramid(
    data: NDArray[np.float32], progress: Callable[[float], None] | None = None
) -> Pyramid:
    """Transform ``data`` ``(*shape, C)`` float32 down to one texel per axis."""
    shape = data.shape[:-1]
    levels = level_count(shape)
    averages: list[NDArray[np.float32]] = [data]
    details: list[NDArray[np.float32]] = []
    for step in range(levels):
        a, d = forward_level(averages[0])
        averages.insert(0, a)
        details.insert(0, d)
        if progress:
            progress((step + 1) / max(levels, 1))
    return Pyramid(
        shape=shape, channels=data.shape[-1], levels=levels, averages=averages, details=details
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
    w = np.repeat(np.asarray(weights, np.float32), d_per)
    short = np.zeros(pyr.channels * d_per, bool)
    for c in short_channels:
        short[c * d_per : (c + 1) * d_per] = True
    full_e, short_e = [], []
    for level in range(pyr.levels):
        sq = np.square(pyr.details[level]) * w
        vol = valid_volume(pyr.shape, pyr.levels, level).astype(np.float32)
        full_e.append(sq[..., ~short].sum(axis=-1) * vol)
        short_e.append(sq[..., short].sum(axis=-1) * vol if short.any() else np.zeros_like(vol))
    return Energies(full=full_e, short=short_e)


class Selector:
    """Keys, group counts and dropped energy for any (base level, threshold) at one chroma
    cut, each query in O(levels log n)."""

    def __init__(self, energies: Energies, dims: int, chroma_cut: int = 0) -> None:
        h = len(energies.full)
        self.levels, self.dims, self.chroma_cut = h, dims, chroma_cut
        node_e = [
            energies.full[lv] + (energies.short[lv] if lv < h - chroma_cut else 0)
            for lv in range(h)
        ]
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
        self.sorted_key: list[NDArray[np.float32]] = []
        self.cum_energy: list[NDArray[np.float64]] = []
        below: NDArray[np.float32] | None = None
        for lv in range(h - 2, -1, -1):
            group_e = _block_reduce(node_e[lv + 1], dims, np.sum)
            own = np.sqrt(group_e / np.float32(1 << dims)).astype(np.float32)
            self.key[lv] = (
                own if below is None else np.maximum(own, _block_reduce(below, dims, np.max))
            )
            below = self.key[lv]
            k = self.key[lv].reshape(-1)
            order = np.argsort(k, kind="stable")
            self.sorted_key.insert(0, k[order])
            cum = np.cumsum(group_e.reshape(-1)[order], dtype=np.float64)
            self.cum_energy.insert(0, np.concatenate([[0.0], cum]))
        if h:
            self.key[h - 1] = np.zeros(energies.full[h - 1].shape, np.float32)

    def _first_stored(self, level: int, threshold: float) -> int:
        k = self.sorted_key[level]
        t = np.float32(threshold)
        return int(np.searchsorted(k, t, "left") if t > 0 else np.searchsorted(k, 0, "right"))

    def groups(self, base_levels: int, threshold: float) -> list[int]:
        """Stored groups for parents at levels ``base_levels .. h-2``."""
        return [
            self.sorted_key[lv].size - self._first_stored(lv, threshold)
            for lv in range(base_levels, self.levels - 1)
        ]

    def dropped(self, base_levels: int, threshold: float) -> float:
        """Squared error of what is not stored: unstored groups and chroma beyond its cut."""
        total = sum(self.lost[base_levels:])
        for lv in range(base_levels, self.levels - 1):
            total += float(self.cum_energy[lv][self._first_stored(lv, threshold)])
        return total

    def candidates(self, base_levels: int) -> NDArray[np.float32]:
        """Every distinct positive key at levels >= ``base_levels``, ascending."""
        keys = [k[k > 0] for k in self.sorted_key[base_levels:]]
        return np.unique(np.concatenate(keys)) if keys else np.zeros(0, np.float32)
