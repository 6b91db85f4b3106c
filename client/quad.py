"""The quad renderer: ``wt_sample_lod`` on a full-screen quad into an RGBA32F target.

Pixel ``(x, y)`` of a ``(width, height)`` render samples the pixel centre,
``uv = ((x, y) + 0.5) / (width, height)`` in texture order; read back as ``(height, width,
C)`` float32 (row ``y`` = pixel row ``y``, from the bottom), so for 2D data row ``y`` runs
along array axis 0 and column ``x`` along axis 1. 3D and 4D data are sampled at fixed
coordinates of their leading array axes (see :func:`pixel_points`).
"""

from __future__ import annotations

import ctypes
from collections.abc import Sequence
from types import TracebackType

import numpy as np
from numpy.typing import NDArray
from OpenGL import GL
from OpenGL.raw.GL.VERSION import GL_1_0

from wavetex.client.textures import upload
from wavetex.encoder.container import Container
from wavetex.shaders import GLSL_VERSION, Filter, quad_sources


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


def pixel_points(dims: int, size: tuple[int, int], leading: Sequence[float] = ()) -> NDArray:
    """The points a ``size = (width, height)`` render samples, ``(height, width, dims)``
    float64 in array axis order: ``(*leading, (y + 0.5) / height, (x + 0.5) / width)`` at
    ``[y, x]``; ``leading`` holds the ``dims - 2`` coordinates of axes 0.. (3D, 4D). 1D:
    ``(x + 0.5) / width`` in every row."""
    _check_leading(dims, leading)
    width, height = size
    y, x = np.meshgrid((np.arange(height) + 0.5) / height, (np.arange(width) + 0.5) / width)
    grid = [y.T, x.T] if dims > 1 else [x.T]
    return np.stack([np.full((height, width), u) for u in leading] + grid, axis=-1)


class QuadRenderer:
    """A container's textures and quad program in the current context.

    ``filter`` is compiled in (``"nearest"`` or ``"linear"``), as in ``wt_sample``;
    ``version`` is the GLSL ``#version`` of the shaders.
    """

    def __init__(
        self, container: Container, filter: Filter = "nearest", version: str = GLSL_VERSION
    ) -> None:
        self.manifest = container.manifest
        self.program = link_program(*quad_sources(self.manifest, filter, version))
        self.textures = upload(container)
        self.vao = int(GL.glGenVertexArrays(1))

    def render(
        self, size: tuple[int, int], level: int | None = None, leading: Sequence[float] = ()
    ) -> NDArray[np.float32]:
        """Sample level ``level`` (default: the finest) at :func:`pixel_points` of ``size``
        ``(width, height)``: ``(height, width, C)`` float32."""
        m = self.manifest
        width, height = size
        _check_leading(m.dims, leading)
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
            GL.glUseProgram(self.program)
            self.textures.bind(self.program)
            zw = (*reversed(leading), 0.0, 0.0)[:2]  # uv.z, uv.w: axes n-3, n-4
            for name, setter, values in (
                ("wt_quad_size", GL.glUniform2f, (width, height)),
                ("wt_quad_zw", GL.glUniform2f, zw),
                ("wt_quad_level", GL.glUniform1i, (m.levels if level is None else level,)),
            ):
                setter(GL.glGetUniformLocation(self.program, name), *values)
            GL.glBindVertexArray(self.vao)
            GL.glDrawArrays(GL.GL_TRIANGLE_STRIP, 0, 4)
            out = np.empty((height, width, 4), np.float32)
            GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
            GL_1_0.glReadPixels(
                0, 0, width, height, GL.GL_RGBA, GL.GL_FLOAT, ctypes.c_void_p(out.ctypes.data)
            )
        finally:
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, 0)
            GL.glDeleteFramebuffers(1, [fbo])
            GL.glDeleteRenderbuffers(1, [color])
        return out[..., : m.channels]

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
