"""The paged sampler's GLSL text (``WT_PAGED``, ``WT_FEEDBACK``): its defines, its
extension line, its names; and that paging without feedback compiles as GLSL ES 3.00
while the default (unpaged) source carries nothing of it."""

from __future__ import annotations

import importlib

import pytest

from tests.shaders.test_shader_source import _globals, _manifest
from wavetex.client.context import GLUnavailable, HeadlessContext
from wavetex.encoder.plan import PageLayout
from wavetex.shaders import defines, quad_sources, sampler_source


def test_paged_defines():
    m = _manifest((37, 53), 3, threshold=0.01, quant="u8", base_levels=1)
    layout = PageLayout(m, 64)
    d = defines(m, pages=layout, feedback=True)
    assert d["WT_PAGED"] == "1" and d["WT_FEEDBACK"] == "1"
    assert 1 << int(d["WT_PAGE_SHIFT"]) == 64
    assert int(d["WT_PAGE_COUNT"]) == layout.count == -(-m.node_count // 64)
    assert 1 << int(d["WT_PAGE_TABLE_WIDTH_LOG2"]) == layout.table_width
    assert layout.table_width * layout.table_height >= layout.count
    assert "WT_PAGED" not in defines(m) and "WT_FEEDBACK" not in defines(m, pages=layout)
    with pytest.raises(ValueError, match="feedback needs pages"):
        defines(m, feedback=True)


def test_feedback_needs_image_stores_before_glsl_420():
    m = _manifest((37, 53), 1, threshold=0.01, quant="f16")
    layout = PageLayout(m, 32)
    ext = "#extension GL_ARB_shader_image_load_store : require\n"
    assert sampler_source(m, pages=layout, feedback=True).startswith("#version 330 core\n" + ext)
    assert ext not in sampler_source(m, version="450 core", pages=layout, feedback=True)
    assert ext not in sampler_source(m, pages=layout)
    default = sampler_source(m, version="300 es")
    assert "#define WT_PAGED" not in default and ext not in default


@pytest.mark.parametrize("feedback", [False, True])
def test_paged_globals_are_prefixed(feedback: bool):
    m = _manifest((9, 10, 11), 1, threshold=0.02, quant="u8", base_levels=1)
    names = _globals(quad_sources(m, "linear", pages=PageLayout(m, 32), feedback=feedback)[1])
    assert names - {"main"} and all(n.startswith(("wt_", "WT_")) for n in names - {"main"})
    # the parser sees #if'ed-out declarations too, so the names are there either way
    assert {"wt_page_table", "wt_feedback", "wt_slot", "WT_NODE_AT"} <= names


@pytest.mark.gl
def test_paged_sampler_without_feedback_compiles_as_glsl_es_300(gl: HeadlessContext):
    """The WebGL2 viewer's path: page table, no image stores."""
    quad = importlib.import_module("wavetex.client.quad")
    try:
        es = HeadlessContext(es=True)
    except GLUnavailable as exc:
        pytest.skip(f"no OpenGL ES 3 context: {exc}")
    try:
        for shape in [(37, 53), (9, 10, 11), (5, 6, 7, 4)]:
            m = _manifest(shape, 1, threshold=0.02, quant="f16", base_levels=1)
            layout = PageLayout(m, 32)
            program = quad.link_program(*quad_sources(m, "linear", "300 es", pages=layout))
            assert program > 0
            with pytest.raises(quad.ShaderError):  # image stores: not in GLSL ES 3.00
                quad.link_program(*quad_sources(m, "nearest", "300 es", None, True, layout, True))
    finally:
        es.close()
