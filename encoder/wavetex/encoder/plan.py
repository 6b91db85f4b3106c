"""What a view needs from a container: level prefixes and region plans (docs/format.md).

This module holds the range arithmetic of the format: which bytes of each blob a level
(:func:`level_prefix`) or a :class:`View` of a region (:func:`region_plan`) reads, in whole
texture rows, child words and runs of node rows.

**Prefix of a level.** Rendering any level ``<= L`` (base levels ``b``) reads:

- ``base``: the pyramid levels ``0 .. min(L, b)`` (each a whole texture, coarsest first,
  so a byte prefix of the blob);
- ``coeffs{t}``: the nodes of node levels ``b .. L-1`` (of the texture's own first
  ``levels``), i.e. rows ``[0, level_nodes[m-1][1])``, ``m = min(levels, L - b)``;
- ``children``: the child words of node levels ``b .. L-2`` (their children lie at node
  levels up to ``L-1``; the walk takes no child step from level ``L-1``);
- ``fine{t}`` (format version 5): the texels of the fine rows of node levels up to
  ``L-1`` (their ``level_ranges`` list every node level, the coarse ones empty).

Levels ``b..d`` are a byte prefix of every node blob, so each need is the end of one entry
of the blob's ``level_ranges``, rounded up to whole texture rows (the upload unit; capped at
the blob). A texture with no need is not uploaded at all, even at ``L = h`` (a coefficient
texture whose ``levels`` is 0, the children of a one-level tree). The prefix is also what a
client allocates and uploads; a region plan fills only part of it.

**Region plan.** A view of a box (normalized coordinates per array axis) at level ``L``
reads, below a level ``F`` fetched whole (default ``b``), only the nodes whose texels at
``L`` meet the box widened by one texel on every side (the taps of linear filtering, and
the rounding of a pixel centre), and their ancestors. Inside a level the children of a node
are consecutive and follow their parents' order, which starts row-major at the roots: the
nodes under a box are a few contiguous runs of node indices (Z-order within each root's
subtree). :func:`region_plan` walks the child words of those nodes only, so its cost is
the size of the answer, not of the tree, and turns the runs into byte ranges of each blob,
merging ranges less than ``gap`` bytes apart (fewer requests for a few more bytes).
Every range lies inside the level prefix of ``L``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.container import BlobSource, Manifest
from wavetex.encoder.haar import child_positions
from wavetex.encoder.tree import WORD_BITS, WORD_BYTES

Box = Sequence[tuple[float, float]]  # (lo, hi) per array axis, normalized to [0, 1]
Ranges = list[tuple[int, int]]  # [start, end) byte ranges within one blob, sorted, disjoint
Region = tuple[float, float, float, float]  # (x0, y0, x1, y1), normalized, texture order
FULL_REGION: Region = (0.0, 0.0, 1.0, 1.0)
DEFAULT_GAP = 4096


@dataclass(frozen=True)
class View:
    """What a quad frame shows: ``region`` ``(x0, y0, x1, y1)`` (normalized, texture order:
    x = the last array axis) of the slice at ``leading`` (3D/4D: the leading array axes,
    default 0.5 each). :func:`quad_box` is its box of array coordinates."""

    region: Region = FULL_REGION
    leading: tuple[float, ...] = ()


def _rows_bytes(m: Manifest, blob: str, end: int) -> int:
    """``end`` bytes of a node blob rounded up to whole texture rows (capped at the blob)."""
    spec = m.blobs[blob]
    row = spec.row_bytes
    return min(-(-end // row) * row, spec.nbytes)


def _ranges_end(ranges: Sequence[tuple[int, int]], levels: int) -> int:
    return ranges[levels - 1][1] if levels > 0 else 0


@dataclass(frozen=True)
class Prefix:
    """The bytes of each blob that render every level ``0 .. level``.

    ``base_levels``: how many base pyramid textures (levels ``0 .. base_levels-1``);
    ``blobs``: blob name -> byte count (whole textures for ``base``, whole rows for node
    blobs; 0: not needed)."""

    level: int
    base_levels: int
    blobs: dict[str, int]

    @property
    def nbytes(self) -> int:
        return sum(self.blobs.values())

    def rows(self, m: Manifest, blob: str) -> int:
        """Texture rows of node blob ``blob`` in the prefix."""
        return self.blobs[blob] // m.blobs[blob].row_bytes

    def ranges(self) -> dict[str, Ranges]:
        """The prefix as one range per needed blob."""
        return {name: [(0, n)] for name, n in self.blobs.items() if n}


def check_level(m: Manifest, level: int) -> None:
    if not 0 <= level <= m.levels:
        raise ValueError(f"level {level} outside 0..{m.levels}")


def level_prefix(m: Manifest, level: int) -> Prefix:
    """The :class:`Prefix` of ``level`` (0..h; module docstring)."""
    check_level(m, level)
    b = m.base_levels
    walked = max(level - b, 0)  # node levels b .. level-1
    base = min(level, b) + 1
    blobs = {"base": m.blobs["base"].level_ranges[base - 1][1]}
    steps = max(walked - 1, 0)  # inner node levels with a child step
    blobs["children"] = _rows_bytes(
        m, "children", _ranges_end(m.blobs["children"].level_ranges, steps)
    )
    for t in m.coeff_textures:
        end = _ranges_end(m.blobs[t.blob].level_ranges, min(t.levels, walked))
        blobs[t.blob] = _rows_bytes(m, t.blob, end)
    for f in m.fine_textures:  # version 5: level_ranges name every node level up to its last
        end = _ranges_end(m.blobs[f.blob].level_ranges, min(m.coarse_levels + f.levels, walked))
        blobs[f.blob] = _rows_bytes(m, f.blob, end)
    return Prefix(level, base, blobs)


def full_bytes(m: Manifest) -> int:
    """Bytes of a full upload: every blob whole."""
    return sum(spec.nbytes for spec in m.blobs.values())


@dataclass(frozen=True)
class Plan:
    """The byte ranges of each blob that render ``box`` at every level ``<= level``, levels
    ``<= full_level`` whole; ``prefix``: the extents to allocate (:func:`level_prefix`)."""

    level: int
    full_level: int
    prefix: Prefix
    ranges: dict[str, Ranges]

    @property
    def nbytes(self) -> int:
        return sum(e - s for rs in self.ranges.values() for s, e in rs)

    def to_json(self) -> dict[str, object]:
        return {
            "level": self.level,
            "full_level": self.full_level,
            "bytes": self.nbytes,
            "prefix_bytes": self.prefix.nbytes,
            "blobs": {
                name: {"size": size, "ranges": [list(r) for r in self.ranges.get(name, [])]}
                for name, size in self.prefix.blobs.items()
            },
        }


def _texel_box(m: Manifest, box: Box) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Finest-level texels ``[lo, hi)`` per array axis covered by ``box``."""
    if len(box) != m.dims:
        raise ValueError(f"a box of {len(box)} axes for {m.dims}D data")
    for start, end in box:
        if not 0.0 <= start <= end <= 1.0:
            raise ValueError(f"box axis ({start}, {end}) is not 0 <= lo <= hi <= 1")
    shape = np.asarray(m.shape, np.float64)
    lo = np.floor(np.array([a for a, _ in box]) * shape).astype(np.int64)
    hi = np.ceil(np.array([b for _, b in box]) * shape).astype(np.int64)
    return lo, np.maximum(hi, lo + 1)


def _box_at(
    m: Manifest, texels: tuple[NDArray[np.int64], NDArray[np.int64]], level: int, view: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The positions ``[lo, hi)`` at ``level`` under the box, widened by one texel of the
    view level ``view`` (then taken up to the ancestors at ``level``)."""
    lo, hi = texels
    shift = m.levels - view
    lo_v, hi_v = (lo >> shift) - 1, -(-hi // (1 << shift)) + 1
    up = view - level
    size = np.asarray(m.level_shape(level), np.int64)
    return np.clip(lo_v >> up, 0, size), np.clip(-(-hi_v // (1 << up)), 0, size)


def _popcount32(x: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """Set bits of each value below 2**32 (the SWAR bit trick, in uint64)."""
    u = np.uint64
    x = x - ((x >> u(1)) & u(0x55555555))
    x = (x & u(0x33333333)) + ((x >> u(2)) & u(0x33333333))
    x = (x + (x >> u(4))) & u(0x0F0F0F0F)
    return ((x * u(0x01010101)) & u(0xFFFFFFFF)) >> u(24)


def region_nodes(
    m: Manifest, words: NDArray[np.uint32], level: int, box: Box
) -> list[NDArray[np.int64]]:
    """Sorted node indices under ``box`` (module docstring) for each node level
    ``b .. level-1``; ``words``: the child words ``(count, 2)`` (mask, rank)."""
    check_level(m, level)
    b, z = m.base_levels, m.zero_nodes
    if level <= b:
        return []
    texels = _texel_box(m, box)
    lo, hi = _box_at(m, texels, b, level)
    grids = np.meshgrid(*(np.arange(a, c) for a, c in zip(lo, hi, strict=True)), indexing="ij")
    shape = m.level_shape(b)
    positions = np.ravel_multi_index(tuple(g.reshape(-1) for g in grids), shape).astype(np.int64)
    nodes = m.level_nodes[0][0] + positions
    out = [nodes]
    for lv in range(b, level - 1):
        word = words[nodes // WORD_BITS].astype(np.uint64)
        bit = (nodes % WORD_BITS).astype(np.uint64)
        has = ((word[:, 0] >> bit) & 1).astype(bool)
        below = word[:, 0] & ((np.uint64(1) << bit) - np.uint64(1))
        rank = word[:, 1].astype(np.int64) + _popcount32(below).astype(np.int64)
        first = m.first_group + z * rank[has]
        children = child_positions(positions[has], m.level_shape(lv), m.level_shape(lv + 1))
        c_lo, c_hi = _box_at(m, texels, lv + 1, level)
        coords = np.unravel_index(np.maximum(children, 0), m.level_shape(lv + 1))
        inside = children >= 0
        for axis, c in enumerate(coords):
            inside &= (c >= c_lo[axis]) & (c < c_hi[axis])
        node_ids = first[:, None] + np.arange(z)[None, :]
        nodes, positions = node_ids[inside], children[inside]
        order = np.argsort(nodes, kind="stable")
        nodes, positions = nodes[order], positions[order]
        out.append(nodes)
    return out


def quad_box(
    dims: int, region: Sequence[float] = (0.0, 0.0, 1.0, 1.0), leading: Sequence[float] = ()
) -> Box:
    """The box of a quad view of ``region`` ``(x0, y0, x1, y1)`` (normalized, texture order:
    x = the last array axis) through the slice at ``leading`` (3D/4D: the leading array
    axes, default 0.5 each), in array axis order."""
    x0, y0, x1, y1 = region
    if dims == 1:
        return [(x0, x1)]
    if len(leading) > dims - 2:
        raise ValueError(f"{len(leading)} leading coordinates for {dims}D data")
    points = list(leading) + [0.5] * (dims - 2 - len(leading))
    return [(u, u) for u in points] + [(y0, y1), (x0, x1)]


def _runs(indices: NDArray[np.int64]) -> NDArray[np.int64]:
    """``(k, 2)`` runs ``[start, end)`` of sorted unique ``indices``."""
    if indices.size == 0:
        return np.zeros((0, 2), np.int64)
    breaks = np.flatnonzero(np.diff(indices) != 1)
    starts = np.concatenate([[indices[0]], indices[breaks + 1]])
    ends = np.concatenate([indices[breaks], [indices[-1]]]) + 1
    return np.stack([starts, ends], axis=1)


def merge_ranges(ranges: Sequence[tuple[int, int]], gap: int = 0) -> Ranges:
    """Sorted, disjoint ranges: overlapping ones, and ones less than ``gap`` bytes apart,
    merged."""
    out: Ranges = []
    for start, end in sorted(r for r in ranges if r[1] > r[0]):
        if out and start - out[-1][1] <= gap:
            out[-1] = (out[-1][0], max(out[-1][1], end))
        else:
            out.append((start, end))
    return out


def subtract_ranges(need: Ranges, have: Ranges) -> Ranges:
    """The parts of ``need`` not covered by ``have`` (both sorted and disjoint)."""
    out: Ranges = []
    for start, end in need:
        for h0, h1 in have:
            if h1 <= start or h0 >= end:
                continue
            if h0 > start:
                out.append((start, h0))
            start = max(start, h1)
            if start >= end:
                break
        if start < end:
            out.append((start, end))
    return out


def region_plan(
    container: BlobSource,
    level: int,
    box: Box,
    full_level: int | None = None,
    gap: int = DEFAULT_GAP,
) -> Plan:
    """The :class:`Plan` of ``box`` at ``level`` (module docstring); ``full_level``
    (default ``b``, at most ``level``): levels fetched whole."""
    m = container.manifest
    check_level(m, level)
    full = min(m.base_levels if full_level is None else full_level, level)
    check_level(m, full)
    prefix, whole = level_prefix(m, level), level_prefix(m, full)
    words = container.blob("children").reshape(-1, 2)
    per_level = region_nodes(m, words, level, box)
    walked = full - m.base_levels  # node levels fetched whole
    nodes = np.concatenate(per_level[max(walked, 0) :] or [np.zeros(0, np.int64)])
    steps = max(level - m.base_levels - 1, 0)
    stepped = np.concatenate(per_level[max(walked, 0) : steps] or [np.zeros(0, np.int64)])
    ranges: dict[str, Ranges] = {"base": [(0, prefix.blobs["base"])]}
    word_runs = _runs(np.unique(stepped // WORD_BITS)) * WORD_BYTES
    ranges["children"] = _clip(whole.blobs["children"], word_runs, prefix.blobs["children"], gap)
    walked_all = max(level - m.base_levels, 0)
    for t in m.coeff_textures:
        size = prefix.blobs[t.blob]
        if size == 0:
            ranges[t.blob] = []
            continue
        node_bytes = t.components * np.dtype(m.blobs[t.blob].dtype).itemsize
        end = _ranges_end(m.blobs[t.blob].level_ranges, min(t.levels, walked_all))
        mine = nodes[nodes < end // node_bytes]  # the levels this texture holds
        runs = np.concatenate([[[0, m.zero_nodes]], _runs(mine)]) * node_bytes
        ranges[t.blob] = _clip(whole.blobs[t.blob], runs, size, gap)
    for f in m.fine_textures:  # version 5: fine rows two a texel from fine_start
        size = prefix.blobs[f.blob]
        if size == 0:
            ranges[f.blob] = []
            continue
        end = m.nodes_through(min(m.coarse_levels + f.levels, walked_all))
        mine = nodes[(nodes >= m.fine_start) & (nodes < end)]
        texels = np.unique((mine - m.fine_start) >> 1)
        runs = _runs(texels) * f.components  # one byte per component
        ranges[f.blob] = _clip(whole.blobs[f.blob], runs, size, gap)
    return Plan(level, full, prefix, ranges)


def _clip(whole: int, runs: NDArray[np.int64], size: int, gap: int) -> Ranges:
    """The prefix ``[0, whole)`` and ``runs``, merged, within ``[0, size)``."""
    spans = [(0, whole)] + [(int(s), min(int(e), size)) for s, e in runs]
    return merge_ranges(spans, gap)


# ---- pages: the unit of paged GPU residency (wavetex.client.paging) ----
#
# Node rows are cut into pages of ``page_nodes`` rows (a power of two, a multiple of the
# child word's WORD_BITS nodes): page ``v`` holds rows ``[v * page_nodes, (v + 1) *
# page_nodes)``, i.e. bytes ``[v * page_nodes * node_bytes, ...)`` of every coefficient
# blob and the child words ``[v * page_nodes / WORD_BITS, ...)`` of ``children``: ranges
# of the existing per-level runs, so the container is unchanged. Level ``b + l``'s nodes
# ``level_nodes[l]`` span pages ``level_pages(l)``; a page on a level boundary belongs to
# both. Bytes past a blob's end (a coefficient texture that stops before the finest
# level, the last page) read as zeros, as the sampler never reaches them.

DEFAULT_PAGE_NODES = 256


@dataclass(frozen=True)
class PageLayout:
    """The pages of ``m``'s node rows (comment above): ``page_nodes`` rows each,
    ``count`` pages; ``node_bytes[blob]``: bytes per node row of each node blob (a
    ``children`` row is ``WORD_BYTES / WORD_BITS`` of a byte: a page holds
    ``page_nodes / WORD_BITS`` words)."""

    manifest: Manifest
    page_nodes: int = DEFAULT_PAGE_NODES

    def __post_init__(self) -> None:
        n = self.page_nodes
        if n < WORD_BITS or n & (n - 1) or n > 1 << 14:
            raise ValueError(f"page_nodes {n}: a power of two in {WORD_BITS}..16384")

    @property
    def shift(self) -> int:
        return self.page_nodes.bit_length() - 1

    @property
    def count(self) -> int:
        return -(-self.manifest.node_count // self.page_nodes)

    @property
    def table_width(self) -> int:
        """Width of the page table texture (a power of two, about the square root of the
        page count): page ``v`` at ``(v mod width, v // width)``."""
        return 1 << max(0, (self.count - 1).bit_length() + 1) // 2

    @property
    def table_height(self) -> int:
        return -(-self.count // self.table_width)

    def level_pages(self, node_level: int) -> range:
        """The pages holding the nodes of node level ``b + node_level``."""
        start, end = self.manifest.level_nodes[node_level]
        return range(start >> self.shift, -(-end // self.page_nodes))

    def page_bytes(self, blob: str) -> int:
        """Bytes of one page of node blob ``blob`` (``children``: its child words)."""
        spec = self.manifest.blobs[blob]
        if blob == "children":
            return self.page_nodes // WORD_BITS * WORD_BYTES
        return self.page_nodes * spec.components * np.dtype(spec.dtype).itemsize

    @property
    def blobs(self) -> tuple[str, ...]:
        """The node blobs a page has bytes in: the coefficient textures the walk reads
        (``levels`` > 0), then ``children`` when the tree has child steps."""
        m = self.manifest
        names = tuple(t.blob for t in m.coeff_textures if t.levels > 0)
        return names + (("children",) if len(m.level_nodes) > 1 else ())

    @property
    def nbytes(self) -> int:
        """Bytes of one page over all its blobs (one cache slot)."""
        return sum(self.page_bytes(b) for b in self.blobs)

    def ranges(self, pages: Sequence[int] | NDArray[np.int64]) -> dict[str, Ranges]:
        """Byte ranges of each blob holding ``pages`` (sorted unique page numbers), one
        range per run of consecutive pages (so adjacent pages are one request), clipped
        to the blob (possibly empty there)."""
        runs = _runs(np.asarray(pages, np.int64))
        out: dict[str, Ranges] = {}
        for blob in self.blobs:
            size, n = self.page_bytes(blob), self.manifest.blobs[blob].nbytes
            spans = [(min(int(s) * size, n), min(int(e) * size, n)) for s, e in runs]
            out[blob] = [(s, e) for s, e in spans if e > s]
        return out
