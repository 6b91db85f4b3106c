"""The quad renderer: ``wt_sample_lod`` on a full-screen quad into an RGBA32F target.

Pixel ``(x, y)`` of a ``(width, height)`` render of the region ``(x0, y0, x1, y1)``
(normalized, texture order; default the whole texture) samples the pixel centre,
``uv = (x0, y0) + ((x, y) + 0.5) / (width, height) * (x1 - x0, y1 - y0)``; read back as
``(height, width, C)`` float32 (row ``y`` = pixel row ``y``, from the bottom), so for 2D
data row ``y`` runs along array axis 0 and column ``x`` along axis 1. 3D and 4D data are
sampled at fixed coordinates of their leading array axes (see :func:`pixel_points`).
"""

from __future__ import annotations

import ctypes
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from types import TracebackType

import numpy as np
from numpy.typing import NDArray
from OpenGL import GL
from OpenGL.raw.GL.VERSION import GL_1_0  # type: ignore[attr-defined]  # PyOpenGL's stubs lack it

from wavetex.client.paging import FrameStats, PagedTextures, refine
from wavetex.client.textures import Textures, upload
from wavetex.encoder.container import Container
from wavetex.encoder.plan import DEFAULT_PAGE_NODES, FULL_REGION, PageLayout, Region, View
from wavetex.encoder.vocabulary import Filter
from wavetex.shaders import GLSL_VERSION, quad_sources

AUTO = -1  # the level argument that lets the shader pick the level (wt_auto_level)


class ShaderError(RuntimeError):
    """A shader that did not compile or a program that did not link (with the GL log)."""


def _shader(kind: int, source: str) -> int:
    shader = GL.glCreateShader(kind)
    GL.glShaderSource(shader, source)
    GL.glCompileShader(shader)
    if not GL.glGetShaderiv(shader, GL.GL_COMPILE_STATUS):
        log = GL.glGetShaderInfoLog(shader).decode(errors="replace")
        GL.glDeleteShader(shader)
        raise ShaderError(f"shader does not compile:\n{log}")
    return int(shader)


def link_program(vertex: str, fragment: str) -> int:
    """Compile and link a vertex and a fragment shader source in the current context."""
    shaders = [_shader(GL.GL_VERTEX_SHADER, vertex), _shader(GL.GL_FRAGMENT_SHADER, fragment)]
    program = GL.glCreateProgram()
    for shader in shaders:
        GL.glAttachShader(program, shader)
    GL.glLinkProgram(program)
    for shader in shaders:
        GL.glDeleteShader(shader)
    if not GL.glGetProgramiv(program, GL.GL_LINK_STATUS):
        log = GL.glGetProgramInfoLog(program).decode(errors="replace")
        GL.glDeleteProgram(program)
        raise ShaderError(f"program does not link:\n{log}")
    return int(program)


def _check_leading(dims: int, leading: Sequence[float]) -> None:
    if len(leading) != max(dims - 2, 0):
        raise ValueError(f"{dims}D data takes {max(dims - 2, 0)} leading coordinates")


def pixel_points(
    dims: int, size: tuple[int, int], leading: Sequence[float] = (), region: Region = FULL_REGION
) -> NDArray:
    """The points a ``size = (width, height)`` render of ``region`` ``(x0, y0, x1, y1)``
    samples, ``(height, width, dims)`` float64 in array axis order: ``(*leading,
    y0 + (y + 0.5) / height * (y1 - y0), x0 + (x + 0.5) / width * (x1 - x0))`` at ``[y, x]``;
    ``leading`` holds the ``dims - 2`` coordinates of axes 0.. (3D, 4D). 1D: the x
    coordinate in every row."""
    _check_leading(dims, leading)
    width, height = size
    x0, y0, x1, y1 = region
    ys = y0 + (np.arange(height) + 0.5) / height * (y1 - y0)
    y, x = np.meshgrid(ys, x0 + (np.arange(width) + 0.5) / width * (x1 - x0))
    grid = [y.T, x.T] if dims > 1 else [x.T]
    return np.stack([np.full((height, width), u) for u in leading] + grid, axis=-1)


@contextmanager
def framebuffer(size: tuple[int, int]) -> Iterator[None]:
    """An RGBA32F ``(width, height)`` framebuffer, bound with its viewport while in use
    (the one render target of the quad renderer, the sampler benchmark and
    :func:`wavetex.client.scene_renderer.draw_fullscreen`; read it with :func:`read_pixels`)."""
    width, height = size
    fbo, color = int(GL.glGenFramebuffers(1)), int(GL.glGenRenderbuffers(1))
    try:
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, color)
        GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_RGBA32F, width, height)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
        GL.glFramebufferRenderbuffer(
            GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, color
        )
        status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
        if status != GL.GL_FRAMEBUFFER_COMPLETE:
            raise RuntimeError(f"RGBA32F framebuffer incomplete (status {status:#x})")
        GL.glViewport(0, 0, width, height)
        yield
    finally:
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, 0)
        GL.glDeleteFramebuffers(1, [fbo])
        GL.glDeleteRenderbuffers(1, [color])


def read_pixels(size: tuple[int, int]) -> NDArray[np.float32]:
    """The bound framebuffer's ``size = (width, height)`` RGBA as ``(height, width, 4)``
    float32, row 0 = the bottom row."""
    width, height = size
    out = np.empty((height, width, 4), np.float32)
    GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
    GL_1_0.glReadPixels(
        0, 0, width, height, GL.GL_RGBA, GL.GL_FLOAT, ctypes.c_void_p(out.ctypes.data)
    )
    return out


def timed_draws(vao: int, frames: int) -> list[float]:
    """Draw the quad with the program in use ``frames`` times, each to ``glFinish``:
    seconds per frame."""
    GL.glBindVertexArray(vao)
    times = []
    for _ in range(frames):
        start = time.perf_counter()
        GL.glDrawArrays(GL.GL_TRIANGLE_STRIP, 0, 4)
        GL.glFinish()
        times.append(time.perf_counter() - start)
    return times


class QuadRenderer:
    """A container's textures and quad program in the current context.

    ``filter`` is compiled in (``"nearest"`` or ``"linear"``), as in ``wt_sample``;
    ``version`` is the GLSL ``#version`` of the shaders; ``max_level``: upload only the
    blob prefixes of levels ``0..max_level`` (:func:`wavetex.client.textures.upload`),
    which are then the only levels it renders; ``view``: of those, only what that view shows
    (a streamed container fetches no more; any other view renders wrong).

    ``budget`` (bytes) makes it paged (:mod:`wavetex.client.paging`): the base pyramid, page
    caches of ``page_nodes``-row pages and a page table within ``budget``; the sampler
    with ``WT_PAGED`` and ``WT_FEEDBACK`` renders any level (``max_level`` and ``view``
    unused), coarser where pages are absent; :meth:`refine` fetches and loads what a
    view lacks until it converges. Paged programs are GLSL 3.30 with
    GL_ARB_shader_image_load_store (or 4.20+): not GLSL ES.
    """

    def __init__(
        self,
        container: Container,
        filter: Filter = "nearest",
        version: str = GLSL_VERSION,
        max_level: int | None = None,
        view: View | None = None,
        budget: int | None = None,
        page_nodes: int = DEFAULT_PAGE_NODES,
    ) -> None:
        self.manifest = container.manifest
        self.textures: Textures | PagedTextures
        if budget is None:
            self.textures = upload(container, max_level, view)
            sources = quad_sources(self.manifest, filter, version, self.textures.max_level)
        else:
            self.textures = PagedTextures(container, budget, page_nodes)
            pages = PageLayout(self.manifest, page_nodes)
            sources = quad_sources(self.manifest, filter, version, None, True, pages, True)
        self.program = link_program(*sources)
        self.vao = int(GL.glGenVertexArrays(1))

    def use(
        self,
        size: tuple[int, int],
        level: int | None = None,
        leading: Sequence[float] = (),
        region: Region = FULL_REGION,
    ) -> None:
        """Use the program, its textures and the uniforms of :meth:`render`'s view (for
        draws into a bound ``size`` :func:`framebuffer`, e.g. :func:`timed_draws`)."""
        m = self.manifest
        level = m.levels if level is None else level
        if not AUTO <= level <= self.textures.max_level:
            raise ValueError(f"level {level} outside the uploaded 0..{self.textures.max_level}")
        _check_leading(m.dims, leading)
        x0, y0, x1, y1 = region
        scale = (size[0] / (x1 - x0), size[1] / (y1 - y0))
        GL.glUseProgram(self.program)
        self.textures.bind(self.program)
        zw = (*reversed(leading), 0.0, 0.0)[:2]  # uv.z, uv.w: axes n-3, n-4
        for name, setter, values in (
            ("wt_quad_size", GL.glUniform2f, scale),
            ("wt_quad_offset", GL.glUniform2f, (x0 * scale[0], y0 * scale[1])),
            ("wt_quad_zw", GL.glUniform2f, zw),
            ("wt_quad_level", GL.glUniform1i, (level,)),
        ):
            setter(GL.glGetUniformLocation(self.program, name), *values)

    def render(
        self,
        size: tuple[int, int],
        level: int | None = None,
        leading: Sequence[float] = (),
        region: Region = FULL_REGION,
    ) -> NDArray[np.float32]:
        """Sample level ``level`` (default: the finest) at :func:`pixel_points` of ``size``
        ``(width, height)``: ``(height, width, C)`` float32."""
        with framebuffer(size):
            self.use(size, level, leading, region)
            timed_draws(self.vao, 1)
            out = read_pixels(size)
        return out[..., : self.manifest.channels]

    def refine(
        self,
        size: tuple[int, int],
        level: int | None = None,
        leading: Sequence[float] = (),
        region: Region = FULL_REGION,
        max_rounds: int = 64,
    ) -> tuple[NDArray[np.float32], FrameStats]:
        """Paged: render :meth:`render`'s view, fetch and load the pages it lacked, and
        render again until none is missing (:func:`wavetex.client.paging.refine`): the
        last frame and its statistics."""
        textures = self.textures
        if not isinstance(textures, PagedTextures):
            raise ValueError("refine needs a paged renderer (a budget)")
        with framebuffer(size):

            def draw() -> None:
                self.use(size, level, leading, region)
                timed_draws(self.vao, 1)

            stats = refine(textures, draw, max_rounds)
            out = read_pixels(size)
        return out[..., : self.manifest.channels], stats

    def frame_times(
        self,
        size: tuple[int, int],
        frames: int,
        level: int | None = None,
        leading: Sequence[float] = (),
        region: Region = FULL_REGION,
    ) -> list[float]:
        """Seconds per frame of ``frames`` draws of :meth:`render`'s view, each finished
        (``glFinish``), without reading back."""
        with framebuffer(size):
            self.use(size, level, leading, region)
            return timed_draws(self.vao, frames)

    def close(self) -> None:
        """Delete the program, textures and vertex array."""
        GL.glDeleteProgram(self.program)
        self.textures.delete()
        GL.glDeleteVertexArrays(1, [self.vao])

    def __enter__(self) -> QuadRenderer:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
