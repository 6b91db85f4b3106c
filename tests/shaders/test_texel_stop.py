"""``wt_texel_stop`` on the GPU: the value of ``wt_texel`` and the level where the walk
stopped, against a numpy walk of the reference decoder's arrays; and the claim it makes
(the level is constant over the stop level's texel) against the decoded level."""

from __future__ import annotations

import importlib
from functools import cache

import numpy as np
import pytest

from wavetex.client.context import HeadlessContext
from wavetex.encoder.container import Container
from wavetex.encoder.decoder import TreeReader, decode, sample
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.shaders import quad_vertex_source, sampler_source

# Pixel (x, y) of a render of level L's (x, y) extent holds texel (x, y, wt_stop_z) of L:
# .x = wt_texel's first channel, .y = wt_texel_stop's first channel, .z = stop.
FRAGMENT = """
uniform int wt_stop_level;
uniform int wt_stop_z;
out vec4 wt_stop_color;
void main() {
    ivec4 t = ivec4(ivec2(gl_FragCoord.xy), wt_stop_z, 0);
    int stop;
    vec4 v = wt_texel_stop(t, wt_stop_level, stop);
    wt_stop_color = vec4(wt_texel(t, wt_stop_level).x, v.x, float(stop), 0.0);
}
"""


def _volume(shape: tuple[int, ...]) -> np.ndarray:
    """Noise in one corner block (deep subtrees), noise constant over 2x2x2 blocks in the
    opposite half (walks that stop one level early), zero elsewhere (zero groups: walks
    that stop at the first node level)."""
    rng = np.random.default_rng(11)
    data = np.zeros((*shape, 1), np.float32)
    data[tuple(slice(0, s // 3) for s in shape)] = rng.random((*(s // 3 for s in shape), 1))
    half = tuple(s // 2 for s in shape)
    blocks = rng.random(tuple(h // 2 for h in half))
    for axis in range(len(shape)):
        blocks = blocks.repeat(2, axis)
    data[tuple(slice(h, 2 * h) for h in half)] = blocks[..., None]
    return data


@cache
def _container(shape: tuple[int, ...]) -> Container:
    options = EncodeOptions(threshold=0.01, quant="f32", base_levels=1)
    return encode(_volume(shape), options).container()


def _numpy_stop(r: TreeReader, texels: np.ndarray, level: int) -> np.ndarray:
    """The stop level of integer texels ``(m, dims)`` (array order) of ``level``, walking
    ``r.pointer`` as :func:`wavetex.encoder.decoder._texel_values` does."""
    m = r.m
    b = m.base_levels
    stop = np.full(len(texels), level, np.int64)
    if level <= b:
        return stop
    shift = level - b
    node = (1 << m.dims) + np.ravel_multi_index(tuple((texels >> shift).T), m.level_shape(b))
    weights = (1 << (m.dims - 1 - np.arange(m.dims))).astype(np.int64)
    done = np.zeros(len(texels), bool)
    for i in range(shift - 1):
        q = ((texels >> (shift - 1 - i)) & 1) @ weights
        inner = node >= 1 << m.dims
        node = np.where(inner, r.pointer[np.where(inner, node, 0)], 0) + q
        entered = inner & (node < 1 << m.dims) & ~done
        stop[entered] = b + i + 1
        done |= entered
    return stop


def _render(container: Container, level: int, z: int, early_exit: bool) -> np.ndarray:
    """``(height, width, 4)`` float32 of :data:`FRAGMENT` at level ``level``, slice ``z``."""
    quad = importlib.import_module("wavetex.client.quad")
    from OpenGL import GL

    from wavetex.client.textures import upload

    m = container.manifest
    shape = m.level_shape(level)
    size = (shape[-1], shape[-2])
    fragment = sampler_source(m, early_exit=early_exit) + FRAGMENT
    program = quad.link_program(quad_vertex_source(), fragment)
    textures = upload(container)
    vao = int(GL.glGenVertexArrays(1))
    try:
        with quad.framebuffer(size):
            GL.glUseProgram(program)
            textures.bind(program)
            GL.glUniform1i(GL.glGetUniformLocation(program, "wt_stop_level"), level)
            GL.glUniform1i(GL.glGetUniformLocation(program, "wt_stop_z"), z)
            quad.timed_draws(vao, 1)
            return quad.read_pixels(size)
    finally:
        GL.glDeleteProgram(program)
        textures.delete()
        GL.glDeleteVertexArrays(1, [vao])


def _check_constant(decoded: np.ndarray, texels: np.ndarray, stop: np.ndarray, level: int) -> None:
    """Every texel of ``level`` inside the stop-level texel of each texel has its value."""
    for t, s in zip(texels, stop, strict=True):
        k = level - int(s)
        block = tuple(slice((c >> k) << k, ((c >> k) + 1) << k) for c in t)
        values = decoded[block]
        assert np.array_equal(values, np.broadcast_to(decoded[tuple(t)], values.shape)), (t, s)


def test_numpy_stop_sees_zero_groups():
    """The reference stop is not trivially the level: the volume has early stops."""
    container = _container((16, 16, 16))
    r = TreeReader(container)
    m = container.manifest
    texels = np.stack(np.meshgrid(*map(np.arange, m.shape), indexing="ij"), -1).reshape(-1, 3)
    stop = _numpy_stop(r, texels, m.levels)
    assert (stop < m.levels).mean() > 0.5 and (stop == m.levels).any()
    assert len(set(stop.tolist())) >= 3  # stops at several node levels
    decoded = decode(container, m.levels)
    pick = np.random.default_rng(0).choice(len(texels), 300, replace=False)
    _check_constant(decoded, texels[pick], stop[pick], m.levels)
    with pytest.raises(AssertionError):  # the check can fail: one level too coarse
        _check_constant(decoded, texels, np.maximum(stop - 1, 0), m.levels)


@pytest.mark.gl
@pytest.mark.parametrize("early_exit", [True, False])
def test_texel_stop_matches_numpy_walk(gl: HeadlessContext, early_exit: bool):
    container = _container((16, 16, 16))
    m = container.manifest
    r = TreeReader(container)
    for level in range(m.levels + 1):
        shape = m.level_shape(level)
        for z in sorted({0, shape[0] // 3, shape[0] - 1}):
            got = _render(container, level, z, early_exit)
            ys, xs = np.meshgrid(np.arange(shape[1]), np.arange(shape[2]), indexing="ij")
            texels = np.stack([np.full_like(ys, z), ys, xs], -1).reshape(-1, 3)
            want_stop = _numpy_stop(r, texels, level).reshape(ys.shape)
            assert np.array_equal(got[..., 2], want_stop), (level, z)
            assert np.array_equal(got[..., 0], got[..., 1])  # wt_texel is wt_texel_stop
            points = (texels + 0.5) / np.array(shape)
            want = sample(container, points, level).reshape(*ys.shape, -1)[..., 0]
            assert np.abs(got[..., 1] - want).max() <= 1e-6  # float32 sums, values in [0, 1]
