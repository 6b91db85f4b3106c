"""Packing a cut of the pyramid into the breadth-first node arrays of the format.

Node arrays (one row per node, the same row in every node texture)::

    index:  0 .. Z-1        the zero group: Z = 2**n nodes, coefficients 0, pointer 0
            Z .. Z+R-1      the roots: one per texel of the base level b, in row-major
                            order of the base (no pointer leads to them)
            then level b+1, b+2, ... h-1: the stored groups of each level, each group the
                            2**n children of one parent, groups in the order of their parents

    pointer[i] = first child of node i (its children are pointer[i] + q), or 0 (the zero
                 group) when nothing below i is stored. Only nodes of levels < h-1 have a
                 pointer, so the index array is shorter than the coefficient arrays.

Within a level, children follow their parents, so each level is in Z-order of its stored
nodes and the levels b..d are a prefix of every array. ``pack_tree`` writes this layout;
:mod:`wavetex.encoder.decoder` reads it back without any of this module's state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.errors import TargetError
from wavetex.encoder.haar import child_offsets
from wavetex.encoder.selection import Pyramid, Significance

DEFAULT_MAX_WIDTH = 16384


@dataclass(frozen=True, kw_only=True)
class Layout:
    """Node counts and texture sizes of a tree, known before it is packed."""

    dims: int
    coefficients: int  # K per node
    level_nodes: tuple[tuple[int, int], ...]  # [start, end) per node level b..h-1
    width: int

    @property
    def zero_nodes(self) -> int:
        return 1 << self.dims

    @property
    def node_count(self) -> int:
        return self.level_nodes[-1][1] if self.level_nodes else self.zero_nodes

    @property
    def inner_node_count(self) -> int:
        """Nodes that carry a pointer: all but the last node level."""
        return self.level_nodes[-1][0] if self.level_nodes else self.zero_nodes

    @property
    def height(self) -> int:
        return -(-self.node_count // self.width)

    @property
    def index_height(self) -> int:
        return -(-self.inner_node_count // self.width)


def plan_layout(
    dims: int, coefficients: int, roots: int, groups: list[int], max_width: int
) -> Layout:
    """Layout for ``roots`` root nodes and ``groups[i]`` stored groups under level b+i.

    ``roots == 0`` is the tree of a dataset held whole in its base texture (b = h).
    """
    z = 1 << dims
    starts = [z]
    counts = ([roots] if roots else []) + [z * g for g in groups]
    level_nodes = []
    for c in counts:
        level_nodes.append((starts[-1], starts[-1] + c))
        starts.append(starts[-1] + c)
    total = starts[-1]
    width = min(max_width, 1 << max(0, math.ceil(math.log2(math.sqrt(total)))))
    if -(-total // width) > max_width:
        raise TargetError(
            f"{total} nodes do not fit a {max_width}x{max_width} texture: "
            "compress harder or raise the maximum texture width"
        )
    return Layout(dims=dims, coefficients=coefficients, level_nodes=tuple(level_nodes), width=width)


@dataclass(frozen=True, kw_only=True)
class Tree:
    """Packed, unquantized node arrays.

    coeffs  : (node_count, K) float32, coefficient k = c * (2**n - 1) + (j - 1)
    pointer : (inner_node_count,) uint32
    """

    layout: Layout
    coeffs: NDArray[np.float32]
    pointer: NDArray[np.uint32]


def pack_tree(
    pyr: Pyramid, sig: Significance, base_levels: int, threshold: float, max_width: int
) -> Tree:
    """Lay out the groups selected by ``threshold`` below base level ``base_levels``."""
    dims, h = pyr.dims, pyr.levels
    z = 1 << dims
    k_count = ((1 << dims) - 1) * pyr.channels
    offsets = child_offsets(dims)
    t = np.float32(threshold)

    coeff_parts = [np.zeros((z, k_count), np.float32)]
    pointer_parts = [np.zeros(z, np.uint32)]
    groups: list[int] = []
    pos = np.arange(math.prod(pyr.level_shape(base_levels)), dtype=np.int64)
    start = z
    for level in range(base_levels, h):
        valid = pos >= 0
        flat = np.where(valid, pos, 0)
        c = pyr.details[level].reshape(-1, k_count)[flat]
        c[~valid] = 0
        coeff_parts.append(c)
        start += pos.size
        if level == h - 1:
            break
        g = sig.key[level].reshape(-1)[flat]
        stored = valid & (g >= t) & (g > 0)
        n_stored = int(stored.sum())
        groups.append(n_stored)
        ptr = np.zeros(pos.size, np.uint32)
        ptr[stored] = start + z * np.arange(n_stored, dtype=np.int64)
        pointer_parts.append(ptr)
        parent = np.stack(np.unravel_index(pos[stored], pyr.level_shape(level)), axis=-1)
        child = 2 * parent[:, None, :] + offsets[None, :, :]
        child_shape = np.array(pyr.level_shape(level + 1))
        inside = np.all(child < child_shape, axis=-1)
        child_flat = np.ravel_multi_index(
            tuple(np.minimum(child, child_shape - 1).reshape(-1, dims).T), tuple(child_shape)
        )
        pos = np.where(inside.reshape(-1), child_flat, -1)

    roots = math.prod(pyr.level_shape(base_levels)) if base_levels < h else 0
    layout = plan_layout(dims, k_count, roots, groups, max_width)
    coeffs = np.concatenate(coeff_parts)
    pointer = np.concatenate(pointer_parts)[: layout.inner_node_count]
    assert coeffs.shape[0] == layout.node_count
    return Tree(layout=layout, coeffs=coeffs, pointer=pointer)
