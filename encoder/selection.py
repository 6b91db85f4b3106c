"""Which coefficients to keep: the pyramid, node significance, and the tree-consistent cut.

Decisions use orthonormal magnitudes: a detail ``d`` of a node at level ``L`` adds
``d**2 * V`` to the squared L2 error when dropped, ``V`` the number of valid finest
samples under the node (the basis functions are orthogonal, so for nodes inside the data
this is exact; nodes straddling the padded boundary use their valid volume). The
*significance* of a node is ``max_k |d_k| * sqrt(V / 2**n)``: in data units, so a
threshold ``T`` drops what a finest-level detail of magnitude ``T`` would weigh.

The unit of selection is a *group*: the ``2**n`` children of a node, which are stored
together or not at all. ``G[L][p]`` is the largest significance anywhere below node
``p`` of level ``L``; the group under ``p`` is stored iff ``G[L][p] >= T`` and
``G[L][p] > 0``. Because ``G`` of a parent is at least ``G`` of its children, every
threshold gives a consistent tree (a kept node keeps its ancestors), and lowering ``T``
only adds groups: byte cost and error are monotone in ``T``, so targets are met by
bisection over the sorted ``G`` values.
"""

from __future__ import annotations

from collections.abc import Callable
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
class Significance:
    """Per node level ``L < h``: ``key[L]`` = ``G[L]`` (shape ``S[L]``) and ``energy[L]``,
    the squared error of dropping the group under each node (its children's details)."""

    key: list[NDArray[np.float32]]
    energy: list[NDArray[np.float64]]
    node_energy: list[NDArray[np.float64]]


def measure_significance(pyr: Pyramid) -> Significance:
    """Compute ``G`` and group energies bottom-up over the pyramid."""
    dims = pyr.dims
    h = pyr.levels
    key: list[NDArray[np.float32]] = [np.zeros(0, np.float32)] * h
    energy: list[NDArray[np.float64]] = [np.zeros(0)] * h
    node_energy: list[NDArray[np.float64]] = [np.zeros(0)] * h
    below: NDArray[np.float32] | None = None  # K[L+1]: max of own and subtree significance
    for level in range(h - 1, -1, -1):
        d = pyr.details[level]
        vol = valid_volume(pyr.shape, h, level)
        sig = (np.abs(d).max(axis=-1) * np.sqrt(vol / (1 << dims))).astype(np.float32)
        node_energy[level] = np.square(d, dtype=np.float64).sum(axis=-1) * vol
        if below is None:
            key[level] = np.zeros(sig.shape, np.float32)  # the finest nodes have no children
        else:
            key[level] = _block_reduce(below, dims, np.max)
            energy[level] = _block_reduce(node_energy[level + 1], dims, np.sum)
        below = np.maximum(sig, key[level])
    return Significance(key=key, energy=energy, node_energy=node_energy)


@dataclass(frozen=True, kw_only=True)
class Cut:
    """A selection: base level ``b`` and threshold ``T``, with its predicted cost."""

    base_levels: int
    threshold: float
    groups: list[int]  # stored groups per parent level b..h-2
    predicted_sq_error: float  # squared L2 error of what was dropped, before quantization


class Selector:
    """Counts groups and dropped energy for any (base level, threshold) in O(levels log n)."""

    def __init__(self, sig: Significance, levels: int) -> None:
        self.levels = levels
        self.sorted_key: list[NDArray[np.float32]] = []
        self.cum_energy: list[NDArray[np.float64]] = []
        for level in range(levels - 1):
            k = sig.key[level].reshape(-1)
            order = np.argsort(k, kind="stable")
            self.sorted_key.append(k[order])
            self.cum_energy.append(
                np.concatenate([[0.0], np.cumsum(sig.energy[level].reshape(-1)[order])])
            )

    def groups(self, base_levels: int, threshold: float) -> list[int]:
        """Stored groups for parents at levels ``base_levels .. h-2``."""
        t = np.float32(threshold)
        out = []
        for level in range(base_levels, self.levels - 1):
            k = self.sorted_key[level]
            lo = np.searchsorted(k, t, side="left") if t > 0 else np.searchsorted(k, 0, "right")
            out.append(int(k.size - lo))
        return out

    def dropped(self, base_levels: int, threshold: float) -> float:
        """Squared L2 error of the groups not stored (coefficients of kept nodes are exact)."""
        t = np.float32(threshold)
        total = 0.0
        for level in range(base_levels, self.levels - 1):
            k = self.sorted_key[level]
            lo = np.searchsorted(k, t, side="left") if t > 0 else np.searchsorted(k, 0, "right")
            total += float(self.cum_energy[level][lo])
        return total

    def candidates(self, base_levels: int) -> NDArray[np.float32]:
        """Every distinct positive key at levels >= ``base_levels``, ascending."""
        keys = [k[k > 0] for k in self.sorted_key[base_levels:]]
        return np.unique(np.concatenate(keys)) if keys else np.zeros(0, np.float32)

    def cut(self, base_levels: int, threshold: float) -> Cut:
        return Cut(
            base_levels=base_levels,
            threshold=float(threshold),
            groups=self.groups(base_levels, threshold),
            predicted_sq_error=self.dropped(base_levels, threshold),
        )
