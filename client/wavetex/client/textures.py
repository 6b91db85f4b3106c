"""Upload a container's blobs, byte for byte, as the textures the GLSL sampler reads.

``upload(container, max_level=L)`` uploads only the prefix of each blob that levels
``0..L`` read (:func:`wavetex.encoder.plan.level_prefix`): a node texture is allocated
with just the rows of its prefix (its width, hence every node's texel, unchanged), a base
level above ``L`` or a texture with no prefix gets no texture (name 0, bound as "none"; the
sampler never reads it at levels ``<= L``). Growing a view later means uploading again.

Every texture has a sized internal format (the manifest's ``gl_internal_format``: R32F..
RGBA32F, R16F..RGBA16F from GL_HALF_FLOAT, R8I..RGBA8I from GL_BYTE, R8UI..RGBA8UI from
GL_UNSIGNED_BYTE (format version 5's fine blobs, two 4-bit coefficients a byte), RG32UI
from GL_UNSIGNED_INT; integer ones through GL_*_INTEGER), unpack alignment 1, one mip
level and GL_NEAREST filtering (integer textures are incomplete otherwise), read with
texelFetch only.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np
from OpenGL import GL
from OpenGL.raw.GL.VERSION import (  # type: ignore[attr-defined]  # not in PyOpenGL's stubs
    GL_1_0,
    GL_1_2,
)

from wavetex.encoder.container import BlobSource, Manifest, base_texture_size
from wavetex.encoder.plan import View, full_bytes, level_prefix
from wavetex.shaders import scale_uniform

_TYPES = {
    "<f4": GL.GL_FLOAT,
    "<f2": GL.GL_HALF_FLOAT,
    "|i1": GL.GL_BYTE,
    "<u4": GL.GL_UNSIGNED_INT,
    "<i4": GL.GL_INT,  # the page table (wavetex.client.paging)
    "|u1": GL.GL_UNSIGNED_BYTE,  # fine blobs (format 5), the feedback image
}
_FORMATS = (GL.GL_RED, GL.GL_RG, GL.GL_RGB, GL.GL_RGBA)
_INTEGER_FORMATS = (GL.GL_RED_INTEGER, GL.GL_RG_INTEGER, GL.GL_RGB_INTEGER, GL.GL_RGBA_INTEGER)


def _texture(
    target: int, internal: str, dtype: str, comps: int, size: tuple[int, int, int], data: memoryview
) -> int:
    """A texture of ``size`` (width, height, depth) from ``data``: rows of ``width`` texels
    of ``comps`` components of ``dtype`` (numpy dtype string), row 0 first."""
    fmt = (_INTEGER_FORMATS if internal.endswith("I") else _FORMATS)[comps - 1]
    texture = int(GL.glGenTextures(1))
    GL.glBindTexture(target, texture)
    for name in (GL.GL_TEXTURE_MIN_FILTER, GL.GL_TEXTURE_MAG_FILTER):
        GL.glTexParameteri(target, name, GL.GL_NEAREST)
    GL.glTexParameteri(target, GL.GL_TEXTURE_MAX_LEVEL, 0)
    GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
    pixels = np.frombuffer(data, np.uint8)
    # the raw entry points take the bytes as they are (the wrapped ones convert by type)
    pointer = ctypes.c_void_p(pixels.ctypes.data)
    internal_format, (width, height, depth) = getattr(GL, f"GL_{internal}"), size
    if target == GL.GL_TEXTURE_3D:
        GL_1_2.glTexImage3D(
            target, 0, internal_format, width, height, depth, 0, fmt, _TYPES[dtype], pointer
        )
    else:
        GL_1_0.glTexImage2D(
            target, 0, internal_format, width, height, 0, fmt, _TYPES[dtype], pointer
        )
    return texture


def _target(m: Manifest) -> int:
    """The base textures' target: 3D for 3D data, else 2D (1D: one row; 4D: the atlas)."""
    return GL.GL_TEXTURE_3D if m.dims == 3 else GL.GL_TEXTURE_2D


@dataclass(frozen=True)
class Textures:
    """GL texture names of one container: ``base[L]`` for levels 0..b, ``children``,
    ``coeffs[t]`` for the manifest's ``coeff_textures[t]`` and ``fine[f]`` for its
    ``fine_textures[f]`` (0: not uploaded); they render levels ``0..max_level``;
    ``nbytes``: the bytes uploaded."""

    manifest: Manifest
    base: tuple[int, ...]
    children: int
    coeffs: tuple[int, ...]
    max_level: int
    nbytes: int
    fine: tuple[int, ...] = ()

    def bind(self, program: int) -> None:
        """Bind to units 0.. (base levels, children, coefficients, fine textures) and set
        the sampler uniforms and ``wt_scales`` of ``program``, which must be in use."""
        b, c = len(self.base), len(self.coeffs)
        textures = [(_target(self.manifest), t) for t in self.base]
        textures += [(GL.GL_TEXTURE_2D, t) for t in (self.children, *self.coeffs, *self.fine)]
        for unit, (target, texture) in enumerate(textures):
            GL.glActiveTexture(GL.GL_TEXTURE0 + unit)
            GL.glBindTexture(target, texture)
        for name, first, count in (
            ("wt_base", 0, b),
            ("wt_children", b, 1),
            ("wt_coeffs", b + 1, c),
            ("wt_fine", b + 1 + c, len(self.fine)),
        ):
            if not count:
                continue
            units = np.arange(first, first + count, dtype=np.int32)
            location = GL.glGetUniformLocation(program, name)
            GL.glUniform1iv(location, count, units)  # type: ignore[arg-type]  # stubs: no ndarray
        scales = scale_uniform(self.manifest)
        if scales.size:
            location = GL.glGetUniformLocation(program, "wt_scales")
            GL.glUniform4fv(location, len(scales), scales)  # type: ignore[arg-type]  # stubs: no ndarray

    def delete(self) -> None:
        names = [*self.base, self.children, *self.coeffs, *self.fine]
        GL.glDeleteTextures(len(names), names)


def _node_texture(container: BlobSource, name: str, nbytes: int | None = None) -> int:
    """Blob ``name`` whole, or its first ``nbytes`` (whole rows; 0: no texture)."""
    s = container.manifest.blobs[name]
    nbytes = s.nbytes if nbytes is None else nbytes
    if nbytes == 0:
        return 0
    size = (s.width, nbytes // s.row_bytes, 1)
    data = container.blob_bytes(name)[:nbytes]
    return _texture(GL.GL_TEXTURE_2D, s.gl_internal_format, s.dtype, s.components, size, data)


def base_textures(container: BlobSource, levels: int) -> tuple[int, ...]:
    """The base pyramid's textures, one per level, its first ``levels`` created (the bytes
    must be there), 0 (no texture) for the others."""
    m = container.manifest
    spec, raw = m.blobs["base"], container.blob_bytes("base")
    return tuple(
        _texture(
            _target(m),
            spec.gl_internal_format,
            spec.dtype,
            spec.components,
            base_texture_size(m.level_shape(level)),
            raw[start:end],
        )
        if level < levels
        else 0
        for level, (start, end) in enumerate(spec.level_ranges)
    )


def upload(
    container: BlobSource, max_level: int | None = None, view: View | None = None
) -> Textures:
    """Create the textures of ``container`` in the current context: every blob whole
    (``max_level=None``), or the prefix that renders levels ``0..max_level``. A streamed
    container first fetches what they need (of ``view`` only, when given:
    :meth:`~wavetex.encoder.container.BlobSource.require`)."""
    m = container.manifest
    container.require(m.levels if max_level is None else max_level, view)
    if max_level is None:
        need: dict[str, int] = {}
        bases, max_level, nbytes = m.base_levels + 1, m.levels, full_bytes(m)
    else:
        prefix = level_prefix(m, max_level)
        need, bases, nbytes = prefix.blobs, prefix.base_levels, prefix.nbytes
    base = base_textures(container, bases)
    children = _node_texture(container, "children", need.get("children"))
    coeffs = tuple(_node_texture(container, t.blob, need.get(t.blob)) for t in m.coeff_textures)
    fine = tuple(_node_texture(container, f.blob, need.get(f.blob)) for f in m.fine_textures)
    return Textures(m, base, children, coeffs, max_level, nbytes, fine)
