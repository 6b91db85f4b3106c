"""wavetex.shaders: the GLSL sampler of ``.wct`` containers (format version 5).

``sampler_source(manifest)`` returns GLSL that defines ``vec4 wt_sample(WT_VEC uv)`` and
``vec4 wt_sample_lod(WT_VEC uv, int level)`` for that container: the ``#version`` line, a
``#define`` block built from the manifest (so only what the dataset uses is compiled) and
``sampler.glsl``. ``uv`` is in texture order (x = the last array axis), ``[0, 1]`` over the
valid extent. Uniforms to set (all prefixed ``wt_``):

- ``wt_base[0..b]``: the base pyramid levels, ``sampler2D`` (1D, 2D, 4D atlas) or
  ``sampler3D`` (3D), float textures of the ``base`` blob's level ranges.
- ``wt_coeffs[t]``: blob ``coeff_textures[t]``, ``sampler2D`` (f32, f16) or ``isampler2D``
  (u8); ``wt_children``: the ``children`` blob, ``usampler2D`` (RG32UI). All texelFetch'ed.
- ``wt_fine[f]`` (format version 5, ``fine_levels`` > 0): blob ``fine_textures[f]``,
  ``usampler2D`` (R8UI..RGBA8UI, two 4-bit coefficients a byte), texelFetch'ed at the
  fine levels instead of ``wt_coeffs`` (``WT_FINE_LEVELS``, ``WT_FINE_LEVEL`` the first
  fine node level counted from b, ``WT_FINE_START`` its first node row; all compiled out
  when ``fine_levels`` is 0). Not with ``pages=`` (refused: ``ValueError``).
- ``wt_scales``: ``vec4[node levels * textures]`` from :func:`scale_uniform` (f16, u8; a
  fine level's row holds its 4-bit steps).
- paged (``pages=``, :mod:`wavetex.client.paging`): ``wt_children`` and ``wt_coeffs[t]`` are
  page caches (page slot ``s`` in row ``s``), ``wt_page_table`` an ``isampler2D`` (R32I: slot
  or -1 per page), and with ``feedback=True`` ``wt_feedback`` an R8UI ``uimage2D`` on image
  unit 0 (GLSL 4.20, or 3.30 with GL_ARB_shader_image_load_store; not GLSL ES 3.00).

``wt_sample*`` return the data channels in source units (the value transform's inverse
applied, ``WT_ASINH`` and ``WT_LOG_SCALE``); with nodata the mask channel comes back raw in
component ``WT_MASK_CHANNEL`` (-1 without nodata) and ``bool wt_valid(vec4 v)`` tells a
void sample (mask < 0.5). ``WT_DATA_CHANNELS`` counts the data channels.

The facts of the format come from the encoder's format layer, not from this text: the
child word size (``WT_WORD_BITS``, :data:`wavetex.encoder.tree.WORD_BITS`), the first
group (:attr:`~wavetex.encoder.container.Manifest.first_group`) and the opponent inverse
(``WT_OPPONENT_INVERSE``, :data:`wavetex.encoder.color.OPPONENT_INVERSE`); the walk
itself is written here independently of the numpy and ONNX decoders.
"""

from __future__ import annotations

import math
from importlib.resources import files

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.color import OPPONENT_INVERSE
from wavetex.encoder.container import QUANTS, Manifest
from wavetex.encoder.plan import PageLayout
from wavetex.encoder.tree import WORD_BITS, WORD_SHIFT
from wavetex.encoder.vocabulary import FILTERS, Filter

GLSL_VERSION = "330 core"


def _glsl(name: str) -> str:
    return files(__package__).joinpath(name).read_text(encoding="utf-8")


def defines(
    m: Manifest,
    filter: Filter = "nearest",
    max_level: int | None = None,
    early_exit: bool = True,
    pages: PageLayout | None = None,
    feedback: bool = False,
) -> dict[str, str]:
    """The ``WT_`` macros of ``m``, name -> value (``WT_SHAPE`` in texture order);
    ``max_level``: the finest level uploaded, the bound of ``wt_level`` (default: all);
    ``early_exit=False`` adds ``WT_NO_EARLY_EXIT``: the walk goes on through the zero group
    (same values, more fetches; for benchmarks). ``pages``: the paged sampler
    (``WT_PAGED``, ``WT_PAGE_SHIFT``, ``WT_PAGE_COUNT``, ``WT_PAGE_TABLE_WIDTH_LOG2``:
    :mod:`wavetex.client.paging`), with ``feedback`` also ``WT_FEEDBACK``."""
    if feedback and pages is None:
        raise ValueError("feedback needs pages")
    if pages is not None and m.fine_levels:
        raise ValueError("the paged sampler does not read 4-bit fine levels (format 5) yet")
    paged = {}
    if pages is not None:
        paged = {
            "WT_PAGED": "1",
            "WT_PAGE_SHIFT": str(pages.shift),
            "WT_PAGE_COUNT": str(pages.count),
            "WT_PAGE_TABLE_WIDTH_LOG2": str(pages.table_width.bit_length() - 1),
            **({"WT_FEEDBACK": "1"} if feedback else {}),
        }
    if filter not in FILTERS:
        raise ValueError(f"unknown filter {filter!r}")
    shape = (*reversed(m.shape), *(1,) * (4 - m.dims))
    calls = " ".join(
        f"WT_COEFF({i}, {t.first}, {t.components}, {t.levels})"
        for i, t in enumerate(m.coeff_textures)
        if t.levels > 0
    )
    return {
        "WT_DIMS": str(m.dims),
        "WT_CHANNELS": str(m.channels),
        "WT_DATA_CHANNELS": str(m.data_channels),
        "WT_MASK_CHANNEL": str(-1 if m.mask_channel is None else m.mask_channel),
        "WT_ASINH": str(int(m.transform["type"] == "asinh")),
        "WT_LOG_SCALE": _float(_log_scale(m)),
        "WT_LEVELS": str(m.levels),
        "WT_MAX_LEVEL": str(m.levels if max_level is None else max_level),
        "WT_BASE_LEVELS": str(m.base_levels),
        "WT_NODE_LEVELS": str(len(m.level_nodes)),
        "WT_SHAPE": f"ivec4({', '.join(map(str, shape))})",
        **{f"WT_QUANT_{q.upper()}": str(int(m.quant == q)) for q in QUANTS},
        "WT_TEXTURE_WIDTH_LOG2": str(m.texture_width.bit_length() - 1),
        "WT_CHILDREN_WIDTH_LOG2": str(m.blobs["children"].width.bit_length() - 1),
        "WT_FIRST_GROUP": str(m.first_group),
        "WT_WORD_BITS": str(WORD_BITS),
        "WT_WORD_SHIFT": str(WORD_SHIFT),
        "WT_COEFF_TEXTURES": str(len(m.coeff_textures)),
        "WT_COEFF_CALLS": calls,
        **_fine_defines(m),
        "WT_BASE_CASES": " ".join(f"WT_BASE_CASE({i})" for i in range(m.base_levels + 1)),
        "WT_OPPONENT": str(int(m.color_transform == "opponent")),
        "WT_OPPONENT_INVERSE": _mat3(OPPONENT_INVERSE),
        "WT_LINEAR": str(int(filter == "linear")),
        **({} if early_exit else {"WT_NO_EARLY_EXIT": "1"}),
        **paged,
    }


def _fine_defines(m: Manifest) -> dict[str, str]:
    """The macros of format version 5's fine levels: ``WT_FINE_LEVELS`` (0: the fine code
    is compiled out), ``WT_FINE_LEVEL`` (the first fine node level, counted from b),
    ``WT_FINE_START`` (its first node row), ``WT_FINE_TEXTURES`` and ``WT_FINE_CALLS``:
    ``WT_FINE(f, t, first, components, levels)`` per fine texture ``f``, ``t`` the
    coefficient texture of the same class (its ``wt_scales`` entries)."""
    index = {t.first: i for i, t in enumerate(m.coeff_textures)}
    calls = " ".join(
        f"WT_FINE({i}, {index[f.first]}, {f.first}, {f.components}, {f.levels})"
        for i, f in enumerate(m.fine_textures)
    )
    return {
        "WT_FINE_LEVELS": str(m.fine_levels),
        "WT_FINE_LEVEL": str(len(m.level_nodes) - m.fine_levels),
        "WT_FINE_START": str(m.fine_start),
        "WT_FINE_TEXTURES": str(len(m.fine_textures)),
        "WT_FINE_CALLS": calls,
    }


def _log_scale(m: Manifest) -> float:
    """``ln s`` of an asinh transform, rounded to float32 as every decoder uses it (0 else)."""
    if m.transform["type"] != "asinh":
        return 0.0
    return float(np.float32(math.log(m.transform["scale"])))


def _float(value: float) -> str:
    """A GLSL float literal that parses back to ``value`` (a float32) exactly."""
    text = repr(float(value))
    return text if any(c in text for c in ".e") else text + ".0"


def _mat3(matrix: NDArray[np.float32]) -> str:
    """GLSL ``mat3`` of a ``(3, 3)`` matrix: ``WT_OPPONENT_INVERSE * v`` is ``matrix @ v``
    (GLSL's constructor takes columns)."""
    return f"mat3({', '.join(repr(float(v)) for v in matrix.T.reshape(-1))})"


def define_block(
    m: Manifest,
    filter: Filter = "nearest",
    max_level: int | None = None,
    early_exit: bool = True,
    pages: PageLayout | None = None,
    feedback: bool = False,
) -> str:
    """``#define`` lines for :func:`defines`."""
    items = defines(m, filter, max_level, early_exit, pages, feedback).items()
    return "".join(f"#define {k} {v}\n" for k, v in items)


def _extensions(version: str, feedback: bool) -> str:
    """``#extension`` lines the sampler needs at ``version``: image stores for the
    feedback before GLSL 4.20 (desktop)."""
    number = int(version.split()[0])
    if feedback and not version.endswith("es") and number < 420:
        return "#extension GL_ARB_shader_image_load_store : require\n"
    return ""


def sampler_source(
    m: Manifest,
    filter: Filter = "nearest",
    version: str = GLSL_VERSION,
    max_level: int | None = None,
    early_exit: bool = True,
    pages: PageLayout | None = None,
    feedback: bool = False,
) -> str:
    """The whole sampler for ``m``: ``#version``, the defines, then ``sampler.glsl``; append
    the shader that calls ``wt_sample``. ``version``: ``"330 core"`` or ``"300 es"`` (or later).
    ``pages``, ``feedback``: the paged sampler (:func:`defines`)."""
    block = define_block(m, filter, max_level, early_exit, pages, feedback)
    head = f"#version {version}\n{_extensions(version, feedback)}"
    return f"{head}{block}{_glsl('sampler.glsl')}"


def quad_sources(
    m: Manifest,
    filter: Filter = "nearest",
    version: str = GLSL_VERSION,
    max_level: int | None = None,
    early_exit: bool = True,
    pages: PageLayout | None = None,
    feedback: bool = False,
) -> tuple[str, str]:
    """Vertex and fragment shader of the full-screen quad (``quad_fragment.glsl``)."""
    sampler = sampler_source(m, filter, version, max_level, early_exit, pages, feedback)
    fragment = sampler + _glsl("quad_fragment.glsl")
    return quad_vertex_source(version), fragment


def quad_vertex_source(version: str = GLSL_VERSION) -> str:
    """The full-screen quad's vertex shader (a 4-vertex triangle strip, no buffers)."""
    return f"#version {version}\n{_glsl('quad_vertex.glsl')}"


def scale_uniform(m: Manifest) -> NDArray[np.float32]:
    """``wt_scales``: ``(node levels * textures, 4)`` float32, row ``l * T + t`` holding the
    scales of texture ``t``'s coefficients at node level ``b + l`` (zero-padded)."""
    # not m.scale_array(): it cannot reshape the empty scales of a tree-less container
    scales = np.asarray(m.scales, np.float32).reshape(len(m.level_nodes), m.coefficients)
    out = np.zeros((len(m.level_nodes), len(m.coeff_textures), 4), np.float32)
    for i, t in enumerate(m.coeff_textures):
        out[:, i, : t.components] = scales[:, t.first : t.first + t.components]
    return out.reshape(-1, 4)
