"""What a view needs: the auto level of a quad view, the byte prefix of each blob, the
nodes under a region, and prefix and region uploads that render exactly what a full upload
does."""

from __future__ import annotations

import math
from functools import cache
from types import ModuleType

import numpy as np
import pytest

from wavetex.client.streaming import quad_level, texel_size
from wavetex.encoder.container import Container, Manifest, base_texture_size
from wavetex.encoder.decoder import TreeReader, walk_to_level
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.plan import (
    Box,
    Region,
    full_bytes,
    level_prefix,
    merge_ranges,
    quad_box,
    region_nodes,
    region_plan,
)
from wavetex.encoder.tree import WORD_BITS

CASES = {  # shape, channels, options
    "2d-u8-b2": ((48, 64), 3, EncodeOptions(threshold=0.02, quant="u8", base_levels=2)),
    "2d-u8-b1-chroma-cut": ((48, 64), 3, EncodeOptions(threshold=0.05, quant="u8", base_levels=1)),
    "2d-f32-b0": ((37, 53), 1, EncodeOptions(lossless=True, base_levels=0)),
    "3d-f16-b1": ((9, 10, 11), 2, EncodeOptions(threshold=0.02, quant="f16", base_levels=1)),
    "1d-u8-b0": ((300,), 1, EncodeOptions(threshold=0.02, quant="u8", base_levels=0)),
    "2d-all-base": ((20, 24), 1, EncodeOptions(lossless=True, base_levels=5)),
}


@cache
def _container(name: str) -> Container:
    """Smooth waves, noise over the first half of axis 0 (deep subtrees there)."""
    shape, channels, options = CASES[name]
    rng = np.random.default_rng(3)
    grids = np.meshgrid(*[np.linspace(0, 3, s) for s in shape], indexing="ij")
    data = np.stack([np.sin(sum(grids) + c) for c in range(channels)], axis=-1)
    data[: shape[0] // 2] += 0.5 * rng.random(data[: shape[0] // 2].shape)
    if "chroma-cut" in name:  # gray noise, a smooth chroma ramp: chroma stops early
        data = rng.random((*shape, 1)) + grids[-1][..., None] * np.array([0.03, 0.0, -0.03])
    return encode(data.astype(np.float32), options).container()


def _m(name: str) -> Manifest:
    return _container(name).manifest


@pytest.mark.parametrize(
    ("size", "region", "level"),
    [
        ((64, 48), (0, 0, 1, 1), 6),  # one texel per pixel
        ((1000, 700), (0, 0, 1, 1), 6),  # zoomed in: the finest
        ((32, 24), (0, 0, 1, 1), 5),  # exactly 2 texels per pixel
        ((33, 24), (0, 0, 1, 1), 5),  # x: 1.94, y: 2
        ((31, 24), (0, 0, 1, 1), 4),  # x: 2.06 > 2
        ((64, 12), (0, 0, 1, 1), 4),  # the worst axis (y: 4) decides
        ((1, 1), (0, 0, 1, 1), 0),  # clamped
        ((32, 24), (0.25, 0.5, 0.75, 1.0), 6),  # a region: 32 x 24 texels
        ((8, 6), (0.25, 0.5, 0.75, 1.0), 4),
    ],
)
def test_quad_level(size: tuple[int, int], region: Region, level: int):
    m = _m("2d-u8-b2")  # 48 x 64, h = 6
    assert quad_level(m, size, region) == level


def test_quad_level_1d_and_texel_size():
    m = _m("1d-u8-b0")  # 300 texels, h = 9
    assert quad_level(m, (300, 1)) == 9 and quad_level(m, (150, 1)) == 8
    assert quad_level(m, (149, 1)) == 7
    assert texel_size(m, 9) == (300, 1) and texel_size(m, 7) == (75, 1)
    m2 = _m("2d-u8-b2")
    assert texel_size(m2, 6, (0.25, 0.5, 0.75, 1.0)) == (32, 24)
    assert texel_size(m2, 4) == (16, 12) and texel_size(m2, 0) == (1, 1)


def _expected(m: Manifest, level: int) -> int:
    """The prefix bytes of ``level`` from the node counts (not from level_ranges): whole
    base textures, then whole rows of node texels."""
    b = m.base_levels
    base = sum(
        4 * m.channels * math.prod(base_texture_size(m.level_shape(lv)))
        for lv in range(min(level, b) + 1)
    )
    walked = max(level - b, 0)
    total = base
    for t in m.coeff_textures:
        if min(t.levels, walked):
            nodes = m.level_nodes[min(t.levels, walked) - 1][1]
            texel = t.components * np.dtype(m.blobs[t.blob].dtype).itemsize
            total += -(-nodes // m.texture_width) * m.texture_width * texel
    if walked > 1:
        words = -(-m.level_nodes[walked - 2][1] // WORD_BITS)
        cw = m.blobs["children"].width
        total += -(-words // cw) * cw * 8
    return total


@pytest.mark.parametrize("name", CASES)
def test_prefix_bytes(name: str):
    m = _m(name)
    for level in range(m.levels + 1):
        prefix = level_prefix(m, level)
        assert prefix.nbytes == _expected(m, level), (name, level)
        # the prefixes grow with the level, never past the blobs
        assert all(n <= m.blobs[blob].nbytes for blob, n in prefix.blobs.items())
        if level < m.levels:
            assert prefix.nbytes < full_bytes(m)
            assert all(n <= level_prefix(m, level + 1).blobs[b] for b, n in prefix.blobs.items())
    never_read = sum(  # textures no level reads (chroma cut to 0 levels, one-level trees)
        spec.nbytes
        for blob, spec in m.blobs.items()
        if blob != "base" and level_prefix(m, m.levels).blobs[blob] == 0
    )
    assert level_prefix(m, m.levels).nbytes == full_bytes(m) - never_read
    with pytest.raises(ValueError, match="outside"):
        level_prefix(m, m.levels + 1)


def test_prefix_of_a_chroma_cut_texture_stops_at_its_levels():
    m = _m("2d-u8-b1-chroma-cut")
    name, levels = m.coeff_textures[1].blob, m.coeff_textures[1].levels
    assert 0 < levels < len(m.level_nodes)
    ends = [level_prefix(m, m.base_levels + lv).blobs[name] for lv in range(len(m.level_nodes))]
    full = m.blobs[name].nbytes
    assert ends[0] == 0 and all(end == full for end in ends[levels:])  # none at L = b


@pytest.mark.gl
@pytest.mark.parametrize("filter", ["nearest", "linear"])
@pytest.mark.parametrize("name", ["2d-u8-b2", "2d-u8-b1-chroma-cut", "3d-f16-b1", "1d-u8-b0"])
def test_prefix_upload_renders_bit_identical(quad: ModuleType, name: str, filter: str):
    container = _container(name)
    m = container.manifest
    size = (2 * m.shape[-1], 2 * m.shape[-2] if m.dims > 1 else 1)
    leading = (0.5,) * max(m.dims - 2, 0)
    with quad.QuadRenderer(container, filter) as full:
        assert full.textures.nbytes == full_bytes(m)
        for level in range(m.levels):
            with quad.QuadRenderer(container, filter, max_level=level) as part:
                assert part.textures.nbytes == level_prefix(m, level).nbytes < full_bytes(m)
                for shown in {level, level // 2}:  # the level and a coarser one
                    got = part.render(size, shown, leading)
                    assert np.array_equal(got, full.render(size, shown, leading)), (level, shown)
                with pytest.raises(ValueError, match="uploaded"):
                    part.render(size, level + 1, leading)


REGIONS = [(0.25, 0.5, 0.5, 0.75), (0.0, 0.0, 0.2, 1.0), (0.6, 0.1, 0.61, 0.12), (0, 0, 1, 1)]


def _expected_nodes(container: Container, level: int, box: Box) -> list[np.ndarray]:
    """Brute force: every node whose texels at ``level`` meet ``box`` widened by one texel
    of ``level``, from the reference walk's node positions."""
    m = container.manifest
    reader = TreeReader(container)
    shape_h = np.asarray(m.shape)
    lo = np.floor(np.array([a for a, _ in box]) * shape_h).astype(np.int64)
    hi = np.maximum(np.ceil(np.array([b for _, b in box]) * shape_h).astype(np.int64), lo + 1)
    lo_l = (lo >> (m.levels - level)) - 1
    hi_l = -(-hi // (1 << (m.levels - level))) + 1
    out = []
    for i, lv in enumerate(range(m.base_levels, level)):
        positions = (
            np.arange(int(np.prod(m.level_shape(lv)))) if i == 0 else walk_to_level(reader, lv)[1]
        )
        valid = positions >= 0
        coords = np.stack(np.unravel_index(np.maximum(positions, 0), m.level_shape(lv)), 1)
        span = 1 << (level - lv)  # texels of ``level`` under one node of ``lv``
        meets = valid & np.all((coords * span < hi_l) & ((coords + 1) * span > lo_l), axis=1)
        out.append(m.level_nodes[i][0] + np.flatnonzero(meets))
    return out


@pytest.mark.parametrize("region", REGIONS)
@pytest.mark.parametrize("name", list(CASES))
def test_region_nodes_are_the_nodes_under_the_box(name: str, region: Region):
    container = _container(name)
    m = container.manifest
    words = container.blob("children").reshape(-1, 2)
    box = quad_box(m.dims, region, (0.3,) * max(m.dims - 2, 0))
    for level in range(m.levels + 1):
        got = region_nodes(m, words, level, box)
        want = _expected_nodes(container, level, box)
        assert len(got) == len(want) == max(level - m.base_levels, 0)
        for g, w in zip(got, want, strict=True):
            assert np.array_equal(g, w), (level, g, w)


@pytest.mark.parametrize("name", list(CASES))
def test_region_plans_lie_in_the_prefix_and_the_whole_box_is_the_prefix(name: str):
    container = _container(name)
    m = container.manifest
    for level in range(m.levels + 1):
        prefix = level_prefix(m, level)
        whole = region_plan(container, level, quad_box(m.dims), gap=1 << 30)
        part = region_plan(container, level, quad_box(m.dims, REGIONS[2]), gap=0)
        for plan in (whole, part):
            assert plan.prefix == prefix
            for blob, ranges in plan.ranges.items():
                assert all(0 <= s < e <= prefix.blobs[blob] for s, e in ranges), blob
                assert ranges == merge_ranges(ranges)
        walked = level - m.base_levels
        for blob, ranges in whole.ranges.items():  # one run: the prefix but for padding nodes
            size = prefix.blobs[blob]
            if blob == "base" or not size:
                assert ranges == ([(0, size)] if size else [])
                continue
            own = [t.levels for t in m.coeff_textures if t.blob == blob]
            levels = walked - 1 if blob == "children" else min(walked, *own)
            last = m.blobs[blob].level_ranges[levels - 1]
            assert len(ranges) == 1 and ranges[0][0] == 0
            assert last[0] < ranges[0][1] <= size, (blob, level)
        assert part.nbytes <= whole.nbytes


def test_a_small_region_needs_a_fraction_of_the_prefix():
    container = _container("2d-u8-b2")
    m = container.manifest
    plan = region_plan(container, m.levels, quad_box(2, (0.6, 0.1, 0.7, 0.2)), gap=0)
    assert plan.nbytes < 0.5 * level_prefix(m, m.levels).nbytes


class _Planned(Container):
    """``container`` with only the bytes of ``ranges``; every other byte reads 0."""

    def __init__(self, container: Container, ranges: dict[str, list[tuple[int, int]]]) -> None:
        super().__init__(container.manifest, b"", "planned")
        self.blobs = {}
        for name, spec in container.manifest.blobs.items():
            buf = bytearray(spec.nbytes)
            for s, e in ranges.get(name, []):
                buf[s:e] = container.blob_bytes(name)[s:e]
            self.blobs[name] = buf

    def blob_bytes(self, name: str) -> memoryview:
        return memoryview(self.blobs[name])


@pytest.mark.gl
@pytest.mark.parametrize("filter", ["nearest", "linear"])
@pytest.mark.parametrize("name", ["2d-u8-b2", "2d-u8-b1-chroma-cut", "3d-f16-b1", "1d-u8-b0"])
def test_a_region_plan_renders_its_region_bit_identical(quad: ModuleType, name: str, filter: str):
    container = _container(name)
    m = container.manifest
    leading = (0.3,) * max(m.dims - 2, 0)
    with quad.QuadRenderer(container, filter) as full:
        for region in REGIONS[:3]:
            region = region if m.dims > 1 else (region[0], 0.0, region[2], 1.0)
            box = quad_box(m.dims, region, leading)
            for level in range(m.base_levels + 1, m.levels + 1):
                plan = region_plan(container, level, box, gap=0)
                size = tuple(2 * s for s in texel_size(m, level, region))
                planned = _Planned(container, plan.ranges)
                with quad.QuadRenderer(planned, filter, max_level=level) as part:
                    for shown in (level, level - 1):
                        got = part.render(size, shown, leading, region)
                        want = full.render(size, shown, leading, region)
                        assert np.array_equal(got, want), (region, level, shown)


@pytest.mark.gl
def test_the_region_test_sees_a_missing_run(quad: ModuleType):
    """Dropping the region's runs of coefficients (keeping the levels fetched whole)
    changes the frame."""
    container = _container("2d-u8-b2")
    m = container.manifest
    region = REGIONS[0]
    plan = region_plan(container, m.levels, quad_box(2, region), gap=0)
    ranges = {k: list(v) for k, v in plan.ranges.items()}
    ranges["coeffs0"] = ranges["coeffs0"][:1]
    size = texel_size(m, m.levels, region)
    with (
        quad.QuadRenderer(container) as full,
        quad.QuadRenderer(_Planned(container, ranges)) as part,
    ):
        got = part.render(size, m.levels, (), region)
        assert not np.array_equal(got, full.render(size, m.levels, (), region))
