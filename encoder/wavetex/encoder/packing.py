"""Packing the encoder's cut of the pyramid into the node arrays of the format.

:func:`pack_tree` lays the groups a :class:`~wavetex.encoder.selection.Selector` keeps
out in the node rows of :mod:`wavetex.encoder.tree` (zero group, roots, then the stored
groups of each level in the order of their parents); the decoders read that layout back
from the container alone, with none of this module's state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.haar import child_positions
from wavetex.encoder.selection import Pyramid, Selector, keep_threshold
from wavetex.encoder.tree import Layout, plan_layout


@dataclass(frozen=True, kw_only=True)
class Tree:
    """Packed, unquantized node arrays.

    coeffs       : (node_count, K) float32, coefficient k = c * (2**n - 1) + (j - 1)
    has_children : (inner_node_count,) bool
    """

    layout: Layout
    coeffs: NDArray[np.float32]
    has_children: NDArray[np.bool_]


@dataclass(frozen=True, kw_only=True)
class Cut:
    """The nodes of levels ``first .. first + len(coeffs) - 1`` of a cut, in tree order.

    coeffs : per level, (n_l, K) float32 (zero for a padding child)
    stored : per level but the finest node level, (n_l,) bool: the node's group is stored
    counts : per level, (roots,) int64: nodes of the level under each starting node
    below  : flat positions at the level after the last (-1: a padding child), in order
    """

    coeffs: list[NDArray[np.float32]]
    stored: list[NDArray[np.bool_]]
    counts: list[NDArray[np.int64]]
    below: NDArray[np.int64]


def cut_levels(
    pyr: Pyramid,
    key: list[NDArray[np.float32]],
    levels: range,
    positions: NDArray[np.int64],
    threshold: float,
    finest: int | None = None,
) -> Cut:
    """Walk the cut by ``threshold`` down node ``levels`` of ``pyr`` from the nodes at flat
    ``positions`` of the first level (row-major roots, or a tile's place in its parent's
    order): children follow their parents, so each level comes out in tree order. The
    finest node level (``pyr.levels - 1``, or ``finest`` when ``pyr`` is the top of a
    deeper tree) has no stored flags."""
    dims = pyr.dims
    h = pyr.levels if finest is None else finest + 1
    k_count = ((1 << dims) - 1) * pyr.channels
    t = keep_threshold(threshold)
    out = Cut(coeffs=[], stored=[], counts=[], below=np.zeros(0, np.int64))
    pos = positions
    root = np.arange(pos.size, dtype=np.int64)
    for level in levels:
        valid = pos >= 0
        flat = np.where(valid, pos, 0)
        c = pyr.details[level].reshape(-1, k_count)[flat]
        c[~valid] = 0
        out.coeffs.append(c)
        out.counts.append(np.bincount(root, minlength=positions.size))
        if level == h - 1:
            return out
        g = key[level].reshape(-1)[flat]
        stored = valid & (g >= t) & (g > 0)
        out.stored.append(stored)
        shape = pyr.level_shape(level)
        pos = child_positions(pos[stored], shape, pyr.level_shape(level + 1)).reshape(-1)
        root = np.repeat(root[stored], 1 << dims)
    return replace(out, below=pos)


def pack_tree(
    pyr: Pyramid, selector: Selector, base_levels: int, threshold: float, max_width: int
) -> Tree:
    """Lay out the groups selected by ``threshold`` below base level ``base_levels``."""
    dims, h = pyr.dims, pyr.levels
    z = 1 << dims
    k_count = ((1 << dims) - 1) * pyr.channels
    roots = math.prod(pyr.level_shape(base_levels)) if base_levels < h else 0
    cut = cut_levels(
        pyr, selector.key, range(base_levels, h), np.arange(roots, dtype=np.int64), threshold
    )
    return tree_from_parts(
        dims,
        roots,
        [np.zeros((z, k_count), np.float32), *cut.coeffs],
        [np.zeros(z, bool), *cut.stored],
        max_width,
    )


def tree_from_parts(
    dims: int,
    roots: int,
    coeffs: list[NDArray[np.float32]],
    stored: list[NDArray[np.bool_]],
    max_width: int,
) -> Tree:
    """The :class:`Tree` of the zero group and the node levels in order (``coeffs``), with
    the stored flags of the zero group and of every level but the finest (``stored``)."""
    layout = plan_layout(dims, roots, [int(s.sum()) for s in stored[1:]], max_width)
    has_children = np.concatenate(stored)[: layout.inner_node_count]
    tree_coeffs = np.concatenate(coeffs)
    assert tree_coeffs.shape[0] == layout.node_count
    return Tree(layout=layout, coeffs=tree_coeffs, has_children=has_children)


def pack_nibbles(q: NDArray[np.generic], width: int) -> NDArray[np.uint8]:
    """Format version 5: the fine rows ``q`` ``(n, comps)`` (integers in [-7, 7], row 0 =
    ``fine_start``) as a fine blob ``(height, width, comps)`` uint8: row ``j`` in texel
    ``j >> 1``, the low nibble for even ``j``, the high one for odd ``j``, two's
    complement; the texture padded with zeros to whole rows (at least one)."""
    n, comps = q.shape
    texels = -(-n // 2)
    height = max(-(-texels // width), 1)
    nibbles = np.zeros((2 * texels, comps), np.uint8)
    nibbles[:n] = (np.asarray(q).astype(np.int16) & 0xF).astype(np.uint8)
    out = np.zeros((height * width, comps), np.uint8)
    out[:texels] = nibbles[0::2] | (nibbles[1::2] << 4)
    return out.reshape(height, width, comps)
