"""Hypothesis strategies and float64 references shared by the encoder tests."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st
from numpy.typing import NDArray

PATTERNS = ("constant", "noise", "checkerboard", "smooth", "hdr")
MAX_EXTENT = {1: 300, 2: 40, 3: 13, 4: 7}
EPS32 = float(np.finfo(np.float32).eps)


def make_data(
    shape: tuple[int, ...], channels: int, dtype: str, pattern: str, seed: int
) -> NDArray:
    """A dataset ``(*shape, channels)`` of ``dtype`` filled with ``pattern``."""
    rng = np.random.default_rng(seed)
    full = (*shape, channels)
    if pattern == "constant":
        unit = np.full(full, rng.random())
    elif pattern == "noise":
        unit = rng.random(full)
    elif pattern == "checkerboard":
        parity = sum(np.indices(shape)) % 2
        unit = np.repeat(parity[..., None], channels, axis=-1).astype(np.float64)
    elif pattern == "smooth":
        grids = np.meshgrid(*[np.linspace(0, 3, s) for s in shape], indexing="ij")
        unit = np.stack([np.sin(sum(grids) + c) * 0.5 + 0.5 for c in range(channels)], -1)
    else:  # hdr: 1e-6 .. 1e6, log-uniform
        unit = 10 ** rng.uniform(-6, 6, full)
    if dtype == "float32":
        return (unit if pattern == "hdr" else unit * 1000 - 250).astype(np.float32)
    top = np.iinfo(dtype).max
    if pattern == "hdr":
        unit = np.log10(unit) / 12 + 0.5
    return np.clip(np.rint(unit * top), 0, top).astype(dtype)


@st.composite
def datasets(draw: st.DrawFn, dims: int | None = None) -> NDArray:
    n = draw(st.integers(1, 4)) if dims is None else dims
    shape = tuple(draw(st.integers(1, MAX_EXTENT[n])) for _ in range(n))
    channels = draw(st.integers(1, 4))
    dtype = draw(st.sampled_from(["uint8", "uint16", "float32"]))
    pattern = draw(st.sampled_from(PATTERNS))
    return make_data(shape, channels, dtype, pattern, draw(st.integers(0, 2**32 - 1)))


def box_level(data: NDArray, levels: int, level: int) -> NDArray[np.float64]:
    """Independent float64 reference of level ``level``: ``levels - level`` times, extend
    each axis to even size by repeating its last slice, then average 2x..x2 blocks."""
    a = data.astype(np.float64)
    dims = a.ndim - 1
    for _ in range(levels - level):
        a = np.pad(a, [(0, s % 2) for s in a.shape[:-1]] + [(0, 0)], mode="edge")
        blocks = a.reshape([v for s in a.shape[:-1] for v in (s // 2, 2)] + [a.shape[-1]])
        a = blocks.mean(axis=tuple(2 * i + 1 for i in range(dims)))
    return a


def walk_tolerance(dims: int, levels: int, magnitude: float) -> float:
    """float32 rounding bound of one encode + decode: each level adds at most ``dims``
    butterflies forward and ``dims`` back (or one ``2**dims``-term sum per level in a walk),
    each rounding a value of at most 2 * magnitude by half an ulp: 2 * dims * eps per level."""
    return 2 * dims * (levels + 1) * EPS32 * max(magnitude, np.finfo(np.float32).tiny)
