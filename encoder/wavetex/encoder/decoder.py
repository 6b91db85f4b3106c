"""The numpy reference decoder: ground truth for every other decoder.

It reads only the container (manifest and blobs), never the encoder's state.

- :func:`decode` rebuilds the whole dataset at a level, densely, level by level (the
  node positions follow from the pointers, so the tree is walked once per level).
- :func:`sample` evaluates arbitrary points the way a shader does: from the base texel,
  one node per level, ``value += sum_j sign(j, q) * coeff_j``, then ``node = pointer + q``.

Both return the data channels in source units (:func:`to_output`): the color inverse,
then the value transform's inverse, then the nodata value where the validity mask is below
0.5, the mask dropped. Linear filtering blends the walk's (coded) values first.

Coordinates: ``points`` are ``(m, n)`` in array axis order, normalized so that ``[0, 1]``
spans the valid extent of each axis (a texel ``i`` of an axis of ``s`` texels covers
``[i/s, (i+1)/s)``). At level ``L`` an axis has ``S = ceil(s / 2**(h-L))`` texels and a
point falls in texel ``floor(u * s / 2**(h-L))``, clamped to ``[0, S-1]``; linear
filtering blends the ``2**n`` texels around ``u * s / 2**(h-L) - 0.5`` with edge clamping.
(GLSL's ``wt_sample`` takes the same coordinates in texture order, x = last axis.)
"""

from __future__ import annotations

import math
import os
import resource
from collections.abc import Callable, Iterator
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.color import from_opponent
from wavetex.encoder.container import QUANT_DTYPE, BlobSource, ContainerError, Manifest
from wavetex.encoder.errors import MemoryLimitError
from wavetex.encoder.haar import child_offsets, child_positions, inverse_level, sign_matrix
from wavetex.encoder.quantization import dequantize
from wavetex.encoder.transform import inverse
from wavetex.encoder.tree import WORD_BITS, word_count
from wavetex.encoder.vocabulary import Filter
from wavetex.encoder.walk import walk_texels

SMALL_BYTES = 1 << 20  # what decode_memory does not itemize: small arrays, the base levels


class TreeReader:
    """Node arrays of a container, dequantized once: ``coeffs`` (N, K) float32 and the
    first-child row of each inner node, ``pointer`` (N_inner,) int64 (0: no children).

    ``level`` (at most h): only what walks to that level read, the rows of node levels
    ``b .. level - 1`` (a prefix of every array, :meth:`memory` bytes), so a coarse level of
    a large tree does not dequantize its fine levels."""

    def __init__(self, container: BlobSource, level: int | None = None) -> None:
        self.container = container
        self.m = container.manifest
        self.node_levels, self.rows, self.inner_rows = tree_prefix(self.m, level)

    def memory(self) -> int:
        """Bytes :attr:`coeffs` and :attr:`pointer` hold (:func:`tree_memory`)."""
        return tree_memory(self.m, self.m.base_levels + self.node_levels)

    @cached_property
    def coeffs(self) -> NDArray[np.float32]:
        m = self.m
        stored = np.zeros((self.rows, m.coefficients), QUANT_DTYPE[m.quant])
        for t in m.coeff_textures:
            rows = min(m.nodes_through(t.levels), self.rows)
            texels = self.container.blob(t.blob).reshape(-1, t.components)
            stored[:rows, t.first : t.first + t.components] = texels[:rows]
        start = m.fine_start
        for f in m.fine_textures:  # version 5: rows from fine_start, two nibbles a byte
            end = min(m.nodes_through(m.coarse_levels + f.levels), self.rows)
            if end > start:
                packed = self.container.blob(f.blob).reshape(-1, f.components)
                stored[start:end, f.first : f.first + f.components] = unpack_nibbles(
                    packed, end - start
                )
        levels = m.level_nodes[: self.node_levels]
        return dequantize(stored, m.scale_array()[: self.node_levels], levels)

    @cached_property
    def pointer(self) -> NDArray[np.int64]:
        """First children from the child masks and ranks, checked: every level's parents
        must own exactly the next level's groups. Anything else is a corrupt file, refused
        rather than read out of bounds."""
        m = self.m
        z = m.zero_nodes
        inner = self.inner_rows
        words = self.container.blob("children").reshape(-1, 2)[: word_count(inner)]
        bits = np.unpackbits(words[:, 0].astype("<u4").view(np.uint8), bitorder="little")
        has = bits[:inner].astype(bool)
        counts = bits.reshape(-1, WORD_BITS).sum(axis=1, dtype=np.int64)
        ranks = np.cumsum(counts) - counts  # set bits in all earlier words (none: empty)
        ok = np.array_equal(words[:, 1], ranks)
        if inner == m.inner_node_count:  # the whole tree: no bit past the last inner node
            ok = ok and not bits[inner:].any()
        ok = ok and not has[:z].any()
        for i in range(self.node_levels - 1):
            start, end = m.level_nodes[i]
            nstart, nend = m.level_nodes[i + 1]
            ok = ok and z * int(has[start:end].sum()) == nend - nstart
        if not ok:
            raise ContainerError(f"{self.container.path}: corrupt children texture")
        rank = np.cumsum(has, dtype=np.int64) - has
        return np.where(has, m.first_group + z * rank, 0)

    @cached_property
    def base(self) -> list[NDArray[np.float32]]:
        return [self.container.base_level(lv) for lv in range(self.m.base_levels + 1)]


def unpack_nibbles(packed: NDArray[np.uint8], rows: int) -> NDArray[np.int8]:
    """Fine rows ``0 .. rows-1`` of a fine blob's texels ``(texels, comps)``: row ``j`` is
    the low (even ``j``) or high (odd ``j``) nibble of texel ``j >> 1``, sign-extended
    (two's complement, so a nibble 8 reads as -8)."""
    texels = packed[: -(-rows // 2)]
    nibbles = np.empty((2 * texels.shape[0], texels.shape[1]), np.int8)
    nibbles[0::2] = texels & 0xF
    nibbles[1::2] = texels >> 4
    nibbles[nibbles >= 8] -= 16
    return nibbles[:rows]


def tree_prefix(m: Manifest, level: int | None = None) -> tuple[int, int, int]:
    """What walks to ``level`` (default: the finest) read: ``(node levels, rows, inner
    rows)``, the node levels ``b .. level - 1`` and the rows (a prefix of every array) and
    inner rows (of the child words) they take."""
    node_levels = len(m.level_nodes)
    if level is not None:
        node_levels = min(max(level - m.base_levels, 0), len(m.level_nodes))
    rows = m.nodes_through(node_levels) if node_levels else m.zero_nodes
    # all rows before the last kept node level may have children (Layout.inner_node_count)
    inner_rows = m.level_nodes[node_levels - 1][0] if node_levels else 0
    return node_levels, rows, inner_rows


def tree_memory(m: Manifest, level: int | None = None) -> int:
    """Bytes a :class:`TreeReader` of ``level`` holds: the stored and dequantized rows,
    the child pointers and their temporaries (bits, ranks)."""
    _, rows, inner_rows = tree_prefix(m, level)
    itemsize = np.dtype(QUANT_DTYPE[m.quant]).itemsize
    return rows * m.coefficients * (4 + itemsize) + inner_rows * 24


def to_output_color(m: Manifest, values: NDArray[np.float32]) -> NDArray[np.float32]:
    """Undo the container's color transform on ``(..., C)`` values (in place when possible)."""
    return from_opponent(values) if m.color_transform == "opponent" else values


def to_output(m: Manifest, values: NDArray[np.float32]) -> NDArray[np.float32]:
    """The walk's ``(..., C)`` values -> what the decoders return, ``(..., data_channels)``
    in source units, in the order of docs/format.md: the color inverse, the value
    transform's inverse on the data channels, the nodata value where the mask (the last
    channel) is below 0.5, the mask dropped."""
    values = to_output_color(m, values)
    if m.nodata is None and m.transform["type"] == "none":
        return values
    out = inverse(values[..., : m.data_channels], m.transform)
    if m.mask_channel is not None:
        out = np.concatenate([out, values[..., m.mask_channel :]], axis=-1)
    return drop_mask(m, out)


def drop_mask(m: Manifest, values: NDArray[np.float32]) -> NDArray[np.float32]:
    """``(..., C)`` values in source units with the raw mask channel (what GLSL's
    ``wt_sample`` returns) -> ``(..., data_channels)``: the nodata value where the mask is
    below 0.5, the mask dropped. Without nodata, ``values`` as they are."""
    if m.mask_channel is None:
        return values
    k = m.mask_channel
    void = values[..., k : k + 1] < 0.5
    out = np.where(void, np.float32(m.nodata_value), values[..., :k])
    return np.ascontiguousarray(out, dtype=np.float32)


def _reader(source: BlobSource | TreeReader) -> TreeReader:
    return source if isinstance(source, TreeReader) else TreeReader(source)


def walk_to_level(
    r: TreeReader, level: int, visited: dict[int, NDArray[np.int64]] | None = None
) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """Dense averages of ``level`` (b <= level < h) and the flat position of each node of
    node level ``level`` (-1 for a padding child), following the child ranks down;
    ``visited``, when given, gets those positions of every node level b .. ``level``."""
    m = r.m
    z = m.zero_nodes
    averages = r.base[m.base_levels]
    positions = np.arange(averages[..., 0].size, dtype=np.int64)
    for i in range(level - m.base_levels):
        if visited is not None:
            visited[m.base_levels + i] = positions
        lv = m.base_levels + i
        start, end = m.level_nodes[i]
        shape, next_shape = m.level_shape(lv), m.level_shape(lv + 1)
        details = np.zeros((int(np.prod(shape)), m.coefficients), np.float32)
        valid = positions >= 0
        details[positions[valid]] = r.coeffs[start:end][valid]
        averages = inverse_level(averages, details.reshape(*shape, -1), next_shape)
        ptr = r.pointer[start:end]
        has = (ptr != 0) & valid
        nstart, nend = m.level_nodes[i + 1]
        children = child_positions(positions[has], shape, next_shape).reshape(-1)
        positions = np.full(nend - nstart, -1, np.int64)
        positions[(ptr[has][:, None] + np.arange(z)[None, :] - nstart).reshape(-1)] = children
    if visited is not None:
        visited[level] = positions
    return averages, positions


def iter_bands(
    source: BlobSource | TreeReader, level: int | None = None
) -> Iterator[tuple[int, NDArray[np.float32]]]:
    """The dataset at ``level`` in bands of axis-0 rows: ``(first row, (rows, ..., C))``.

    Only one band of the finest level is ever dense in memory, so a dataset can be checked
    against its source without holding a second copy of it.
    """
    r = _reader(source)
    m = r.m
    level = m.levels if level is None else level
    if not 0 <= level <= m.levels:
        raise ValueError(f"level {level} outside 0..{m.levels}")
    if level <= m.base_levels:
        yield 0, to_output(m, r.base[level].copy())
        return
    coarse = level - 1
    averages, positions = walk_to_level(r, coarse)
    start, end = m.level_nodes[coarse - m.base_levels]
    shape, fine = m.level_shape(coarse), m.level_shape(level)
    stride = int(np.prod(shape[1:]))
    valid = positions >= 0
    pos, coeffs = positions[valid], r.coeffs[start:end][valid]
    order = np.argsort(pos // stride, kind="stable")
    pos, coeffs = pos[order], coeffs[order]
    node_rows = pos // stride
    band = _band_rows(stride, m.channels)
    for lo in range(0, shape[0], band):
        hi = min(lo + band, shape[0])
        a, b = np.searchsorted(node_rows, [lo, hi])
        details = np.zeros(((hi - lo) * stride, m.coefficients), np.float32)
        details[pos[a:b] - lo * stride] = coeffs[a:b]
        rows = min(2 * hi, fine[0]) - 2 * lo
        out = inverse_level(
            averages[lo:hi], details.reshape(hi - lo, *shape[1:], -1), (rows, *fine[1:])
        )
        yield 2 * lo, to_output(m, out)


def decode_memory(m: Manifest, level: int | None = None) -> int:
    """Bytes :func:`decode` holds at its peak for ``level`` (default: finest), from the
    manifest alone, so that a small file declaring a huge shape is refused before any work.

    The terms, as the code allocates them (``T(L)`` texels of level ``L``, ``C`` stored
    channels, ``K`` coefficients per node, ``N`` nodes)::

        output         T(level) * data_channels * 4     float32, the answer
        walk           (T(level - 1) * C                dense averages of the coarser level,
                        + T(level - 2) * (C + K)) * 4   the details and averages before it
        bands          B * (K + 2 * 2**n * C) * 4       a band of B coarse texels: its details,
                                                        the finer band and its output form
        nodes          N * (K * (4 + q) + 32)           stored (q bytes) and dequantized
                       + 2 * N' * (4K + 16)             coefficients, child pointers, ranks
                                                        and positions (int64); the N' nodes
                                                        of the coarser level, picked, sorted

    tests/encoder/test_input_bounds.py checks it against tracemalloc's peak."""
    level = m.levels if level is None else level
    texels = math.prod(m.level_shape(level))
    output = texels * m.data_channels * 4
    if level <= m.base_levels:  # the base levels are read whole, a copy to_output'ed
        return SMALL_BYTES + output + 3 * texels * m.channels * 4
    shape = m.level_shape(level - 1)
    coarse = math.prod(shape)
    before = math.prod(m.level_shape(level - 2)) if level >= 2 else 0
    walk = (coarse * m.channels + before * (m.channels + m.coefficients)) * 4
    stride = coarse // shape[0]
    band = min(shape[0], _band_rows(stride, m.channels)) * stride  # coarse texels
    bands = band * (m.coefficients + 2 * (1 << m.dims) * m.channels) * 4
    itemsize = np.dtype(QUANT_DTYPE[m.quant]).itemsize
    start, end = m.level_nodes[level - 1 - m.base_levels]
    nodes = m.node_count * (m.coefficients * (4 + itemsize) + 32)
    nodes += 2 * (end - start) * (m.coefficients * 4 + 16)
    return SMALL_BYTES + output + walk + bands + nodes


def _band_rows(stride: int, channels: int) -> int:
    """Rows of the coarser level that :func:`iter_bands` makes dense at once: about 2**18
    values, at least one row of ``stride`` texels."""
    return max(1, (1 << 18) // max(stride * channels, 1))


def memory_limit() -> int:
    """The default bound on a decode's memory: half the physical memory, or what the
    address-space limit (``RLIMIT_AS``, e.g. a server's job limit) leaves this process
    when that is less."""
    page = os.sysconf("SC_PAGE_SIZE")
    bound = page * os.sysconf("SC_PHYS_PAGES") // 2
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        try:  # Linux: the address space in use, pages
            with open("/proc/self/statm") as f:
                used = int(f.read().split()[0]) * page
        except (OSError, ValueError, IndexError):
            used = 0
        bound = min(bound, max(soft - used, 0))
    return bound


def format_bytes(n: int) -> str:
    """``1536`` -> ``1.5 KiB``: binary units, three significant digits."""
    value, unit = float(n), "bytes"
    for name in ("KiB", "MiB", "GiB", "TiB", "PiB"):
        if value < 1024:
            break
        value, unit = value / 1024, name
    return f"{n} bytes" if unit == "bytes" else f"{value:.3g} {unit}"


def check_memory(
    m: Manifest,
    level: int,
    limit: int,
    need: int | None = None,
    path: object = "<container>",
    need_at: Callable[[int], int] | None = None,
) -> None:
    """Refuse a decode of ``level`` whose memory ``need`` (default :func:`decode_memory`;
    ``need_at(level)`` for another level) exceeds ``limit`` bytes: one line naming the need,
    the finest coarser level that fits, and the bound to raise."""
    need_at = need_at or (lambda lv: decode_memory(m, lv))
    need = need_at(level) if need is None else need
    if need <= limit:
        return
    shape = "x".join(map(str, m.level_shape(level)))
    fits = next((lv for lv in range(level - 1, -1, -1) if need_at(lv) <= limit), None)
    coarser = (
        f"decode a coarser level (--level {fits}: about {format_bytes(need_at(fits))}) or "
        if fits is not None
        else ""
    )
    raise MemoryLimitError(
        f"{path}: decoding level {level} of {m.levels} ({shape} x{m.data_channels}) needs about "
        f"{format_bytes(need)} of memory, over the bound of {format_bytes(limit)}; {coarser}"
        "raise the bound with --max-memory (Python: level=, max_memory=)"
    )


def decode(
    source: BlobSource | TreeReader, level: int | None = None, max_memory: int | None = None
) -> NDArray[np.float32]:
    """The dataset at ``level`` (default: finest) as ``(*S[level], C)`` float32.

    Stopping at level ``L`` gives the box-filtered level ``L`` (edge-replicated per level,
    see :mod:`wavetex.encoder.haar`). A decode whose :func:`decode_memory` exceeds
    ``max_memory`` bytes (default :func:`memory_limit`) is refused before any work
    (:class:`~wavetex.encoder.errors.MemoryLimitError`).
    """
    r = _reader(source)
    level = r.m.levels if level is None else level
    if not 0 <= level <= r.m.levels:
        raise ValueError(f"level {level} outside 0..{r.m.levels}")
    limit = memory_limit() if max_memory is None else max_memory
    check_memory(r.m, level, limit, path=r.container.path)
    out: NDArray[np.float32] | None = None
    for first, band in iter_bands(r, level):
        if out is None:
            out = np.empty((*r.m.level_shape(level), r.m.data_channels), np.float32)
        out[first : first + band.shape[0]] = band
    assert out is not None
    return out


def _texel_values(
    r: TreeReader, texels: NDArray[np.int64], level: int, fast: bool = True
) -> NDArray[np.float32]:
    """Walk the tree for integer texel coordinates ``(m, n)`` of ``level``: ``(m, C)``.

    This numpy walk is the reference; with ``fast`` and numba installed the same walk runs
    compiled (:mod:`wavetex.encoder.walk`)."""
    m = r.m
    if level <= m.base_levels:
        return r.base[level][tuple(texels.T)]
    dims, b = m.dims, m.base_levels
    shift = level - b
    if fast and (out := walk_texels(texels, r.base[b], r.coeffs, r.pointer, shift)) is not None:
        return out
    base_pos = texels >> shift
    value = r.base[b][tuple(base_pos.T)].astype(np.float32)
    node = (1 << dims) + np.ravel_multi_index(tuple(base_pos.T), m.level_shape(b))
    signs = sign_matrix(dims)
    d = (1 << dims) - 1
    weights = (1 << (dims - 1 - np.arange(dims))).astype(np.int64)
    for i in range(shift):
        bits = (texels >> (shift - 1 - i)) & 1
        q = bits @ weights
        c = r.coeffs[node].reshape(-1, m.channels, d)
        value += np.einsum("mcd,md->mc", c, signs[q])
        if i + 1 < shift:
            node = r.pointer[node] + q
    return value


def sample(
    source: BlobSource | TreeReader,
    points: NDArray[np.floating],
    level: int | None = None,
    filter: Filter = "nearest",
    fast: bool = True,
) -> NDArray[np.float32]:
    """Sample at ``points`` ``(m, n)`` (normalized, array axis order): ``(m, C)`` float32.

    ``fast=False`` forces the numpy reference walk (otherwise the compiled one is used when
    numba is installed; they agree to float32 rounding)."""
    r = _reader(source)
    m = r.m
    level = m.levels if level is None else level
    if not 0 <= level <= m.levels:
        raise ValueError(f"level {level} outside 0..{m.levels}")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, m.dims)
    size = np.array(m.level_shape(level), dtype=np.int64)
    scale = np.array(m.shape, dtype=np.float64) / (1 << (m.levels - level))
    t = pts * scale
    if filter == "nearest":
        texels = np.clip(np.floor(t).astype(np.int64), 0, size - 1)
        return to_output(m, _texel_values(r, texels, level, fast))
    if filter != "linear":
        raise ValueError(f"unknown filter {filter!r}")
    t = t - 0.5
    lo = np.floor(t)
    frac = (t - lo).astype(np.float32)
    lo = lo.astype(np.int64)
    out = np.zeros((pts.shape[0], m.channels), np.float32)
    for corner in child_offsets(m.dims):
        tap = np.clip(lo + corner, 0, size - 1)
        w = np.prod(np.where(corner == 1, frac, 1 - frac), axis=1)
        out += w[:, None] * _texel_values(r, tap, level, fast)
    return to_output(m, out)
