"""Nodata: samples that carry no value (SRTM voids, NaN/Inf, an explicit ``--nodata V``).

They do not count in the error or in the data's range, and they should cost no bytes. So
before the transform they are filled from their surroundings by pull-push on the Haar
pyramid's own blocks:

- pull: level by level towards the root, a block's value is the mean of its valid
  children (``(2,)*n`` blocks of the edge-replicated level, as :mod:`wavetex.encoder.haar`
  pads), and a block is valid when any child is;
- push: from the root down, an invalid texel takes the (filled) value of its parent.

An all-void block then holds one constant, so all of its details are zero and the tree
stores nothing below it; a block with some valid children keeps their mean, so the fill
adds no detail above the finest level it touches.

``fill_nodata`` is used by the encoder; :func:`valid_mask` is what every reader of a
source with nodata uses to tell the samples that count.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


def valid_mask(data: NDArray, nodata: float | None) -> NDArray[np.bool_]:
    """``(*shape,)`` bool: the samples of ``data`` ``(*shape, C)`` that count: finite in every
    channel and, when ``nodata`` is given, not equal to it in every channel."""
    valid = np.ones(data.shape[:-1], bool)
    if np.issubdtype(data.dtype, np.floating):
        valid &= np.isfinite(data).all(axis=-1)
    if nodata is not None:
        if np.issubdtype(data.dtype, np.integer):
            info = np.iinfo(data.dtype)
            if not (info.min <= nodata <= info.max and float(nodata).is_integer()):
                return valid  # no sample of this type can equal it (-1 is not 255 in uint8)
        valid &= ~(data == np.asarray(nodata).astype(data.dtype)).all(axis=-1)
    return valid


def _pad_even(a: NDArray, dims: int) -> NDArray:
    """Extend each spatial axis to even size by repeating its last slice (as haar pads)."""
    pad = [(0, a.shape[i] % 2) for i in range(dims)] + [(0, 0)] * (a.ndim - dims)
    return np.pad(a, pad, mode="edge") if any(p[1] for p in pad) else a


def _block_sum(a: NDArray, dims: int) -> NDArray:
    """Sum over ``(2,)*dims`` blocks of an even-sized ``a`` ``(*S, ...)``."""
    shape = []
    for i in range(dims):
        shape += [a.shape[i] // 2, 2]
    blocks = a.reshape(*shape, *a.shape[dims:])
    return blocks.sum(axis=tuple(range(1, 2 * dims, 2)))


def pull(
    values: NDArray[np.float32], valid: NDArray[np.bool_], steps: int | None = None
) -> tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]:
    """The pull of :func:`fill_nodata`: per level, finest first, ``(sums, counts)``, the sum
    of the valid values ``(*S, C)`` and their count ``(*S)`` (float64), each level the
    block sums of the edge-padded level below; ``steps`` levels above the finest (default:
    until one texel). A tile of ``2**steps`` texels per axis (its first texel a multiple of
    that) pulls to the same sums as its part of the whole (:mod:`wavetex.encoder.tiled`)."""
    sums = np.where(valid[..., None], values, 0).astype(np.float64)
    return pull_sums(sums, valid.astype(np.float64), steps)


def pull_sums(
    sums: NDArray[np.float64], counts: NDArray[np.float64], steps: int | None = None
) -> tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]:
    """:func:`pull` from a level's ``sums`` ``(*S, C)`` and ``counts`` ``(*S)`` (the tiles'
    roots, whose pull goes on above them)."""
    dims = counts.ndim
    out, n = [sums], [counts]
    while max(n[-1].shape, default=1) > 1 if steps is None else len(out) <= steps:
        out.append(_block_sum(_pad_even(out[-1], dims), dims))
        n.append(_block_sum(_pad_even(n[-1], dims), dims))
    return out, n


def push(
    sums: list[NDArray[np.float64]],
    counts: list[NDArray[np.float64]],
    top: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """The push of :func:`fill_nodata` over a :func:`pull`: coarsest to finest, each texel
    the mean of its valid samples, or its parent's filled value where it has none; ``top``
    the filled values of the coarsest level (default: its means), when the pull stopped
    below the root (a tile's, whose root value comes from the pull of the tiles' roots)."""
    dims = counts[0].ndim
    filled = sums[-1] / np.maximum(counts[-1], 1)[..., None] if top is None else top
    for s, c in zip(reversed(sums[:-1]), reversed(counts[:-1]), strict=True):
        parent = filled
        for axis in range(dims):
            parent = np.repeat(parent, 2, axis=axis)
        parent = parent[tuple(slice(0, n) for n in c.shape)]
        mean = s / np.maximum(c, 1)[..., None]
        filled = np.where((c > 0)[..., None], mean, parent)
    return filled


def fill_nodata(values: NDArray[np.float32], valid: NDArray[np.bool_]) -> NDArray[np.float32]:
    """Pull-push fill (module docstring) of ``values`` ``(*shape, C)`` float32 where ``valid``
    ``(*shape,)`` is false; valid samples are returned unchanged. All invalid: zeros."""
    if valid.all():
        return values
    if not valid.any():
        return np.zeros_like(values)
    filled = push(*pull(values, valid))
    out = values.copy()
    out[~valid] = filled[~valid].astype(np.float32)
    return out


def void_fraction(valid: NDArray[np.bool_]) -> float:
    """Share of the samples that do not count."""
    return 1.0 - float(np.count_nonzero(valid)) / max(math.prod(valid.shape), 1)
