"""The facts of the format have one definition each (issue 11).

The decoders (numpy, ONNX, GLSL) walk the tree independently, so that they check each
other, but they take the facts they walk by from one place: the child word size from
:mod:`wavetex.encoder.tree`, the first group from ``Manifest.first_group``, the opponent
pair from :mod:`wavetex.encoder.color`, the vocabularies (kinds, quantizations, color
transforms, filters) from :mod:`wavetex.encoder.vocabulary`. A grep of the source tree
fails on a fact typed again elsewhere; the test first proves the grep can fail.
Tests themselves may restate a fact to check it, so ``tests/`` is not searched.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import get_args

import numpy as np
import pytest

from wavetex.encoder.color import (
    OPPONENT,
    OPPONENT_INVERSE,
    OPPONENT_WEIGHTS,
    from_opponent,
    to_opponent,
)
from wavetex.encoder.container import QUANT_DTYPE, CoeffTexture, parse_manifest
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.tree import WORD_BITS, WORD_SHIFT, word_count, word_range
from wavetex.encoder.vocabulary import (
    COLOR_TRANSFORMS,
    FILTERS,
    KINDS,
    QUANTS,
    ColorTransform,
    Filter,
    Kind,
    Quant,
)

ROOT = Path(__file__).resolve().parents[2]
SOURCES = ("encoder", "server", "client", "shaders", "benchmarks")
TREE, VOCABULARY, COLOR = (
    f"encoder/wavetex/encoder/{name}.py" for name in ("tree", "vocabulary", "color")
)

# fact -> (pattern of a retyped copy, the files where it is defined). Homes: the child
# words tree.WORD_BITS/WORD_SHIFT (GLSL: WT_WORD_BITS, WT_WORD_SHIFT), the first group
# Manifest.first_group, the opponent pair color.py (GLSL: WT_OPPONENT_INVERSE), the
# vocabularies vocabulary.Kind/Quant/ColorTransform/Filter (KINDS, QUANTS, ..., FILTERS),
# the coefficient textures container.CoeffTexture.
FACTS: dict[str, tuple[re.Pattern[str], frozenset[str]]] = {
    "child words": (
        re.compile(r"//\s*32\b|%\s*32\b|>>\s*5\b|&\s*31\b"),
        frozenset({TREE}),
    ),
    "first group": (
        re.compile(r"level_nodes\[1\]\[0\]"),
        frozenset({TREE}),
    ),
    "opponent colors": (
        re.compile(r"\[\s*1\s*,\s*1\s*,\s*0\.5\s*\]|1 / 3, 1 / 3, 1 / 3|\+\s*0\.5\s*\*\s*\w+\.z"),
        frozenset({COLOR}),
    ),
    "vocabularies": (
        re.compile(
            r"\b(Filter|Kind|Quant|ColorTransform)\s*=\s*Literal\b"
            r'|"image",\s*"volume",\s*"brdf",\s*"array"'
            r'|"f32",\s*"f16",\s*"u8"'
            r'|\(\s*"nearest",\s*"linear"\s*\)'
            r'|"none",\s*"opponent"'
        ),
        frozenset({VOCABULARY}),
    ),
    "Filter import": (
        re.compile(r"^\s*from wavetex\.(?!encoder\.vocabulary\b)[\w.]+ import .*\bFilter\b", re.M),
        frozenset(),
    ),
    "coeff_textures tuples": (
        re.compile(
            r"for\s+\w+\s*,\s*\w+\s*,\s*\w+\s*,\s*\w+\s+in\s+[\w.]*coeff_textures"
            r"|coeff_textures\[[^\]]*\]\[\d\]"
        ),
        frozenset(),
    ),
}


def retyped_facts(path: str, text: str) -> list[tuple[str, str, int]]:
    """``(path, fact, line)`` for each fact of :data:`FACTS` that ``text`` (the file at
    ``path``, relative to the repository) types again outside its home."""
    found = []
    for fact, (pattern, homes) in FACTS.items():
        if path in homes:
            continue
        for match in pattern.finditer(text):
            found.append((path, fact, text.count("\n", 0, match.start()) + 1))
    return found


def _source_files() -> list[Path]:
    return sorted(
        p
        for folder in SOURCES
        for p in (ROOT / folder).rglob("*")
        if p.suffix in (".py", ".glsl") and "__pycache__" not in p.parts
    )


@pytest.mark.parametrize(
    ("snippet", "fact"),
    [
        ("words = -(-n // 32)", "child words"),
        ("int w = node >> 5;", "child words"),
        ("uint bit = uint(node & 31);", "child words"),
        ("first = m.level_nodes[1][0] if len(m.level_nodes) > 1 else 0", "first group"),
        ("inv = np.array([[1, 1, 0.5], [1, 0, -1], [1, -1, 0.5]])", "opponent colors"),
        ("vec3(value.x + value.y + 0.5 * value.z, value.x - value.z, 0.0)", "opponent colors"),
        ('Filter = Literal["nearest", "linear"]', "vocabularies"),
        ('KINDS = ("image", "volume", "brdf", "array")', "vocabularies"),
        ('if filter not in ("nearest", "linear"):', "vocabularies"),
        ("from wavetex.shaders import Filter, sampler_source", "Filter import"),
        ("for name, first, comps, levels in m.coeff_textures:", "coeff_textures tuples"),
        ("assert m.coeff_textures[1][3] == 0", "coeff_textures tuples"),
    ],
)
def test_the_check_finds_a_retyped_fact(snippet: str, fact: str):
    name = next(n for n in FACTS if n.startswith(fact))
    found = retyped_facts("client/wavetex/client/example.py", f"x = 1\n{snippet}\n")
    assert [(f, line) for _, f, line in found] == [(name, 2)]
    for home in FACTS[name][1]:  # the home of a fact may state it
        assert retyped_facts(home, snippet) == []


def test_the_check_passes_code_that_takes_the_facts_from_their_home():
    clean = """
from wavetex.encoder.vocabulary import Filter
word = node // WORD_BITS; bit = node % WORD_BITS
first = m.first_group + m.zero_nodes * rank
for t in m.coeff_textures: rows = m.nodes_through(t.levels) + t.components
int w = node >> WT_WORD_SHIFT;  // RG32UI per WT_WORD_BITS nodes
value.xyz = WT_OPPONENT_INVERSE * value.xyz;
"""
    assert retyped_facts("client/wavetex/client/example.py", clean) == []


def test_no_fact_of_the_format_is_typed_twice():
    files = _source_files()
    assert len(files) > 30 and any(p.suffix == ".glsl" for p in files)  # not vacuous
    found = []
    for p in files:
        path = p.relative_to(ROOT).as_posix()
        found += retyped_facts(path, p.read_text(encoding="utf-8"))
    assert found == []


def test_the_vocabularies_are_their_literal_types():
    assert KINDS == get_args(Kind) == ("image", "volume", "brdf", "array")
    assert QUANTS == get_args(Quant) == tuple(QUANT_DTYPE)
    assert COLOR_TRANSFORMS == get_args(ColorTransform) == ("none", "opponent")
    assert FILTERS == get_args(Filter) == ("nearest", "linear")


def test_child_words():
    assert WORD_BITS == 1 << WORD_SHIFT == 32  # RG32UI: a 32-bit mask per word
    assert [word_count(n) for n in (0, 1, 32, 33)] == [0, 1, 1, 2]
    assert word_range((40, 64)) == (1, 2) and word_range((31, 65)) == (0, 3)


def test_the_opponent_pair_is_an_inverse_pair():
    assert np.allclose(OPPONENT_INVERSE @ OPPONENT, np.eye(3), atol=1e-6)
    # a unit error in Y, C1, C2 costs the squared norm of the inverse's column in RGB
    assert np.array_equal((OPPONENT_INVERSE.astype(np.float64) ** 2).sum(axis=0), [3, 2, 1.5])
    assert OPPONENT_WEIGHTS == (3.0, 2.0, 1.5, 1.0)  # alpha as is
    rgba = np.random.default_rng(0).random((5, 7, 4)).astype(np.float32)
    back = from_opponent(to_opponent(rgba.copy()))
    assert np.allclose(back, rgba, atol=1e-6) and np.array_equal(back[..., 3], rgba[..., 3])


def test_coeff_textures_are_records_and_lists_in_json():
    data = np.random.default_rng(1).random((20, 24, 3)).astype(np.float32)
    m = encode(data, EncodeOptions(threshold=0.01, quant="u8", color="opponent")).manifest
    assert all(isinstance(t, CoeffTexture) for t in m.coeff_textures)
    raw = json.loads(json.dumps(m.to_json()))
    assert raw["coeff_textures"] == [
        [t.blob, t.first, t.components, t.levels] for t in m.coeff_textures
    ]
    assert parse_manifest(raw) == m  # the record and its JSON list are an inverse pair
    assert m.first_group == m.zero_nodes + int(np.prod(m.level_shape(m.base_levels)))
    with pytest.raises(ValueError, match="malformed"):
        parse_manifest({**raw, "coeff_textures": [["coeffs0", 0, 3]]})
