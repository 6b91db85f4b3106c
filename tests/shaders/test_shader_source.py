"""The sampler's GLSL text, without a GL context: its #define block and its names."""

from __future__ import annotations

import re
from functools import cache

import numpy as np
import pytest

from wavetex.encoder.color import OPPONENT_INVERSE
from wavetex.encoder.container import Manifest
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.tree import WORD_BITS
from wavetex.shaders import (
    define_block,
    defines,
    quad_sources,
    sampler_source,
    scale_uniform,
)


@cache
def _manifest(shape: tuple[int, ...], channels: int, **options: object) -> Manifest:
    rng = np.random.default_rng(3)
    data = (rng.random((*shape, channels)) + np.linspace(0, 1, shape[-1])[:, None]) * 0.5
    return encode(data.astype(np.float32), EncodeOptions(**options)).manifest


def _chroma_dropped() -> Manifest:
    """Gray noise plus a faint chroma ramp, base 3: the chroma textures keep no level."""
    rng = np.random.default_rng(0)
    ramp = np.linspace(0, 0.1, 53)[None, :, None] * np.array([1, 0, -1])
    data = (np.repeat(rng.random((37, 53, 1)), 3, axis=-1) + ramp).astype(np.float32)
    return encode(data, EncodeOptions(threshold=0.05, quant="u8", base_levels=3)).manifest


def _globals(source: str) -> set[str]:
    """Names the source declares at file scope: macros, functions, variables."""
    names = set(re.findall(r"^\s*#\s*define\s+(\w+)", source, re.M))
    text = re.sub(r"//[^\n]*|/\*.*?\*/", "", source, flags=re.S)
    text = re.sub(r"^\s*#[^\n]*", "", text, flags=re.M)
    depth, top = 0, []
    for ch in text:  # drop function bodies
        depth += (ch == "{") - (ch == "}")
        if depth == 0 and ch not in "{}":
            top.append(ch)
    heads = re.compile(r"\w+\s+(\w+)\s*\([^)]*\)")
    scope = "".join(top)
    names |= set(heads.findall(scope))
    for statement in heads.sub(";", scope).split(";"):
        words = re.sub(r"\[[^\]]*\]|=.*", "", statement, flags=re.S).split()
        if words and words[0] != "precision":
            names.add(words[-1])
    return names


def test_defines_describe_the_manifest():
    m = _manifest((37, 53), 3, threshold=0.01, quant="u8", base_levels=1, color="opponent")
    d = defines(m, "linear")
    assert d["WT_DIMS"] == "2" and d["WT_CHANNELS"] == "3"
    assert d["WT_SHAPE"] == "ivec4(53, 37, 1, 1)"  # texture order: x = the last array axis
    assert (d["WT_LEVELS"], d["WT_BASE_LEVELS"], d["WT_NODE_LEVELS"]) == ("6", "1", "5")
    assert (d["WT_QUANT_F32"], d["WT_QUANT_F16"], d["WT_QUANT_U8"]) == ("0", "0", "1")
    assert 1 << int(d["WT_TEXTURE_WIDTH_LOG2"]) == m.texture_width
    assert 1 << int(d["WT_CHILDREN_WIDTH_LOG2"]) == m.blobs["children"].width
    assert int(d["WT_FIRST_GROUP"]) == 4 + 2 * 2 == m.level_nodes[1][0]  # Z + roots of S[1]
    assert int(d["WT_FIRST_GROUP"]) == m.first_group
    assert (d["WT_WORD_BITS"], d["WT_WORD_SHIFT"]) == (str(WORD_BITS), "5")
    inverse = [float(v) for v in d["WT_OPPONENT_INVERSE"].removeprefix("mat3(")[:-1].split(",")]
    assert np.array_equal(np.reshape(inverse, (3, 3)).T, OPPONENT_INVERSE)  # columns
    assert d["WT_COEFF_TEXTURES"] == str(len(m.coeff_textures))
    calls = [
        f"WT_COEFF({i}, {t.first}, {t.components}, {t.levels})"
        for i, t in enumerate(m.coeff_textures)
    ]
    assert d["WT_COEFF_CALLS"] == " ".join(calls)
    assert d["WT_BASE_CASES"] == "WT_BASE_CASE(0) WT_BASE_CASE(1)"
    assert (d["WT_OPPONENT"], d["WT_LINEAR"]) == ("1", "1")
    assert defines(m)["WT_LINEAR"] == "0"
    assert define_block(m) == "".join(f"#define {k} {v}\n" for k, v in defines(m).items())


def test_shapes_in_texture_order():
    assert defines(_manifest((300,), 1, lossless=True))["WT_SHAPE"] == "ivec4(300, 1, 1, 1)"
    m3 = _manifest((9, 10, 11), 1, lossless=True)
    assert defines(m3)["WT_SHAPE"] == "ivec4(11, 10, 9, 1)"
    m4 = _manifest((5, 6, 7, 4), 2, lossless=True)
    assert defines(m4)["WT_SHAPE"] == "ivec4(4, 7, 6, 5)"


def test_only_textures_with_levels_are_read():
    m = _chroma_dropped()
    assert [t.levels for t in m.coeff_textures] == [3, 0, 0]
    assert defines(m)["WT_COEFF_CALLS"] == "WT_COEFF(0, 0, 3, 3)"
    assert defines(m)["WT_COEFF_TEXTURES"] == "3"  # all are bound, two never sampled


def test_sources_are_version_defines_then_glsl():
    m = _manifest((37, 53), 3, lossless=True)
    source = sampler_source(m)
    assert source.startswith(f"#version 330 core\n{define_block(m)}// wavetex sampler")
    assert sampler_source(m, "linear", "300 es").startswith("#version 300 es\n")
    vertex, fragment = quad_sources(m, "linear", "300 es")
    assert vertex.startswith("#version 300 es\n") and "WT_" not in vertex
    assert fragment.startswith(sampler_source(m, "linear", "300 es"))
    assert "wt_sample_lod(uv, wt_quad_level < 0 ? wt_auto_level(uv) : wt_quad_level)" in fragment
    with pytest.raises(ValueError, match="filter"):
        sampler_source(m, "cubic")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("shape", "options"),
    [
        ((37, 53), {"threshold": 0.01, "quant": "u8", "base_levels": 1, "color": "opponent"}),
        ((9, 10, 11), {"threshold": 0.01, "quant": "f16", "base_levels": 0}),
        ((5, 6, 7, 4), {"lossless": True}),
    ],
)
def test_every_global_is_prefixed(shape, options):
    m = _manifest(shape, 3, **options)
    names = _globals(quad_sources(m, "linear")[1])
    # the parser sees every declaration, #if'ed out or not (so the check is not vacuous)
    assert {"wt_sample", "wt_sample_lod", "wt_base", "wt_coeffs", "wt_children"} <= names
    assert {"wt_popcount", "wt_scales", "wt_terms", "wt_quad_color", "WT_PRECISE"} <= names
    assert [n for n in names - {"main"} if not n.lower().startswith("wt_")] == []
    assert _globals(quad_sources(m)[0]) == {"main"}


def test_scale_uniform_layout():
    m = _manifest((37, 53), 3, threshold=0.01, quant="u8", base_levels=1, color="opponent")
    scales = np.asarray(m.scales, np.float32)
    rows = scale_uniform(m).reshape(len(m.level_nodes), len(m.coeff_textures), 4)
    for i, t in enumerate(m.coeff_textures):
        comps = t.components
        assert np.array_equal(rows[:, i, :comps], scales[:, t.first : t.first + comps])
        assert not rows[:, i, comps:].any()
    tree_less = _manifest((37, 53), 1, lossless=True, base_levels=6)
    assert scale_uniform(tree_less).shape == (0, 4)


def test_v3_defines_name_the_transform_and_the_mask():
    """Format version 3: WT_DATA_CHANNELS, WT_MASK_CHANNEL (-1 without nodata), WT_ASINH and
    WT_LOG_SCALE, ln s as the float32 every decoder uses, written so GLSL parses it back."""
    import math

    plain = defines(_manifest((37, 53), 3, threshold=0.0))
    assert (plain["WT_DATA_CHANNELS"], plain["WT_MASK_CHANNEL"], plain["WT_ASINH"]) == (
        "3",
        "-1",
        "0",
    )
    rng = np.random.default_rng(1)
    data = (10.0 ** rng.uniform(-3, 3, (20, 24, 2))).astype(np.float32)
    data[3:5, 7:9] = np.nan
    m = encode(data, EncodeOptions(threshold=0.0, transform="asinh")).manifest
    d = defines(m)
    assert (d["WT_CHANNELS"], d["WT_DATA_CHANNELS"], d["WT_MASK_CHANNEL"]) == ("3", "2", "2")
    assert d["WT_ASINH"] == "1"
    log_scale = np.float32(math.log(m.transform["scale"]))
    assert np.float32(float(d["WT_LOG_SCALE"])) == log_scale and "." in d["WT_LOG_SCALE"]
    source = sampler_source(m)
    assert "bool wt_valid(vec4 v)" in source and "format version 3" in source
    assert re.search(r"return wt_to_output\(value\);", source)  # inside wt_sample_lod
