"""pyrender with wavetex-textured meshes: a :class:`WavetexRenderer` draws the meshes given
a :class:`Shading` with that shading's fragment shader (which calls ``wt_sample``) and
leaves every other mesh to pyrender's own shaders and lighting.

The hook is a subclass of ``pyrender.Renderer`` (pyrender-maintained 1.0.1) overriding two
methods: ``_get_primitive_program`` returns, for a tagged primitive in the colour pass, a
program of pyrender's ``mesh.vert`` (with pyrender's vertex-attribute defines) and the
shading's fragment shader; ``_bind_and_draw_primitive`` binds the container's textures to
the top texture units (``GL_MAX_COMBINED_TEXTURE_IMAGE_UNITS - n`` up: pyrender hands out
units from 0), sets the shading's uniforms, its blend and depth state, and draws inside a
``GL_SAMPLES_PASSED`` query (so frames report how many fragments sampled). pyrender's
light and camera uniforms reach the shading's program as they reach its own.

Notes on pyrender: ``ShaderProgram.set_uniform`` silently ignores values other than
Python ``float``/``int`` and numpy arrays (so numpy scalars are converted here), and
``pyrender.Texture`` (unsized formats, flipped rows) is never used for tree data: the
textures come from :func:`wavetex.client.textures.upload`.
"""

from __future__ import annotations

import ctypes
import os
from dataclasses import dataclass, field
from importlib.resources import files
from typing import Any, Literal, cast

import numpy as np
import pyrender
from numpy.typing import NDArray
from OpenGL import GL
from pyrender.constants import BufFlags, ProgramFlags, RenderFlags
from pyrender.shader_program import ShaderProgram

from wavetex.client.paging import PagedTextures
from wavetex.client.quad import framebuffer, link_program, read_pixels
from wavetex.client.textures import Textures
from wavetex.shaders import scale_uniform

Uniform = float | int | NDArray
_FRAGMENT = "<wavetex fragment>"
_VERTEX = os.path.join(os.path.dirname(pyrender.__file__), "shaders", "mesh.vert")
_NOT_COLOR = RenderFlags.DEPTH_ONLY | RenderFlags.FLAT | RenderFlags.SEG
# pyrender's vertex buffer order: attribute locations 1.. follow these flags
_ATTRIBUTES = (
    (BufFlags.NORMAL, "NORMAL_LOC"),
    (BufFlags.TANGENT, "TANGENT_LOC"),
    (BufFlags.TEXCOORD_0, "TEXCOORD_0_LOC"),
    (BufFlags.TEXCOORD_1, "TEXCOORD_1_LOC"),
    (BufFlags.COLOR_0, "COLOR_0_LOC"),
    (BufFlags.JOINTS_0, "JOINTS_0_LOC"),
    (BufFlags.WEIGHTS_0, "WEIGHTS_0_LOC"),
)


def scene_glsl(name: str) -> str:
    """The text of ``shaders/<name>`` (package ``wavetex.shaders``)."""
    return files("wavetex.shaders").joinpath(name).read_text(encoding="utf-8")


@dataclass(eq=False)
class Shading:
    """How a wavetex mesh is drawn: ``fragment`` is a whole fragment shader (the sampler of
    ``textures``' container, then the scene code; it reads pyrender's ``frag_position`` etc.
    and writes ``frag_color``); ``uniforms`` are set before each draw; ``blend``: "opaque"
    or "premultiplied" (GL_ONE, GL_ONE_MINUS_SRC_ALPHA, no depth writes);
    ``samples_per_fragment``: ``wt_sample`` calls per fragment (for the statistics)."""

    fragment: str
    textures: Textures | PagedTextures
    uniforms: dict[str, Uniform] = field(default_factory=dict)
    blend: Literal["opaque", "premultiplied"] = "opaque"
    samples_per_fragment: int = 1


class _Program(ShaderProgram):
    """pyrender's mesh.vert (pyrender's ``defines``) with a wavetex fragment shader."""

    _program_id: int | None
    _vao_id: int | None

    def __init__(self, shading: Shading, defines: dict[str, int]) -> None:
        super().__init__(_VERTEX, _FRAGMENT, None, defines)
        self.shading = shading

    def _load(self, shader_filename: str) -> str:
        if shader_filename == _FRAGMENT:
            return self.shading.fragment
        return str(super()._load(shader_filename))

    def _add_to_context(self) -> None:
        # PyOpenGL's compileProgram validates with every sampler on unit 0, which fails for
        # the sampler's mixed sampler types: link without that validation
        self._program_id = link_program(self._load(_VERTEX), self._load(_FRAGMENT))
        self._vao_id = int(GL.glGenVertexArrays(1))

    def _remove_from_context(self) -> None:
        if self._program_id is not None:
            GL.glDeleteProgram(self._program_id)
            GL.glDeleteVertexArrays(1, [self._vao_id])
            self._program_id = self._vao_id = None


def _python(value: Uniform) -> Uniform:
    """numpy scalars as Python numbers (pyrender's set_uniform drops them silently)."""
    if isinstance(value, np.ndarray):
        return value if value.ndim else value.item()
    return value.item() if isinstance(value, np.generic) else value


def texture_units(textures: Textures | PagedTextures) -> int:
    """Texture units the sampler of ``textures`` uses: base levels, children, coefficients,
    fine textures (paged: and the page table)."""
    if isinstance(textures, PagedTextures):
        return textures.units()
    return len(textures.base) + 1 + len(textures.coeffs) + len(textures.fine)


def bind_textures(textures: Textures | PagedTextures, program: int, first_unit: int) -> None:
    """As ``Textures.bind`` but on units ``first_unit..``: bind the base levels, children,
    coefficient and fine textures and set ``wt_base``, ``wt_children``, ``wt_coeffs``,
    ``wt_fine`` and ``wt_scales`` of ``program`` (in use); paged textures
    (:mod:`wavetex.client.paging`) also the page table and the feedback image (image unit 0)."""
    if isinstance(textures, PagedTextures):
        textures.bind(program, first_unit)
        return
    m, b = textures.manifest, len(textures.base)
    base_target = GL.GL_TEXTURE_3D if m.dims == 3 else GL.GL_TEXTURE_2D
    names = [(base_target, t) for t in textures.base]
    names += [(GL.GL_TEXTURE_2D, t) for t in (textures.children, *textures.coeffs, *textures.fine)]
    for unit, (target, texture) in enumerate(names, first_unit):
        GL.glActiveTexture(GL.GL_TEXTURE0 + unit)
        GL.glBindTexture(target, texture)
    for name, first, count in (
        ("wt_base", first_unit, b),
        ("wt_children", first_unit + b, 1),
        ("wt_coeffs", first_unit + b + 1, len(textures.coeffs)),
        ("wt_fine", first_unit + b + 1 + len(textures.coeffs), len(textures.fine)),
    ):
        location = GL.glGetUniformLocation(program, name)
        if location >= 0 and count:
            GL.glUniform1iv(location, count, list(range(first, first + count)))
    scales = scale_uniform(m)
    location = GL.glGetUniformLocation(program, "wt_scales")
    if scales.size and location >= 0:
        GL.glUniform4fv(location, len(scales), cast(Any, scales))  # (k, 4) float32
    GL.glActiveTexture(GL.GL_TEXTURE0)


class WavetexRenderer(pyrender.Renderer):
    """A ``pyrender.Renderer`` (in the current context) that draws the meshes given to
    :meth:`shade` with their :class:`Shading`. Render with ``RenderFlags.OFFSCREEN``."""

    def __init__(self, width: int, height: int) -> None:
        super().__init__(width, height)
        self._shadings: dict[int, tuple[Any, Shading]] = {}
        self._wt_programs: dict[tuple[int, tuple[tuple[str, int], ...]], _Program] = {}
        self._queries: list[tuple[int, int]] = []

    def shade(self, mesh: pyrender.Mesh, shading: Shading) -> None:
        """Draw every primitive of ``mesh`` with ``shading``."""
        for primitive in mesh.primitives:
            self._shadings[id(primitive)] = (primitive, shading)

    def take_fragments(self) -> tuple[int, int]:
        """(fragments, wt_sample calls) of the wavetex draws since the last call (reads the
        queries: waits for the GPU). Multisampled targets count samples: divided here."""
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self._main_fb_ms or 0)
        per_pixel = max(int(GL.glGetIntegerv(GL.GL_SAMPLES)), 1)
        fragments = samples = 0
        for query, per_fragment in self._queries:
            count = int(GL.glGetQueryObjectuiv(query, GL.GL_QUERY_RESULT)) // per_pixel
            fragments, samples = fragments + count, samples + count * per_fragment
            GL.glDeleteQueries(1, [query])
        self._queries.clear()
        return fragments, samples

    def _get_primitive_program(self, primitive: Any, flags: int, program_flags: int) -> Any:
        entry = self._shadings.get(id(primitive))
        if entry is None or not program_flags & ProgramFlags.USE_MATERIAL or flags & _NOT_COLOR:
            return super()._get_primitive_program(primitive, flags, program_flags)
        shading = entry[1]
        defines, location = {}, 1
        for flag, name in _ATTRIBUTES:
            if primitive.buf_flags & flag:
                defines[name], location = location, location + 1
        defines["INST_M_LOC"] = location
        key = (id(shading), tuple(sorted(defines.items())))
        program = self._wt_programs.get(key)
        if program is None:
            program = self._wt_programs[key] = _Program(shading, defines)
        if not program._in_context():
            program._add_to_context()
        return program

    def _bind_and_draw_primitive(self, primitive: Any, pose: Any, program: Any, flags: int) -> None:
        if not isinstance(program, _Program):
            super()._bind_and_draw_primitive(primitive, pose, program, flags)
            return
        shading = program.shading
        program.set_uniform("M", pose)
        primitive._bind()
        units = int(GL.glGetIntegerv(GL.GL_MAX_COMBINED_TEXTURE_IMAGE_UNITS))
        assert program._program_id is not None  # in the context: _get_primitive_program
        bind_textures(
            shading.textures, program._program_id, units - texture_units(shading.textures)
        )
        for name, value in shading.uniforms.items():
            program.set_uniform(name, _python(value))
        GL.glPolygonMode(GL.GL_FRONT_AND_BACK, GL.GL_FILL)
        GL.glDisable(GL.GL_CULL_FACE)
        GL.glEnable(GL.GL_BLEND)
        if shading.blend == "premultiplied":
            GL.glBlendFunc(GL.GL_ONE, GL.GL_ONE_MINUS_SRC_ALPHA)
            GL.glDepthMask(GL.GL_FALSE)
        else:
            GL.glBlendFunc(GL.GL_ONE, GL.GL_ZERO)
        query = int(np.ravel(GL.glGenQueries(1))[0])
        GL.glBeginQuery(GL.GL_SAMPLES_PASSED, query)
        count = len(primitive.poses) if primitive.poses is not None else 1
        if primitive.indices is not None:
            GL.glDrawElementsInstanced(
                primitive.mode,
                primitive.indices.size,
                GL.GL_UNSIGNED_INT,
                ctypes.c_void_p(0),
                count,
            )
        else:
            GL.glDrawArraysInstanced(primitive.mode, 0, len(primitive.positions), count)
        GL.glEndQuery(GL.GL_SAMPLES_PASSED)
        self._queries.append((query, shading.samples_per_fragment))
        GL.glDepthMask(GL.GL_TRUE)
        primitive._unbind()

    def delete(self) -> None:
        for program in self._wt_programs.values():
            program.delete()
        self._wt_programs.clear()
        for query, _ in self._queries:
            GL.glDeleteQueries(1, [query])
        self._queries.clear()
        super().delete()


def draw_fullscreen(fragment: str, size: tuple[int, int], setup: Any = None) -> NDArray:
    """Run ``fragment`` (a whole fragment shader writing one ``vec4``) over a full-screen
    quad into an RGBA32F target of ``size = (width, height)``; ``setup(program)`` may set
    uniforms and bind textures first. Returns ``(height, width, 4)`` float32, row 0 = the
    bottom row (pixel ``(x, y)`` has ``gl_FragCoord.xy = (x, y) + 0.5``)."""
    vertex = "#version 330 core\n" + scene_glsl("quad_vertex.glsl")
    program = link_program(vertex, fragment)
    vao = int(GL.glGenVertexArrays(1))
    try:
        with framebuffer(size):
            GL.glDisable(GL.GL_BLEND)
            GL.glDisable(GL.GL_DEPTH_TEST)
            GL.glUseProgram(program)
            if setup is not None:
                setup(program)
            GL.glBindVertexArray(vao)
            GL.glDrawArrays(GL.GL_TRIANGLE_STRIP, 0, 4)
            return read_pixels(size)
    finally:
        GL.glDeleteVertexArrays(1, [vao])
        GL.glDeleteProgram(program)
