"""Packing a cut of the pyramid into the breadth-first node arrays of the format.

Node rows (one row per node, the same row in every coefficient texture)::

    0 .. Z-1        the zero group: Z = 2**n nodes, coefficients 0, no children
    Z .. Z+R-1      the roots: one per texel of the base level b, in row-major order
    then            the stored groups of levels b+1, ..., h-1, each group the 2**n children
                    of one parent, groups in the order of their parents

Children are found by rank, not stored as pointers: ``has_children[i]`` marks the inner
nodes (levels < h-1) with a stored group, and because groups follow their parents in
order across all levels, the first child of node ``i`` is::

    Z + R + Z * (number of nodes j < i with has_children[j])

or the zero group (row 0) when ``has_children[i]`` is false. Within a level, children
follow their parents, so each level is in Z-order of its stored nodes, and levels b..d
are a prefix of every array. ``pack_tree`` writes this layout;
:mod:`wavetex.encoder.decoder` reads it back without any of this module's state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.errors import TargetError
from wavetex.encoder.haar import child_positions
from wavetex.encoder.selection import Pyramid, Selector

DEFAULT_MAX_WIDTH = 16384
WORD_BITS = 32


def texture_width(texels: int, max_width: int) -> int:
    """Power-of-two width for ``texels`` texels: about square, at most ``max_width``."""
    width = min(max_width, 1 << max(0, math.ceil(math.log2(math.sqrt(max(texels, 1))))))
    if -(-texels // width) > max_width:
        raise TargetError(
            f"{texels} texels do not fit a {max_width}x{max_width} texture: "
            "compress harder or raise the maximum texture width"
        )
    return width


@dataclass(frozen=True, kw_only=True)
class Layout:
    """Node counts and texture sizes of a tree, known before it is packed."""

    dims: int
    level_nodes: tuple[tuple[int, int], ...]  # [start, end) per node level b..h-1
    width: int  # of the coefficient textures
    children_width: int  # of the children texture

    @property
    def zero_nodes(self) -> int:
        return 1 << self.dims

    @property
    def node_count(self) -> int:
        return self.level_nodes[-1][1] if self.level_nodes else self.zero_nodes

    @property
    def inner_node_count(self) -> int:
        """Nodes that may have children: all but the last node level."""
        return self.level_nodes[-1][0] if self.level_nodes else self.zero_nodes

    @property
    def children_words(self) -> int:
        return -(-self.inner_node_count // WORD_BITS)

    def nodes_through(self, levels: int) -> int:
        """Rows of node levels b .. b+levels-1 (with the zero group): a prefix."""
        return self.level_nodes[levels - 1][1] if levels > 0 else self.zero_nodes

    def rows(self, nodes: int) -> int:
        return -(-nodes // self.width)


def plan_layout(dims: int, roots: int, groups: list[int], max_width: int) -> Layout:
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
    inner = level_nodes[-1][0] if level_nodes else z
    return Layout(
        dims=dims,
        level_nodes=tuple(level_nodes),
        width=texture_width(starts[-1], max_width),
        children_width=texture_width(-(-inner // WORD_BITS), max_width),
    )


@dataclass(frozen=True, kw_only=True)
class Tree:
    """Packed, unquantized node arrays.

    coeffs       : (node_count, K) float32, coefficient k = c * (2**n - 1) + (j - 1)
    has_children : (inner_node_count,) bool
    """

    layout: Layout
    coeffs: NDArray[np.float32]
    has_children: NDArray[np.bool_]


def pack_tree(
    pyr: Pyramid, selector: Selector, base_levels: int, threshold: float, max_width: int
) -> Tree:
    """Lay out the groups selected by ``threshold`` below base level ``base_levels``."""
    dims, h = pyr.dims, pyr.levels
    z = 1 << dims
    k_count = ((1 << dims) - 1) * pyr.channels
    t = np.float32(threshold)

    coeff_parts = [np.zeros((z, k_count), np.float32)]
    child_parts = [np.zeros(z, bool)]
    groups: list[int] = []
    pos = np.arange(math.prod(pyr.level_shape(base_levels)), dtype=np.int64)
    for level in range(base_levels, h):
        valid = pos >= 0
        flat = np.where(valid, pos, 0)
        c = pyr.details[level].reshape(-1, k_count)[flat]
        c[~valid] = 0
        coeff_parts.append(c)
        if level == h - 1:
            break
        g = selector.key[level].reshape(-1)[flat]
        stored = valid & (g >= t) & (g > 0)
        groups.append(int(stored.sum()))
        child_parts.append(stored)
        shape = pyr.level_shape(level)
        pos = child_positions(pos[stored], shape, pyr.level_shape(level + 1)).reshape(-1)

    roots = math.prod(pyr.level_shape(base_levels)) if base_levels < h else 0
    layout = plan_layout(dims, roots, groups, max_width)
    coeffs = np.concatenate(coeff_parts)
    has_children = np.concatenate(child_parts)[: layout.inner_node_count]
    assert coeffs.shape[0] == layout.node_count
    return Tree(layout=layout, coeffs=coeffs, has_children=has_children)


def children_words(has_children: NDArray[np.bool_], words: int) -> NDArray[np.uint32]:
    """``(words, 2)`` uint32: per 32 nodes, the child mask (bit b = node 32w+b) and the
    rank (how many nodes before 32w have children)."""
    bits = np.zeros(words * WORD_BITS, bool)
    bits[: has_children.size] = has_children
    mask = np.packbits(bits.reshape(words, WORD_BITS), axis=1, bitorder="little")
    mask = mask.view("<u4").reshape(words)
    counts = bits.reshape(words, WORD_BITS).sum(axis=1, dtype=np.int64)
    rank = np.concatenate([[0], np.cumsum(counts)[:-1]]) if words else np.zeros(0, np.int64)
    return np.stack([mask, rank.astype(np.uint32)], axis=1)
