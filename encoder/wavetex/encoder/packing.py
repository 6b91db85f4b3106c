"""Packing the encoder's cut of the pyramid into the node arrays of the format.

:func:`pack_tree` lays the groups a :class:`~wavetex.encoder.selection.Selector` keeps
out in the node rows of :mod:`wavetex.encoder.tree` (zero group, roots, then the stored
groups of each level in the order of their parents); the decoders read that layout back
from the container alone, with none of this module's state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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


def pack_tree(
    pyr: Pyramid, selector: Selector, base_levels: int, threshold: float, max_width: int
) -> Tree:
    """Lay out the groups selected by ``threshold`` below base level ``base_levels``."""
    dims, h = pyr.dims, pyr.levels
    z = 1 << dims
    k_count = ((1 << dims) - 1) * pyr.channels
    t = keep_threshold(threshold)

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
