"""The volume scene's ray march with skipping (uniform space from the tree walk's stop
level, early termination) against the unskipped march (``skip=False``: ``WT_NO_SKIP``),
on llvmpipe, at small sizes.

The bound, per 8-bit channel: at most 1 step. Early termination stops a ray at opacity
``A >= volume_saturation(exposure)``; what the rest would add changes a channel by at
most ``(1 - A) max(colour, background)`` < 0.25 / 255 (scenes.volume_saturation). The
uniform-space skip composites n equal samples in closed form (the value is the one the
unskipped march reads there: the same walk sums), which differs from n steps only by
float32 rounding (~1e-6). So the unrounded outputs differ by less than half a step, and
the rounded ones by at most one (a pixel differs where the two straddle a rounding
boundary: a few percent of them).
"""

from __future__ import annotations

import functools
import os
from types import ModuleType

import numpy as np
import pytest

from wavetex.client.context import HeadlessContext
from wavetex.encoder.container import Container
from wavetex.encoder.encoding import EncodeOptions, encode

pytestmark = pytest.mark.gl
SIZE = (96, 72)
BOUND_8BIT = 1  # see the module docstring


@pytest.fixture
def scenes(gl: HeadlessContext) -> ModuleType:
    import wavetex.client.scenes as module

    return module


@functools.cache
def synthetic() -> Container:
    """32^3 float32, 0 (transparent under the window (0.05, 1)) but in the low half of
    array axis 0: a uniform block (value 0.7, 8^3, aligned: a subtree without children),
    a one-voxel bright slab just past the block's +x face (where the linear filter's taps
    straddle the block's edge) and a small smooth blob (never uniform). Walked from the
    root (base_levels 0), so that the empty half is a few large blocks."""
    data = np.zeros((32, 32, 32), np.float32)
    data[8:16, 8:16, 16:24] = 0.7
    data[8:16, 8:16, 24] = 1.0  # array axis 2 = texture x, just past the block
    grid = np.stack(np.meshgrid(*[np.arange(32)] * 3, indexing="ij"), -1)
    data += 0.9 * np.exp(-((grid - (6, 22, 6)) ** 2).sum(-1) / 4.0).astype(np.float32)
    options = EncodeOptions(threshold=1e-4, quant="f32", base_levels=0)
    return encode(data[..., None], options, kind="volume").container()


@functools.cache
def real() -> Container:
    """nibabel's example4d.nii.gz (its first volume, 128 x 96 x 24 int16 EPI, 61% zero
    background), shipped with nibabel (a core dependency), default encode."""
    import nibabel

    path = os.path.join(os.path.dirname(nibabel.__file__), "tests", "data", "example4d.nii.gz")
    data = np.asanyarray(nibabel.load(path).dataobj)[..., 0]
    return encode(np.ascontiguousarray(data)[..., None], EncodeOptions(), kind="volume").container()


def _render(scenes: ModuleType, c: Container, skip: bool, **kw) -> np.ndarray:
    args = scenes.SceneArgs(width=SIZE[0], height=SIZE[1], skip=skip, frames=0, **kw)
    return scenes.render_frames("volume", c, args).color


def _walked(scenes: ModuleType, monkeypatch, c: Container, skip: bool, **kw) -> np.ndarray:
    """Samples walked per pixel (WT_VOLUME_STEPS: red = count / 255)."""
    with monkeypatch.context() as patch:
        patch.setattr(scenes, "volume_fragment", functools.partial(scenes.volume_fragment,
                                                                   steps=True))  # fmt: skip
        return _render(scenes, c, skip, **kw)[..., 0].astype(int)


def _difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a.astype(int) - b.astype(int)).max(axis=-1)


@pytest.mark.parametrize("filter", ["linear", "nearest"])
def test_skip_matches_the_unskipped_march(scenes: ModuleType, filter: str) -> None:
    c = synthetic()
    kw = {"window": (0.05, 1.0), "slices": 48, "filter": filter}
    off, on = _render(scenes, c, False, **kw), _render(scenes, c, True, **kw)
    background = np.abs(
        off[..., :3].astype(int) - np.round(np.asarray(scenes.BACKGROUND[:3]) * 255)
    )
    assert (background.max(axis=-1) > 20).mean() > 0.03, "the volume is not in the picture"
    assert _difference(on, off).max() <= BOUND_8BIT
    assert (_difference(on, off) > 0).mean() < 0.1


def test_skip_walks_fewer_samples(scenes: ModuleType, monkeypatch) -> None:
    """The skipping is real: over the pixels whose ray meets the volume, skipping walks
    at most 45% of the samples the unskipped march walks (measured 33%: the empty half is
    crossed block by block, the uniform block in closed form, rays end in it), and no
    pixel walks more."""
    c = synthetic()
    kw = {"window": (0.05, 1.0), "slices": 48}
    off = _walked(scenes, monkeypatch, c, False, **kw)
    on = _walked(scenes, monkeypatch, c, True, **kw)
    seen = off > 0
    assert seen.mean() > 0.2 and off.max() <= 48
    assert np.all(on <= off)
    assert on[seen].sum() < 0.45 * off[seen].sum()


def test_the_checker_sees_a_block_edge_skipped_wrongly(scenes: ModuleType, monkeypatch):
    """The comparison above can fail: a skip region that ignores the linear filter's half
    texel at the block's faces (taps outside the block) misses the slab past the block."""
    c = synthetic()
    kw = {"window": (0.05, 1.0), "slices": 48, "filter": "linear"}
    off = _render(scenes, c, False, **kw)
    original = scenes.scene_glsl
    text = original("scene_volume.glsl")
    wrong = text.replace("float inset = 0.5;", "float inset = 0.0;")
    assert wrong != text
    with monkeypatch.context() as patch:
        patch.setattr(
            scenes,
            "scene_glsl",
            lambda name: wrong if name == "scene_volume.glsl" else original(name),
        )
        on = _render(scenes, c, True, **kw)
    assert _difference(on, off).max() > 4 * BOUND_8BIT


def test_real_volume(scenes: ModuleType, monkeypatch) -> None:
    """A real MRI volume, its default encode, the scene's defaults (its window from the
    encoder's stats): skipping on and off within the bound, fewer samples walked
    (measured 70% of the unskipped march's: EPI noise leaves few uniform blocks)."""
    c = real()
    off, on = _render(scenes, c, False, slices=64), _render(scenes, c, True, slices=64)
    assert _difference(on, off).max() <= BOUND_8BIT
    assert (_difference(on, off) > 0).mean() < 0.1
    walked_off = _walked(scenes, monkeypatch, c, False, slices=64)
    walked_on = _walked(scenes, monkeypatch, c, True, slices=64)
    assert walked_on.sum() < 0.8 * walked_off.sum()


def test_skip_is_the_default_and_reported(scenes: ModuleType) -> None:
    assert scenes.SceneArgs().skip is True
    args = scenes.SceneArgs(width=32, height=24, slices=8, skip=False)
    _, stats = scenes.render("volume", synthetic(), args)
    assert stats["skip"] is False
    assert 0.99 < scenes.volume_saturation(1.0) < 1.0
    # the early-termination bound: (1 - A) max(colour, background) < a quarter step
    bright = max(max(scenes.VOLUME_HIGH), max(scenes.VOLUME_LOW))
    for exposure in (0.5, 1.0, 3.0):
        rest = 1 - scenes.volume_saturation(exposure)
        assert rest * max(exposure * bright, max(scenes.BACKGROUND[:3])) * 255 < 0.25
