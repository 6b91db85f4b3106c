"""Format version 5's 4-bit fine levels in the GLSL sampler: a float quad render of every
level of fine-level containers equals the numpy decoder at the same pixel centres; a
sampler that ignores the fine textures, swaps the nibbles or drops the sign is caught; the
clients that do not read fine levels yet (the paged path) refuse them in one line."""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Iterator
from functools import cache
from types import ModuleType

import numpy as np
import pytest

from wavetex.client.context import GLUnavailable, HeadlessContext
from wavetex.encoder.container import Container, Manifest
from wavetex.encoder.decoder import sample
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.errors import InputError
from wavetex.encoder.plan import PageLayout
from wavetex.shaders import defines

# Allowed error: 1e-5 of the data range, as tests/client/test_quad.py allows the 8-bit path
# (its comment has the full reasoning). A fine coefficient is float(q) * scale with q an
# integer in [-8, 7]: float32(q) is exact and the product is one float32 multiply, as in
# the numpy decoder, so the render differs from it only by float32 summation rounding
# (~1e-7 of the range). Any wrong nibble, sign, row or scale costs at least one 4-bit
# step (>1e-3 of the range here), which test_a_wrong_fine_fetch_is_caught checks.
TOLERANCE = 1e-5
WRONG = 1e-3  # what a wrong fine fetch must exceed, of the data range
FILTERS = ("nearest", "linear")
REFUSAL = r"does not read 4-bit fine levels \(format 5\) yet; encode with --fine-levels 0"
# Fixed leading array axes of 3D (u0) and 4D (u0, u1) data: dyadic, so exact in float32.
LEADING: dict[int, list[tuple[float, ...]]] = {
    1: [()],
    2: [()],
    3: [(5 / 16,), (29 / 32,)],
    4: [(3 / 8, 13 / 16)],
}


def _data(shape: tuple[int, ...], channels: int, gray: bool = False) -> np.ndarray:
    """Smooth waves plus noise over the first half of axis 0 (deep subtrees there, early
    exits elsewhere); ``gray``: gray noise plus a faint chroma ramp (opponent chroma is cut
    before the finest levels, so its fine texture covers fewer levels or none)."""
    rng = np.random.default_rng(7)
    grids = np.meshgrid(*[np.linspace(0, 3, s) for s in shape], indexing="ij")
    if gray:
        ramp = grids[-1][..., None] * np.array([0.03, 0.0, -0.03])
        return (rng.random((*shape, 1)) + ramp).astype(np.float32)
    data = np.stack([np.sin(sum(grids) + c) for c in range(channels)], axis=-1)
    half = shape[0] // 2 or 1
    data[:half] += 0.5 * rng.random(data[:half].shape)
    return data.astype(np.float32)


# name: (shape, channels, gray, encode options without fine_levels)
CASES: dict[str, tuple[tuple[int, ...], int, bool, dict[str, object]]] = {
    "2d-rgb-opponent-chroma-cut": (
        (37, 53),
        3,
        True,
        {"threshold": 0.05, "base_levels": 1, "color": "opponent"},
    ),
    "2d-rgb-opponent": (
        (37, 53),
        3,
        False,
        {"threshold": 0.02, "base_levels": 1, "color": "opponent"},
    ),
    "2d-1ch-b0": ((37, 53), 1, False, {"threshold": 0.02, "base_levels": 0}),
    "3d-1ch-b1": ((9, 10, 11), 1, False, {"threshold": 0.2, "base_levels": 1}),
    "4d-rgb-opponent-b0": (
        (5, 6, 7, 4),
        3,
        False,
        {"threshold": 0.05, "base_levels": 0, "color": "opponent"},
    ),
    "1d-2ch-b0": ((300,), 2, False, {"threshold": 0.02, "base_levels": 0}),
}
FINE = (1, 2)


@cache
def _container(name: str, fine: int) -> tuple[Container, float]:
    """The case encoded with ``fine`` 4-bit fine levels (u8), and its data range."""
    shape, channels, gray, options = CASES[name]
    data = _data(shape, channels, gray)
    opts = EncodeOptions(quant="u8", fine_levels=fine, **options)  # type: ignore[arg-type]
    return encode(data, opts).container(), float(np.ptp(data))


def _size(shape: tuple[int, ...]) -> tuple[int, int]:
    """A power-of-two (width, height) with at least two pixels per texel."""
    width = 1 << math.ceil(math.log2(2 * shape[-1]))
    return width, 1 << math.ceil(math.log2(2 * shape[-2])) if len(shape) > 1 else 1


@pytest.fixture
def quad(gl: HeadlessContext) -> ModuleType:
    """``wavetex.client.quad``, imported once a context exists (it loads OpenGL)."""
    return importlib.import_module("wavetex.client.quad")


def _worst(quad: ModuleType, container: Container, span: float, filter: str, **kw: object) -> float:
    """Max |render - numpy| over every level and slice, as a share of the data range."""
    m = container.manifest
    size = _size(m.shape)
    worst = 0.0
    with quad.QuadRenderer(container, filter, **kw) as renderer:
        for leading in LEADING[m.dims]:
            points = quad.pixel_points(m.dims, size, leading).reshape(-1, m.dims)
            for level in range(m.levels + 1):
                got = renderer.render(size, level, leading)
                want = sample(container, points, level, filter).reshape(got.shape)
                error = float(np.abs(got.astype(np.float64) - want).max()) / span
                worst = max(worst, error)
    return worst


def _fine_bytes(c: Container) -> list[np.ndarray]:
    return [np.asarray(c.blob(f.blob)) for f in c.manifest.fine_textures]


def test_cases_cover_the_fine_layout():
    """Every case stores fine levels that matter: odd and even rows, negative nibbles, one
    and two fine levels, a chroma class whose fine texture covers fewer levels (or none)
    than the luma one, 1-4 dimensions and channel counts 1-3."""
    ms: list[Manifest] = []
    for name in CASES:
        for fine in FINE:
            c, _ = _container(name, fine)
            m = c.manifest
            ms.append(m)
            assert m.version == 5 and m.fine_levels == fine, name
            assert m.fine_start == m.level_nodes[len(m.level_nodes) - fine][0]
            nibbles = np.concatenate([b.reshape(-1) for b in _fine_bytes(c)])
            low = (nibbles.astype(np.int8) << 4) >> 4
            high = nibbles.astype(np.int8) >> 4
            assert (low != 0).any() and (high != 0).any(), (name, fine)
            assert (low < 0).any() and (high < 0).any(), (name, fine)
            assert all(t.levels == len(m.level_nodes) - fine for t in m.coeff_textures[:1])
    assert {m.dims for m in ms} == {1, 2, 3, 4}
    assert {m.channels for m in ms} == {1, 2, 3}
    cut = _container("2d-rgb-opponent-chroma-cut", 2)[0].manifest
    luma = cut.fine_textures[0]
    assert luma.first == 0 and luma.levels == 2
    assert all(f.levels < luma.levels for f in cut.fine_textures[1:])
    assert len(cut.fine_textures) < len(cut.coeff_textures)  # chroma: no fine texture


@pytest.mark.gl
@pytest.mark.parametrize("filter", FILTERS)
@pytest.mark.parametrize("fine", FINE)
@pytest.mark.parametrize("name", CASES)
def test_quad_equals_numpy_on_fine_levels(quad: ModuleType, name: str, fine: int, filter: str):
    container, span = _container(name, fine)
    worst = _worst(quad, container, span, filter)
    assert worst <= TOLERANCE, f"{name} fine {fine} {filter}: {worst:.3g} of the range"


@pytest.mark.gl
@pytest.mark.parametrize("version", ["450 core", "300 es"])
def test_other_glsl_versions(quad: ModuleType, version: str):
    """GLSL 4.50 (bitCount, precise) and GLSL ES 3.00 (WebGL2's) read the fine levels too."""
    es = None
    if version.endswith("es"):
        try:
            es = HeadlessContext(es=True)
        except GLUnavailable as exc:
            pytest.skip(f"no OpenGL ES 3 context: {exc}")
    try:
        for name in ("2d-rgb-opponent-chroma-cut", "3d-1ch-b1"):
            container, span = _container(name, 2)
            for filter in FILTERS:
                worst = _worst(quad, container, span, filter, version=version)
                assert worst <= TOLERANCE, f"{name} {version} {filter}: {worst:.3g}"
    finally:
        if es is not None:
            es.close()


@pytest.mark.gl
def test_level_prefix_uploads(quad: ModuleType):
    """Uploading only the prefix of levels 0..L (the fine blobs' prefix too: nothing of them
    above the fine levels) renders level L as numpy does."""
    container, span = _container("2d-rgb-opponent", 2)
    m = container.manifest
    size = _size(m.shape)
    points = quad.pixel_points(m.dims, size).reshape(-1, m.dims)
    for level in range(m.levels + 1):
        with quad.QuadRenderer(container, "linear", max_level=level) as renderer:
            coarse = level - m.base_levels <= len(m.level_nodes) - m.fine_levels
            assert all(t == 0 for t in renderer.textures.fine) == coarse, level
            got = renderer.render(size, level)
        want = sample(container, points, level, "linear").reshape(got.shape)
        assert float(np.abs(got.astype(np.float64) - want).max()) <= TOLERANCE * span, level


@pytest.fixture
def patched_sources(
    quad: ModuleType, monkeypatch: pytest.MonkeyPatch
) -> Iterator[Callable[[Callable[[str, str], tuple[str, str]]], None]]:
    """Rewrite the quad's shader sources: ``patch(edit)`` makes QuadRenderer compile
    ``edit(vertex, fragment)``."""
    real = quad.quad_sources

    def patch(edit: Callable[[str, str], tuple[str, str]]) -> None:
        monkeypatch.setattr(quad, "quad_sources", lambda *a, **k: edit(*real(*a, **k)))

    yield patch


@pytest.mark.gl
def test_without_early_exit(quad: ModuleType, patched_sources):
    """WT_NO_EARLY_EXIT walks on through the zero group at fine levels too (rows below
    WT_FINE_START, which add 0): the same values."""
    patched_sources(
        lambda v, f: (
            v,
            f.replace("#define WT_DIMS", "#define WT_NO_EARLY_EXIT 1\n#define WT_DIMS", 1),
        )
    )
    for name in ("2d-rgb-opponent", "3d-1ch-b1"):
        container, span = _container(name, 2)
        for filter in FILTERS:
            assert _worst(quad, container, span, filter) <= TOLERANCE, (name, filter)


FINE_FETCH = "vec4((ivec4(texelFetch(wt_fine[f], at, 0)) << shift) >> 28)"
MUTATIONS = {
    # a version 4 reader: zeros at the fine levels (a coarser, wrong picture)
    "ignored": ("#define WT_FINE_CALLS ", "#define WT_FINE_CALLS\n#define WT_UNUSED "),
    "nibbles swapped": ("int shift = 28 - 4 * (j & 1);", "int shift = 24 + 4 * (j & 1);"),
    "no sign": (FINE_FETCH, "vec4((uvec4(texelFetch(wt_fine[f], at, 0)) << shift) >> 28)"),
    "row not remapped": ("int j = node - WT_FINE_START;", "int j = node;"),
}


@pytest.mark.gl
@pytest.mark.parametrize("mutation", MUTATIONS)
def test_a_wrong_fine_fetch_is_caught(quad: ModuleType, patched_sources, mutation: str):
    """The comparison can fail: each broken fine fetch is off by more than WRONG."""
    old, new = MUTATIONS[mutation]

    def edit(vertex: str, fragment: str) -> tuple[str, str]:
        assert old in fragment
        return vertex, fragment.replace(old, new, 1)

    patched_sources(edit)
    container, span = _container("2d-rgb-opponent", 1)
    assert _worst(quad, container, span, "nearest") > WRONG


@pytest.mark.gl
def test_paged_sampler_refuses_fine_levels_in_one_line(gl: HeadlessContext):
    from wavetex.client.paging import PagedTextures

    container, _ = _container("2d-1ch-b0", 1)
    with pytest.raises(
        InputError,
        match=REFUSAL,
    ) as info:
        PagedTextures(container, 1 << 20)
    assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match="fine levels"):
        defines(container.manifest, pages=PageLayout(container.manifest, 256))


def test_browser_viewer_document_carries_the_fine_textures():
    """viewer.json of a fine container: the ES sampler declares wt_fine and every level
    prefix that walks a fine level names the fine blobs (tests/server/test_viewer.py draws
    it in chromium)."""
    from wavetex.server.viewer import viewer_document

    m = _container("2d-1ch-b0", 1)[0].manifest
    doc = viewer_document(m, "nearest", None, None)
    assert "usampler2D wt_fine" in doc["fragment"]
    finest = doc["prefix"][m.levels]
    assert all(finest.get(f.blob, 0) > 0 for f in m.fine_textures), finest


@pytest.mark.gl
def test_volume_scene_reads_fine_levels(gl: HeadlessContext):
    """The pyrender volume scene (scene_renderer.bind_textures binds wt_fine): one slice
    through the box centre, seen orthographically, is the transfer function of the numpy
    decoder's value at each pixel, within tests/client/test_scenes.py's 2 of 255 (8-bit
    output rounding and float32 shading)."""
    import wavetex.client.scenes as scenes

    grids = np.meshgrid(*[np.linspace(0, 1, s) for s in (12, 16, 20)], indexing="ij")
    data = 0.5 + 0.25 * np.sin(3 * grids[0] + 1) * np.cos(2 * grids[1]) + 0.2 * grids[2]
    options = EncodeOptions(threshold=1e-3, quant="u8", fine_levels=1)
    c = encode(data[..., None].astype(np.float32), options, kind="volume").container()
    assert c.manifest.fine_levels == 1
    width, height, ortho, window = 96, 72, 1.2, (0.3, 0.9)
    camera = scenes.Camera(eye=(0.0, 0.0, 4.0), up=(0.0, 1.0, 0.0), ortho=ortho)
    args = scenes.SceneArgs(
        width=width,
        height=height,
        camera=camera,
        slices=1,
        floor=False,
        window=window,
        filter="linear",
    )
    image, stats = scenes.render("volume", c, args)
    box = scenes.volume_box(c.manifest)
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    x = ((cols + 0.5) / width * 2 - 1) * ortho * width / height
    y = (1 - (rows + 0.5) / height * 2) * ortho
    u = np.stack([x, y, np.zeros_like(x)], -1) @ np.linalg.inv(box).T + 0.5  # array order
    inside = np.all((u > 0.05) & (u < 0.95), axis=-1)
    assert inside.sum() > 1000
    values = sample(c, u[inside], filter="linear")[:, 0]
    spacing = stats["slice_spacing"] / scenes.REFERENCE_SPACING
    rgba = scenes.transfer_function(values, window, spacing)
    expected = rgba[:, :3] + (1 - rgba[:, 3:]) * np.asarray(scenes.BACKGROUND[:3])
    np.testing.assert_allclose(image[inside][:, :3], expected * 255, atol=2.0)


class _Planned(Container):
    """``container`` with only the bytes of ``ranges`` (what a streamed client fetched for
    a view); every other byte reads 0."""

    def __init__(self, container: Container, ranges: dict[str, list[tuple[int, int]]]) -> None:
        super().__init__(container.manifest, b"", "planned")
        self.planned = {}
        for name, spec in container.manifest.blobs.items():
            buf = bytearray(spec.nbytes)
            for s, e in ranges.get(name, []):
                buf[s:e] = container.blob_bytes(name)[s:e]
            self.planned[name] = buf

    def blob_bytes(self, name: str) -> memoryview:
        return memoryview(self.planned[name])


@pytest.mark.gl
@pytest.mark.parametrize("name", ["2d-rgb-opponent", "2d-rgb-opponent-chroma-cut", "3d-1ch-b1"])
def test_a_region_plan_renders_its_region_bit_identical(quad: ModuleType, name: str):
    """The bytes of a region plan (plan.region_plan: the fine blobs' texels of the nodes
    under the region) uploaded as a level prefix render the region as the whole container
    does, bit for bit; without the plan's fine runs they do not."""
    from wavetex.client.streaming import texel_size
    from wavetex.encoder.plan import quad_box, region_plan

    container, _ = _container(name, 2)
    m = container.manifest
    leading = (0.3,) * max(m.dims - 2, 0)
    differs = False
    with quad.QuadRenderer(container, "linear") as full:
        for region in [(0.25, 0.5, 0.5, 0.75), (0.0, 0.0, 0.2, 1.0)]:
            box = quad_box(m.dims, region, leading)
            for level in range(m.levels - 2, m.levels + 1):
                plan = region_plan(container, level, box, gap=0)
                size = tuple(2 * s for s in texel_size(m, level, region))
                want = full.render(size, level, leading, region)
                with quad.QuadRenderer(
                    _Planned(container, plan.ranges), "linear", max_level=level
                ) as part:
                    assert np.array_equal(part.render(size, level, leading, region), want)
                no_fine = {k: v for k, v in plan.ranges.items() if not k.startswith("fine")}
                with quad.QuadRenderer(
                    _Planned(container, no_fine), "linear", max_level=level
                ) as part:
                    differs |= not np.array_equal(part.render(size, level, leading, region), want)
    assert differs
