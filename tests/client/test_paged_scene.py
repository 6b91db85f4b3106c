"""Paged textures in a pyrender scene (:mod:`wavetex.client.scene_renderer`): a plane seen
in perspective, draped with a container through the paged sampler, refined until no page
is missing, gives the same RGBA bytes as the unpaged draw; its first frame differs."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

from wavetex.client.context import HeadlessContext
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.plan import PageLayout
from wavetex.shaders import sampler_source

FRAGMENT = """
in vec2 uv_0;
uniform int wt_level;
out vec4 frag_color;
void main() {
    frag_color = vec4(clamp(wt_sample_lod(uv_0, wt_level).xyz, 0.0, 1.0), 1.0);
}
"""


@pytest.mark.gl
def test_paged_plane_equals_unpaged(gl: HeadlessContext):
    pyrender = pytest.importorskip("pyrender")
    from pyrender.constants import RenderFlags

    sr = importlib.import_module("wavetex.client.scene_renderer")
    paging = importlib.import_module("wavetex.client.paging")
    textures_mod = importlib.import_module("wavetex.client.textures")

    data = np.random.default_rng(4).random((256, 256, 3)).astype(np.float32)
    container = encode(data, EncodeOptions(threshold=0.02, quant="u8", base_levels=2)).container()
    m = container.manifest
    positions = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float32)
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
    faces = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
    normals = np.tile(np.array([0, 0, 1], np.float32), (4, 1))

    def draw(textures: object, fragment: str) -> tuple[object, object]:
        scene = pyrender.Scene(bg_color=(0, 0, 0, 0))
        camera = pyrender.PerspectiveCamera(yfov=0.9)
        pose = np.eye(4)
        pose[:3, 3] = (0.0, -1.2, 1.1)
        angle = 0.8
        c, s = np.cos(angle), np.sin(angle)
        pose[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
        scene.add(camera, pose=pose)
        prim = pyrender.Primitive(
            positions=positions, normals=normals, texcoord_0=uv, indices=faces
        )
        mesh = pyrender.Mesh([prim])
        scene.add(mesh)
        renderer = sr.WavetexRenderer(96, 64)
        renderer.shade(mesh, sr.Shading(fragment, textures, {"wt_level": m.levels}))
        return renderer, scene

    flags = RenderFlags.OFFSCREEN | RenderFlags.RGBA
    flat_textures = textures_mod.upload(container)
    renderer, scene = draw(flat_textures, sampler_source(m) + FRAGMENT)
    try:
        want, _ = renderer.render(scene, flags)
    finally:
        renderer.delete()
        flat_textures.delete()
    layout = PageLayout(m, 64)
    paged = paging.PagedTextures(container, 1 << 20, 64)
    fragment = sampler_source(m, pages=layout, feedback=True) + FRAGMENT
    renderer, scene = draw(paged, fragment)
    frames = []
    try:
        stats = paging.refine(paged, lambda: frames.append(renderer.render(scene, flags)[0]))
    finally:
        renderer.delete()
        paged.delete()
    assert stats.converged and stats.rounds >= 3
    assert (np.asarray(want)[..., 3] > 0).mean() > 0.5  # the plane fills the frame
    assert np.array_equal(frames[-1], want)
    assert not np.array_equal(frames[0], want)  # the check can fail: the first is coarser


@pytest.mark.gl
def test_paged_terrain_equals_the_unpaged_frame(gl: HeadlessContext):
    """The terrain scene with a GPU budget below its view's level prefix renders paged and
    refines to the unpaged frame's RGBA bytes (the PNG ``wavetex render`` writes)."""
    pytest.importorskip("pyrender")
    scenes = importlib.import_module("wavetex.client.scenes")
    from wavetex.encoder.plan import level_prefix

    rng = np.random.default_rng(8)
    y, x = np.mgrid[0:192, 0:256] / 64.0
    rgb = np.stack([0.5 + 0.4 * np.sin(3 * x), 0.5 + 0.4 * np.cos(2 * y), 0.3 + 0.2 * x / 4], -1)
    data = np.clip(rgb + 0.05 * rng.random(rgb.shape), 0, 1)
    container = encode((data * 255).astype(np.uint8), EncodeOptions(threshold=1.0),
                       kind="image").container()  # fmt: skip
    m = container.manifest
    # a close-up of one corner at the finest level: it reads a part of the pages only
    close = scenes.Camera(eye=(0.55, -0.45, 0.35), target=(0.55, 0.25, 0.0))
    base = {"width": 96, "height": 72, "frames": 0, "grid": 33, "camera": close,
            "level": m.levels}  # fmt: skip
    flat = scenes.render_frames("terrain", container, scenes.SceneArgs(**base))
    assert (flat.color[..., 3] > 0).mean() > 0.5  # the terrain fills the frame
    budget = level_prefix(m, flat.level).nbytes // 2
    paged = scenes.render_frames(
        "terrain", container, scenes.SceneArgs(**base, budget=budget, page_nodes=64)
    )
    stats = paged.stats["paging"]
    assert stats["converged"] and stats["rounds"] >= 2, stats
    assert stats["resident_bytes"] <= budget
    assert paged.level == flat.level
    np.testing.assert_array_equal(paged.color, flat.color)
    # a budget the prefix fits renders unpaged, as before
    roomy = scenes.render_frames("terrain", container, scenes.SceneArgs(**base, budget=1 << 30))
    assert "paging" not in roomy.stats
    np.testing.assert_array_equal(roomy.color, flat.color)
