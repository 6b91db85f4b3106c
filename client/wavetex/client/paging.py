"""Paged GPU residency: the node textures as fixed page caches behind a page table.

Virtual texturing of the tree (docs/format.md's node rows, cut into the pages of
:class:`wavetex.encoder.plan.PageLayout`): each node blob becomes a cache texture of
``slots`` rows, one page per row (coefficients: ``page_nodes`` texels wide; children:
``page_nodes / 32`` RG32UI words), and an R32I page table maps virtual page ``v`` to its
slot or -1 (absent). The base pyramid is uploaded whole. The sampler (``WT_PAGED``) does
one page-table fetch per node level and stops where a page is absent, returning the exact
value of the deepest resident level; with ``WT_FEEDBACK`` it writes into an R8UI image of
the page table's layout 1 for every resident page it read and 2 for every absent one it
needed. The client reads that back after a frame (:meth:`PagedTextures.read_feedback`),
fetches the missing pages (a remote container: one Range GET per run of adjacent pages
and blob, a few in flight), uploads them into free slots, evicting the least recently
used pages that the frame did not read, and renders again: progressive refinement until
no page is missing (:func:`refine`). Every round is an exact render of coarser levels
where pages are missing, and the converged frame walks every texel to the end over the
same stored values as the unpaged sampler: the same frame, bit for bit.

Format version 5's 4-bit fine levels are not paged yet: :class:`PagedTextures` refuses a
container with ``fine_levels`` > 0 in one line (:data:`NO_FINE_LEVELS`) rather than show a
wrong picture; the unpaged client (:mod:`wavetex.client.textures`) renders it.

Budget: ``budget`` bytes cover every texture this allocates (base, caches, page table,
feedback image); the slots are what is left divided by a page's bytes over all node
blobs (at most 16384, the texture height limit). :func:`use_paging` is the client's
choice: unpaged when the level prefix the view needs fits in the budget (small data),
paged otherwise.
"""

from __future__ import annotations

import ctypes
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from OpenGL import GL
from OpenGL.raw.GL.VERSION import (  # type: ignore[attr-defined]  # not in PyOpenGL's stubs
    GL_1_0,
    GL_1_1,
)

from wavetex.client.textures import _TYPES, _target, _texture, base_textures
from wavetex.encoder.container import BlobSource, Manifest
from wavetex.encoder.errors import InputError
from wavetex.encoder.plan import DEFAULT_PAGE_NODES, PageLayout, Ranges, level_prefix
from wavetex.shaders import scale_uniform

MAX_SLOTS = 16384  # rows of a cache texture (GL_MAX_TEXTURE_SIZE's usual floor)
DEFAULT_BUDGET = 256 << 20  # fits a small GPU
RESIDENT, MISSING = 1, 2  # feedback values
NO_FINE_LEVELS = (
    "the paged sampler (--gpu-budget) does not read 4-bit fine levels (format 5) yet;"
    " encode with --fine-levels 0"
)


def use_paging(m: Manifest, level: int, budget: int) -> bool:
    """Whether a view of ``level`` renders paged: its level prefix does not fit in
    ``budget`` bytes (small datasets stay unpaged)."""
    return level_prefix(m, level).nbytes > budget


@dataclass
class Round:
    """One render of :func:`refine`: pages the frame read (resident) and lacked."""

    touched: int
    missing: int


@dataclass
class FrameStats:
    """A refined frame: ``rounds`` renders (the last with nothing missing when
    ``converged``), ``fetched_bytes`` and ``requests`` of the fetches it made,
    ``loaded_bytes`` uploaded into the caches, ``resident_bytes`` on the GPU after it
    (base, resident pages, page table, feedback image), ``touched_bytes`` the pages the
    last render read (whole pages), ``evicted`` pages, ``first_ms`` the first render
    (``draw`` and the feedback readback: what shows before any fetch)."""

    rounds: int = 0
    converged: bool = False
    fetched_bytes: int = 0
    requests: int = 0
    loaded_bytes: int = 0
    resident_bytes: int = 0
    touched_bytes: int = 0
    touched_pages: int = 0
    evicted: int = 0
    first_ms: float = 0.0
    history: list[Round] | None = None


class PagedTextures:
    """Base textures, page caches, page table and feedback image of one container in the
    current context (module docstring); ``bind`` as :class:`~wavetex.client.textures.Textures`.
    ``budget``: bytes; ``page_nodes``: node rows per page."""

    def __init__(
        self, container: BlobSource, budget: int, page_nodes: int = DEFAULT_PAGE_NODES
    ) -> None:
        m = self.manifest = container.manifest
        if m.fine_levels:
            raise InputError(f"{container.path}: {NO_FINE_LEVELS}")
        self.container = container
        self.layout = layout = PageLayout(m, page_nodes)
        self.max_level = m.levels
        container.require(m.base_levels)  # the base pyramid (a prefix of the base blob)
        self.base_bytes = m.blobs["base"].level_ranges[m.base_levels][1]
        count, width, height = layout.count, layout.table_width, layout.table_height
        self.table_bytes = 4 * width * height + width * height  # table + feedback
        fixed = self.base_bytes + self.table_bytes
        self.slots = min(MAX_SLOTS, max(budget - fixed, 0) // max(layout.nbytes, 1))
        if fixed > budget or (layout.blobs and self.slots < 1):
            raise InputError(
                f"a GPU budget of {budget} bytes holds no page: the base pyramid and page"
                f" table need {fixed}, a page {layout.nbytes}"
            )
        self.base = base_textures(container, m.base_levels + 1)
        self.caches: dict[str, int] = {}
        for blob in layout.blobs:
            s = m.blobs[blob]
            texels = layout.page_bytes(blob) // (s.row_bytes // s.width)
            zeros = memoryview(bytes(layout.page_bytes(blob) * max(self.slots, 1)))
            size = (texels, max(self.slots, 1), 1)
            self.caches[blob] = _texture(
                GL.GL_TEXTURE_2D, s.gl_internal_format, s.dtype, s.components, size, zeros
            )
        self.table = np.full(width * height, -1, np.int32)
        self.table_texture = _texture(
            GL.GL_TEXTURE_2D, "R32I", "<i4", 1, (width, height, 1), self.table.data
        )
        self.feedback = _texture(
            GL.GL_TEXTURE_2D,
            "R8UI",
            "|u1",
            1,
            (width, height, 1),
            memoryview(bytes(width * height)),
        )
        self.lru: OrderedDict[int, int] = OrderedDict()  # page -> slot, oldest first
        self.free = list(range(self.slots - 1, -1, -1))
        self._count = count

    @property
    def resident_bytes(self) -> int:
        """Bytes on the GPU that hold data: base, resident pages, page table, feedback."""
        return self.base_bytes + len(self.lru) * self.layout.nbytes + self.table_bytes

    @property
    def allocated_bytes(self) -> int:
        """Bytes of every texture allocated (at most the budget)."""
        return self.base_bytes + self.slots * self.layout.nbytes + self.table_bytes

    @property
    def nbytes(self) -> int:
        return self.allocated_bytes

    def units(self) -> int:
        return len(self.base) + 2 + len(self.manifest.coeff_textures)

    def bind(self, program: int, first_unit: int = 0) -> None:
        """Bind to units ``first_unit..`` (base levels, children, coefficients, page table)
        and image unit 0 (feedback), and set the sampler uniforms of ``program`` (in use)."""
        m, b = self.manifest, len(self.base)
        coeffs = [self.caches.get(t.blob, 0) for t in m.coeff_textures]
        textures = [(_target(m), t) for t in self.base]
        textures += [(GL.GL_TEXTURE_2D, t) for t in (self.caches.get("children", 0), *coeffs)]
        textures.append((GL.GL_TEXTURE_2D, self.table_texture))
        for unit, (target, texture) in enumerate(textures, first_unit):
            GL.glActiveTexture(GL.GL_TEXTURE0 + unit)
            GL.glBindTexture(target, texture)
        f = first_unit
        for name, first, count in (
            ("wt_base", f, b),
            ("wt_children", f + b, 1),
            ("wt_coeffs", f + b + 1, len(coeffs)),
            ("wt_page_table", f + b + 1 + len(coeffs), 1),
        ):
            location = GL.glGetUniformLocation(program, name)
            if location >= 0 and count:
                GL.glUniform1iv(location, count, list(range(first, first + count)))
        location = GL.glGetUniformLocation(program, "wt_feedback")
        if location >= 0:
            GL.glBindImageTexture(0, self.feedback, 0, GL.GL_FALSE, 0, GL.GL_WRITE_ONLY, GL.GL_R8UI)
            GL.glUniform1i(location, 0)
        scales = scale_uniform(m)
        location = GL.glGetUniformLocation(program, "wt_scales")
        if scales.size and location >= 0:
            GL.glUniform4fv(location, len(scales), scales)  # type: ignore[arg-type]  # stubs: no ndarray
        GL.glActiveTexture(GL.GL_TEXTURE0)

    def clear_feedback(self) -> None:
        w, h = self.layout.table_width, self.layout.table_height
        zeros = np.zeros(w * h, np.uint8)
        GL.glBindTexture(GL.GL_TEXTURE_2D, self.feedback)
        GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
        GL_1_1.glTexSubImage2D(
            GL.GL_TEXTURE_2D, 0, 0, 0, w, h, GL.GL_RED_INTEGER, GL.GL_UNSIGNED_BYTE,
            ctypes.c_void_p(zeros.ctypes.data),
        )  # fmt: skip

    def read_feedback(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """The pages the frames since :meth:`clear_feedback` read (resident) and needed
        but lacked, each sorted."""
        GL.glMemoryBarrier(GL.GL_ALL_BARRIER_BITS)
        w, h = self.layout.table_width, self.layout.table_height
        out = np.zeros(w * h, np.uint8)
        GL.glBindTexture(GL.GL_TEXTURE_2D, self.feedback)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL_1_0.glGetTexImage(
            GL.GL_TEXTURE_2D, 0, GL.GL_RED_INTEGER, GL.GL_UNSIGNED_BYTE,
            ctypes.c_void_p(out.ctypes.data),
        )  # fmt: skip
        out = out[: self._count]
        return np.flatnonzero(out == RESIDENT), np.flatnonzero(out == MISSING)

    def touch(self, pages: Iterable[int]) -> None:
        """Mark resident ``pages`` most recently used."""
        for page in pages:
            if int(page) in self.lru:
                self.lru.move_to_end(int(page))

    def load(self, pages: NDArray[np.int64], keep: set[int]) -> tuple[int, int]:
        """Upload ``pages`` (sorted, absent; their bytes present in the container) into free
        slots, evicting least recently used pages not in ``keep``; as many as fit.
        Returns (pages loaded, pages evicted)."""
        evicted, loaded = 0, []
        keep = set(keep)
        for page in pages.tolist():
            keep.add(page)
            if not self.free:
                victim = next((p for p in self.lru if p not in keep), None)
                if victim is None:
                    break
                self.free.append(self.lru.pop(victim))
                self.table[victim] = -1
                evicted += 1
            slot = self.free.pop()
            self.lru[page] = slot
            self.table[page] = slot
            loaded.append((page, slot))
        for blob, texture in self.caches.items():
            self._upload(blob, texture, loaded)
        self._upload_table()
        return len(loaded), evicted

    def _upload(self, blob: str, texture: int, loaded: list[tuple[int, int]]) -> None:
        s = self.manifest.blobs[blob]
        size = self.layout.page_bytes(blob)
        texels = size // (s.row_bytes // s.width)
        raw = np.frombuffer(self.container.blob_bytes(blob), np.uint8)
        fmt = (
            (GL.GL_RED_INTEGER, GL.GL_RG_INTEGER, GL.GL_RGB_INTEGER, GL.GL_RGBA_INTEGER)
            if s.gl_internal_format.endswith("I")
            else (GL.GL_RED, GL.GL_RG, GL.GL_RGB, GL.GL_RGBA)
        )[s.components - 1]
        kind = _TYPES[s.dtype]
        GL.glBindTexture(GL.GL_TEXTURE_2D, texture)
        GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
        for page, slot in loaded:
            chunk = np.zeros(size, np.uint8)
            part = raw[page * size : (page + 1) * size]
            chunk[: len(part)] = part
            GL_1_1.glTexSubImage2D(
                GL.GL_TEXTURE_2D, 0, 0, slot, texels, 1, fmt, kind,
                ctypes.c_void_p(chunk.ctypes.data),
            )  # fmt: skip

    def _upload_table(self) -> None:
        w, h = self.layout.table_width, self.layout.table_height
        GL.glBindTexture(GL.GL_TEXTURE_2D, self.table_texture)
        GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
        GL_1_1.glTexSubImage2D(
            GL.GL_TEXTURE_2D, 0, 0, 0, w, h, GL.GL_RED_INTEGER, GL.GL_INT,
            ctypes.c_void_p(self.table.ctypes.data),
        )  # fmt: skip

    def delete(self) -> None:
        names = [*self.base, *self.caches.values(), self.table_texture, self.feedback]
        GL.glDeleteTextures(len(names), names)


def fetch_pages(container: BlobSource, layout: PageLayout, pages: NDArray[np.int64]) -> None:
    """Make the bytes of ``pages`` present: a remote container fetches what its cache
    lacks (one Range GET per run of adjacent pages and blob); a local one has them."""
    fetch: Callable[[dict[str, Ranges]], None] | None = getattr(container, "fetch_ranges", None)
    if fetch is not None and len(pages):
        fetch(layout.ranges(pages))


def refine(textures: PagedTextures, draw: Callable[[], None], max_rounds: int = 64) -> FrameStats:
    """Render with ``draw`` (which binds ``textures`` to a feedback program and draws the
    frame) until the feedback reports no missing page, fetching and loading the missing
    pages between renders (module docstring); at most ``max_rounds`` renders. A frame
    whose pages do not all fit in the slots loads what fits and stops (not converged).
    The last render is always of the pages resident on return."""
    stats = FrameStats(history=[])
    stats_of = getattr(textures.container, "stats", None)
    fetched0 = (stats_of.fetched_bytes, stats_of.requests) if stats_of is not None else (0, 0)
    frame: set[int] = set()  # pages this frame read or loaded: never evicted by it
    touched = np.zeros(0, np.int64)
    for round in range(max_rounds):
        start = time.perf_counter()
        textures.clear_feedback()
        draw()
        stats.rounds += 1
        touched, missing = textures.read_feedback()
        if stats.rounds == 1:
            stats.first_ms = (time.perf_counter() - start) * 1e3
        assert stats.history is not None
        stats.history.append(Round(len(touched), len(missing)))
        textures.touch(touched)
        frame.update(touched.tolist())
        if not len(missing):
            stats.converged = True
            break
        if round + 1 == max_rounds:  # no load after the last render: it shows what is resident
            break
        fetch_pages(textures.container, textures.layout, missing)
        loaded, evicted = textures.load(missing, frame)
        frame.update(missing[:loaded].tolist())
        stats.evicted += evicted
        stats.loaded_bytes += loaded * textures.layout.nbytes
        if loaded == 0:  # the frame's pages do not fit in the budget
            break
    if stats_of is not None:
        stats.fetched_bytes = stats_of.fetched_bytes - fetched0[0]
        stats.requests = stats_of.requests - fetched0[1]
    stats.resident_bytes = textures.resident_bytes
    stats.touched_pages = len(touched)
    stats.touched_bytes = len(touched) * textures.layout.nbytes
    return stats
