"""The node layout of the format: node rows, child words, and their ranges.

Node rows (one row per node, the same row in every coefficient texture)::

    0 .. Z-1        the zero group: Z = 2**n nodes, coefficients 0, no children
    Z .. Z+R-1      the roots: one per texel of the base level b, in row-major order
    then            the stored groups of levels b+1, ..., h-1, each group the 2**n children
                    of one parent, groups in the order of their parents

Children are found by rank, not stored as pointers: ``has_children[i]`` marks the inner
nodes (levels < h-1) with a stored group, and because groups follow their parents in
order across all levels, the first child of node ``i`` is::

    first_group + Z * (number of nodes j < i with has_children[j]),   first_group = Z + R

or the zero group (row 0) when ``has_children[i]`` is false (:func:`first_group`). The
bits are packed in child words of ``WORD_BITS`` nodes (:func:`children_words`)::

    word w = (mask, rank):  mask bit b = node WORD_BITS*w + b,  rank = set bits before word w

Within a level, children follow their parents, so each level is in Z-order of its stored
nodes, and levels b..d are a prefix of every array. :mod:`wavetex.encoder.packing` writes
this layout from the encoder's cut; the decoders read it back without any of its state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.errors import TargetError

WORD_BITS = 32  # nodes per child word
WORD_SHIFT = WORD_BITS.bit_length() - 1  # log2(WORD_BITS): node >> WORD_SHIFT is its word
WORD_BYTES = 8  # one (mask, rank) RG32UI texel
NodeRange = tuple[int, int]  # [start, end) node rows


def word_count(nodes: int) -> int:
    """Child words holding the bits of ``nodes`` inner nodes."""
    return -(-nodes // WORD_BITS)


def word_range(nodes: NodeRange) -> NodeRange:
    """The child words ``[start, end)`` that hold the bits of node rows ``nodes``."""
    start, end = nodes
    return start // WORD_BITS, word_count(end)


def first_group(level_nodes: tuple[NodeRange, ...]) -> int:
    """Row of the first stored group, Z + R: the start of node level b+1 (0 without one)."""
    return level_nodes[1][0] if len(level_nodes) > 1 else 0


def nodes_through(level_nodes: tuple[NodeRange, ...], dims: int, levels: int) -> int:
    """Rows of node levels b .. b+levels-1, with the zero group: a prefix of every array."""
    return level_nodes[levels - 1][1] if levels > 0 else 1 << dims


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
    level_nodes: tuple[NodeRange, ...]  # [start, end) per node level b..h-1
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
        return word_count(self.inner_node_count)

    def nodes_through(self, levels: int) -> int:
        """Rows of node levels b .. b+levels-1 (with the zero group): a prefix."""
        return nodes_through(self.level_nodes, self.dims, levels)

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
        children_width=texture_width(word_count(inner), max_width),
    )


def children_words(has_children: NDArray[np.bool_], words: int) -> NDArray[np.uint32]:
    """``(words, 2)`` uint32: per ``WORD_BITS`` nodes, the child mask (bit b = node
    ``WORD_BITS * w + b``) and the rank (how many nodes before word ``w`` have children)."""
    bits = np.zeros(words * WORD_BITS, bool)
    bits[: has_children.size] = has_children
    mask = np.packbits(bits.reshape(words, WORD_BITS), axis=1, bitorder="little")
    mask = mask.view("<u4").reshape(words)
    counts = bits.reshape(words, WORD_BITS).sum(axis=1, dtype=np.int64)
    rank = np.concatenate([[0], np.cumsum(counts)[:-1]]) if words else np.zeros(0, np.int64)
    return np.stack([mask, rank.astype(np.uint32)], axis=1)
