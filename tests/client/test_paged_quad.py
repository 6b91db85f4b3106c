"""The paged sampler (``WT_PAGED``, :mod:`wavetex.client.paging`) on the GPU: every render
during refinement equals a numpy walk that stops at the same absent pages, and the
converged frame equals the reference decoder and, bit for bit, the unpaged render; at
budgets from "everything fits" to "every frame evicts", and on a dataset whose level
prefix exceeds the budget."""

from __future__ import annotations

from functools import cache
from types import ModuleType

import numpy as np
import pytest

from tests.client.test_quad import LEADING, TOLERANCE, _container, _size
from wavetex.encoder.container import Container
from wavetex.encoder.decoder import TreeReader, sample, to_output
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.errors import InputError
from wavetex.encoder.plan import PageLayout, level_prefix

PAGED_CASES = [
    "2d-f32-sparse-b2",
    "2d-u8-b1-chroma-cut",
    "2d-rgba-f16-b1-opponent",
    "3d-u8-sparse-b2",
    "4d-f16-b1-opponent",
    "1d-u8-sparse-b0",
]
PAGE_NODES = 32  # small pages: these containers have 10..100 of them


def _paged_walk(
    c: Container, points: np.ndarray, level: int, resident: set[int], page_nodes: int
) -> np.ndarray:
    """Nearest samples at ``points`` ``(m, dims)`` of ``level`` by the reference arrays,
    the walk stopping where a node's page is not in ``resident`` (docs: paging)."""
    r = TreeReader(c)
    m = r.m
    b, z = m.base_levels, 1 << m.dims
    size = np.array(m.level_shape(level))
    t = np.clip(np.floor(points * size).astype(np.int64), 0, size - 1)
    if level <= b:
        return to_output(m, r.base[level][tuple(t.T)])
    shift = level - b
    value = r.base[b][tuple((t >> shift).T)].astype(np.float32)
    node = z + np.ravel_multi_index(tuple((t >> shift).T), m.level_shape(b))
    live = np.ones(len(t), bool)
    signs = np.array([[(-1) ** bin(j & q).count("1") for j in range(1, z)] for q in range(z)])
    weights = 1 << (m.dims - 1 - np.arange(m.dims))
    present = np.zeros(PageLayout(m, page_nodes).count + 1, bool)
    present[list(resident)] = True
    for i in range(shift):
        live &= present[node // page_nodes]
        q = ((t >> (shift - 1 - i)) & 1) @ weights
        d = r.coeffs[node].reshape(-1, m.channels, z - 1)
        value += np.where(live[:, None], np.einsum("mcd,md->mc", d, signs[q]), 0)
        if i + 1 < shift:
            node = r.pointer[node] + q
            live &= node >= z
    return to_output(m, value)


def _check(got: np.ndarray, want: np.ndarray, span: float, what: str) -> None:
    error = float(np.abs(got.astype(np.float64) - want.reshape(got.shape)).max())
    assert error <= TOLERANCE * span, f"{what}: {error:.3g}"


@pytest.mark.gl
@pytest.mark.parametrize("name", PAGED_CASES)
def test_paged_quad_converges_to_the_reference(quad: ModuleType, name: str):
    """Every level and slice, nearest and linear, from nothing resident: the converged
    frame equals the reference and the unpaged frame exactly; the first equals the base."""
    container, span = _container(name)
    m = container.manifest
    size = _size(m.shape)
    for filter in ("nearest", "linear"):
        with (
            quad.QuadRenderer(container, filter) as flat,
            quad.QuadRenderer(container, filter, budget=1 << 20, page_nodes=PAGE_NODES) as paged,
        ):
            assert paged.textures.allocated_bytes <= 1 << 20
            for leading in LEADING[m.dims]:
                points = quad.pixel_points(m.dims, size, leading).reshape(-1, m.dims)
                for level in range(m.levels, -1, -1):  # finest first: cold caches
                    got, stats = paged.refine(size, level, leading)
                    assert stats.converged, (name, level)
                    want = sample(container, points, level, filter)
                    _check(got, want, span, f"{name} {filter} level {level}")
                    assert np.array_equal(got, flat.render(size, level, leading))


@pytest.mark.gl
@pytest.mark.parametrize("name", ["2d-f32-sparse-b2", "3d-u8-sparse-b2", "4d-f16-b1-opponent"])
def test_refinement_frames_are_exact_coarser_renders(quad: ModuleType, name: str):
    """Each round's frame (nearest, finest level) equals the numpy walk that stops at the
    pages resident during that round; the first round: the base level."""
    container, span = _container(name)
    m = container.manifest
    size = _size(m.shape)
    leading = LEADING[m.dims][0]
    points = quad.pixel_points(m.dims, size, leading).reshape(-1, m.dims)
    paging = __import__("wavetex.client.paging", fromlist=["refine"])
    with quad.QuadRenderer(container, budget=1 << 20, page_nodes=PAGE_NODES) as r:
        frames: list[tuple[np.ndarray, set[int]]] = []
        with quad.framebuffer(size):

            def draw() -> None:
                r.use(size, m.levels, leading)
                quad.timed_draws(r.vao, 1)
                frame = quad.read_pixels(size)[..., : m.channels]
                frames.append((frame, set(r.textures.lru)))

            stats = paging.refine(r.textures, draw)
        assert stats.converged and stats.rounds == len(frames) >= 3
        base = sample(container, points, m.base_levels)
        _check(frames[0][0], base, span, "round 0 = base level")
        for i, (frame, resident) in enumerate(frames):
            want = _paged_walk(container, points, m.levels, resident, PAGE_NODES)
            _check(frame, want, span, f"{name} round {i}")
        with pytest.raises(AssertionError):  # the check can fail: round 1 is not round 0
            _check(frames[1][0], base, span, "round 1")


def _tiles(n: int) -> list[tuple[float, float, float, float]]:
    step = 1.0 / n
    return [
        (i * step, j * step, (i + 1) * step, (j + 1) * step) for j in range(n) for i in range(n)
    ]


@cache
def _tiled() -> tuple[Container, float]:
    """128^2 noise: close-ups of different tiles need mostly different pages."""
    data = np.random.default_rng(9).random((128, 128, 1)).astype(np.float32)
    options = EncodeOptions(threshold=0.05, quant="f16", base_levels=2)
    return encode(data, options).container(), float(np.ptp(data))


# Close-ups of 16 tiles in turn, one texel per pixel.
VIEWS = _tiles(4)


def _working_sets(quad: ModuleType, container: Container) -> list[set[int]]:
    """The pages each view reads once converged, each from a cold cache."""
    sets = []
    for region in VIEWS:
        with quad.QuadRenderer(container, budget=64 << 20, page_nodes=PAGE_NODES) as r:
            r.refine((32, 32), None, (), region)
            sets.append(set(r.textures.lru))
    return sets


@pytest.mark.gl
@pytest.mark.parametrize("budget", ["all", "half", "tight"])
def test_budgets_down_to_eviction_every_frame(quad: ModuleType, budget: str):
    """The views of VIEWS in turn at budgets of room for every page (no eviction), half
    of them, and the largest view's pages only (each frame needs pages the previous ones
    hold: every frame evicts): every frame converges, exact, within the budget."""
    container, span = _tiled()
    m = container.manifest
    sets = _working_sets(quad, container)
    largest, everything = max(map(len, sets)), len(set().union(*sets))
    slots = {"all": everything, "half": max(largest, everything // 2), "tight": largest}[budget]
    if budget == "tight":  # each frame's pages and the previous frame's overflow the slots
        assert all(len(a | b) > slots for a, b in zip(sets, sets[1:], strict=False))
    layout = PageLayout(m, PAGE_NODES)
    fixed = m.blobs["base"].level_ranges[m.base_levels][1]
    fixed += 5 * layout.table_width * layout.table_height
    size, evictions = (32, 32), []
    with (
        quad.QuadRenderer(container) as flat,
        quad.QuadRenderer(
            container, budget=fixed + slots * layout.nbytes, page_nodes=PAGE_NODES
        ) as paged,
    ):
        assert paged.textures.slots == slots
        for region in VIEWS:
            got, stats = paged.refine(size, m.levels, (), region)
            assert stats.converged, (budget, region)
            assert stats.resident_bytes <= paged.textures.allocated_bytes
            assert paged.textures.allocated_bytes <= fixed + slots * layout.nbytes
            points = quad.pixel_points(m.dims, size, (), region).reshape(-1, m.dims)
            _check(got, sample(container, points, m.levels), span, f"{region}")
            assert np.array_equal(got, flat.render(size, m.levels, (), region))
            evictions.append(stats.evicted)
    assert (budget == "all") == (not any(evictions)), evictions
    if budget == "tight":
        assert all(e > 0 for e in evictions[1:]), evictions


@pytest.mark.gl
def test_close_up_at_the_finest_level_beyond_the_budget(quad: ModuleType):
    """A 512^2 dataset whose level prefix is several times the budget: a close-up still
    converges at the finest level, exact, within the budget."""
    from wavetex.client.paging import use_paging

    rng = np.random.default_rng(5)
    data = rng.random((512, 512, 3)).astype(np.float32)
    container = encode(data, EncodeOptions(threshold=0.02, quant="f16", base_levels=3)).container()
    m = container.manifest
    budget = 256 << 10
    assert level_prefix(m, m.levels).nbytes > 4 * budget and use_paging(m, m.levels, budget)
    region, size = (0.5, 0.25, 0.5625, 0.3125), (64, 64)
    with quad.QuadRenderer(container, budget=budget) as paged:
        got, stats = paged.refine(size, m.levels, (), region)
        assert stats.converged and paged.textures.allocated_bytes <= budget
    points = quad.pixel_points(m.dims, size, (), region).reshape(-1, m.dims)
    _check(got, sample(container, points, m.levels), float(np.ptp(data)), "close-up")


@pytest.mark.gl
def test_a_budget_without_room_for_a_page_is_refused(quad: ModuleType):
    container, _ = _container("2d-f32-sparse-b2")
    with pytest.raises(InputError, match="holds no page"):
        quad.QuadRenderer(container, budget=1000)
    tree_less, _ = _container("2d-f32-all-base")  # no node pages at all: the base alone
    base = tree_less.manifest.blobs["base"].nbytes
    with pytest.raises(InputError, match="holds no page"):
        quad.QuadRenderer(tree_less, budget=base - 1)


@pytest.mark.gl
def test_a_frame_beyond_the_budget_stops_coarser_and_exact(quad: ModuleType):
    """The whole 128^2 image at its finest level needs more pages than 8 slots: refinement
    stops (not converged) after a few rounds, and the frame is still an exact render of
    what is resident (the numpy walk stopping at the same pages)."""
    container, span = _tiled()
    m = container.manifest
    layout = PageLayout(m, PAGE_NODES)
    fixed = m.blobs["base"].level_ranges[m.base_levels][1]
    fixed += 5 * layout.table_width * layout.table_height
    size = (128, 128)
    with quad.QuadRenderer(container, budget=fixed + 8 * layout.nbytes, page_nodes=32) as r:
        got, stats = r.refine(size, m.levels)
        resident = set(r.textures.lru)
    assert not stats.converged and stats.rounds < 10 and len(resident) == 8
    points = quad.pixel_points(m.dims, size).reshape(-1, m.dims)
    _check(got, _paged_walk(container, points, m.levels, resident, PAGE_NODES), span, "stopped")


@pytest.mark.gl
def test_max_rounds_returns_the_render_of_what_is_resident(quad: ModuleType):
    container, span = _tiled()
    m = container.manifest
    size = (64, 64)
    points = quad.pixel_points(m.dims, size).reshape(-1, m.dims)
    with quad.QuadRenderer(container, budget=8 << 20, page_nodes=PAGE_NODES) as r:
        got, stats = r.refine(size, m.levels, max_rounds=2)
        resident = set(r.textures.lru)
    assert stats.rounds == 2 and not stats.converged and resident
    _check(got, _paged_walk(container, points, m.levels, resident, PAGE_NODES), span, "2 rounds")
