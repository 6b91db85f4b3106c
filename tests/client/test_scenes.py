"""The pyrender scenes (wavetex.client.scenes): each renders without GL errors and not
blank, and one numeric check per scene against numpy (the reference decoder and the
scenes' documented shading), at small sizes (llvmpipe is slow)."""

from __future__ import annotations

import ctypes
from functools import cache
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from wavetex.client.context import HeadlessContext
from wavetex.encoder import brdf
from wavetex.encoder.container import Container
from wavetex.encoder.decoder import sample
from wavetex.encoder.display import srgb_decode, srgb_encode
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.plan import level_prefix
from wavetex.encoder.readers import read_dataset

pytestmark = pytest.mark.gl
SIZE = (96, 72)
# 8-bit output: half a step of rounding, plus float32 shading and the uv / normal
# interpolation at a pixel centre (on smooth data); measured 0.41 (terrain) and 0.95
# (volume) steps on llvmpipe: 2 steps of 255.
TOLERANCE_8BIT = 2.0


@pytest.fixture
def scenes(gl: HeadlessContext) -> ModuleType:
    import wavetex.client.scenes as module

    return module


@cache
def image_container() -> Container:
    """A smooth RGB uint8 image (40, 52, 3): ramps and a slow wave."""
    y, x = np.mgrid[0:40, 0:52] / 40.0
    rgb = np.stack([0.2 + 0.6 * x / 1.3, 0.3 + 0.5 * y, 0.5 + 0.3 * np.sin(3 * x + 2 * y)], -1)
    data = (rgb * 255).round().astype(np.uint8)
    return encode(data, EncodeOptions(threshold=1.0), kind="image").container()


@cache
def volume_container() -> Container:
    """A smooth float32 volume (12, 16, 20, 1) in [0, 1]."""
    grids = np.meshgrid(*[np.linspace(0, 1, s) for s in (12, 16, 20)], indexing="ij")
    data = 0.5 + 0.25 * np.sin(3 * grids[0] + 1) * np.cos(2 * grids[1]) + 0.2 * grids[2]
    options = EncodeOptions(threshold=1e-3, quant="f32")
    return encode(data[..., None].astype(np.float32), options, kind="volume").container()


@cache
def brdf_container() -> Container:
    d = read_dataset("analytic:ward:8")
    return encode(d.data, EncodeOptions(target_psnr=40), kind=d.kind, extra=d.extra).container()


def bump_dem(path: Path) -> Path:
    """A Gaussian hill (41, 51) centred on the middle sample, as .npy."""
    y, x = np.mgrid[-20:21, -25:26]
    np.save(path, 300.0 * np.exp(-(x**2 + y**2) / 200.0))
    return path


def test_every_scene_renders(scenes: ModuleType, tmp_path: Path) -> None:
    containers = {
        "terrain": image_container(),
        "volume": volume_container(),
        "brdf": brdf_container(),
    }
    background = (np.asarray(scenes.BACKGROUND) * 255).round()
    for name in scenes.SCENES:
        args = scenes.SceneArgs(width=SIZE[0], height=SIZE[1], dem=bump_dem(tmp_path / "d.npy"),
                                grid=33, slices=24, frames=1)  # fmt: skip
        image, stats = scenes.render(name, containers[name], args)  # GL errors raise
        assert image.shape == (SIZE[1], SIZE[0], 4) and image.dtype == np.uint8
        differs = np.abs(image[..., :3].astype(float) - background[:3]).max(axis=-1) > 8
        assert differs.mean() > 0.1, f"{name}: blank render"
        assert image[..., :3].std() > 5, name
        assert stats["fragments"] > 0 and stats["samples_per_second"] > 0
        m = containers[name].manifest
        assert stats["texture_bytes"] == level_prefix(m, stats["level"]).nbytes


def test_auto_level_uploads_only_what_a_distant_view_shows(scenes: ModuleType, tmp_path: Path):
    """Seen from far away, the terrain needs a coarser level than the finest: only that
    prefix is uploaded, and the image is the one an explicit render at that level gives."""
    container = image_container()
    m = container.manifest
    base = {"width": 64, "height": 48, "dem": bump_dem(tmp_path / "d.npy"), "grid": 33}
    far = scenes.Camera(eye=(0.6, -6.0, 5.0))
    auto, stats = scenes.render("terrain", container, scenes.SceneArgs(**base, camera=far))
    assert stats["level"] < m.levels
    assert stats["texture_bytes"] == level_prefix(m, stats["level"]).nbytes
    assert stats["texture_bytes"] < stats["container_bytes"]
    explicit, _ = scenes.render(
        "terrain", container, scenes.SceneArgs(**base, camera=far, level=stats["level"])
    )
    assert np.array_equal(auto, explicit)
    near = scenes.Camera(eye=(0.0, -0.3, 0.25), target=(0.0, 0.0, 0.1))
    _, close = scenes.render("terrain", container, scenes.SceneArgs(**base, camera=near))
    assert close["level"] > stats["level"]  # closer: finer


def test_terrain_centre_pixel(scenes: ModuleType, tmp_path: Path) -> None:
    """The default camera looks at the centre vertex (uv (0.5, 0.5)); at an odd render size
    the centre pixel's ray passes through it. Expected: the reference decoder's sample
    there / 255 as sRGB albedo (the sRGB decode), times ambient + light * max(n . l, 0),
    through the sRGB transfer."""
    dem = bump_dem(tmp_path / "bump.npy")
    width, height = 97, 73
    args = scenes.SceneArgs(width=width, height=height, dem=dem, grid=33, filter="linear")
    image, stats = scenes.render("terrain", image_container(), args)
    _, normals, uv, _ = scenes.terrain_mesh(scenes.load_dem(dem), 33, args.relief)
    centre = len(uv) // 2
    np.testing.assert_allclose(uv[centre], (0.5, 0.5))
    point = np.array([[0.5, 0.5]])
    value = sample(image_container(), point, stats["level"], filter="linear")[0]
    towards, color, intensity = scenes.TERRAIN_LIGHT
    light = np.asarray(towards) / np.linalg.norm(towards)
    lighting = np.asarray(scenes.AMBIENT) + np.asarray(color) * intensity * max(
        float(normals[centre] @ light), 0.0
    )
    albedo = srgb_decode(value / 255.0)
    expected = srgb_encode(albedo * lighting) * 255
    got = image[height // 2, width // 2, :3].astype(float)
    np.testing.assert_allclose(got, expected, atol=TOLERANCE_8BIT)


def test_volume_single_slice(scenes: ModuleType) -> None:
    """One slice through the box centre, seen orthographically from +z: each pixel is the
    transfer function of the reference decoder's value at its world position over the
    background (premultiplied alpha)."""
    c = volume_container()
    width, height = SIZE
    ortho = 1.2
    camera = scenes.Camera(eye=(0.0, 0.0, 4.0), up=(0.0, 1.0, 0.0), ortho=ortho)
    window = (0.3, 0.9)
    args = scenes.SceneArgs(width=width, height=height, camera=camera, slices=1, floor=False,
                            window=window, filter="linear")  # fmt: skip
    image, stats = scenes.render("volume", c, args)
    box = scenes.volume_box(c.manifest)
    np.testing.assert_allclose(stats["slice_spacing"], np.abs(box[2]).sum())  # the box's depth
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    x = ((cols + 0.5) / width * 2 - 1) * ortho * width / height
    y = (1 - (rows + 0.5) / height * 2) * ortho
    world = np.stack([x, y, np.zeros_like(x)], -1)
    u = world @ np.linalg.inv(box).T + 0.5  # array order
    inside = np.all((u > 0.05) & (u < 0.95), axis=-1)
    assert inside.sum() > 1000
    values = sample(c, u[inside], filter="linear")[:, 0]
    rgba = scenes.transfer_function(
        values, window, stats["slice_spacing"] / scenes.REFERENCE_SPACING
    )
    expected = rgba[:, :3] + (1 - rgba[:, 3:]) * np.asarray(scenes.BACKGROUND[:3])
    np.testing.assert_allclose(image[inside][:, :3], expected * 255, atol=TOLERANCE_8BIT)
    outside = np.any((u < -0.05) | (u > 1.05), axis=-1)
    background = np.asarray(scenes.BACKGROUND[:3]) * 255
    np.testing.assert_allclose(
        image[outside][:, :3], np.broadcast_to(background, (outside.sum(), 3)), atol=1
    )


def _float_texture(data: np.ndarray) -> int:
    from OpenGL import GL
    from OpenGL.raw.GL.VERSION import GL_1_0

    height, width, _ = data.shape
    texture = int(GL.glGenTextures(1))
    GL.glBindTexture(GL.GL_TEXTURE_2D, texture)
    for name in (GL.GL_TEXTURE_MIN_FILTER, GL.GL_TEXTURE_MAG_FILTER):
        GL.glTexParameteri(GL.GL_TEXTURE_2D, name, GL.GL_NEAREST)
    GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
    pixels = np.ascontiguousarray(data, np.float32)
    GL_1_0.glTexImage2D(GL.GL_TEXTURE_2D, 0, GL.GL_RGB32F, width, height, 0, GL.GL_RGB,
                        GL.GL_FLOAT, ctypes.c_void_p(pixels.ctypes.data))  # fmt: skip
    return texture


COORDS_MAIN = """
uniform sampler2D wi_tex;
uniform sampler2D wo_tex;
out vec4 color;
void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    color = wt_brdf_coords(texelFetch(wi_tex, p, 0).xyz, texelFetch(wo_tex, p, 0).xyz);
}
"""
# float32 trigonometry against float64: measured up to 2.2e-5 in u (the square-spaced
# theta_h axis amplifies angle errors near 0 by n / (2 sqrt(t))); 1e-4 is 1% of a
# 90-sample texel. The ill-conditioned angles (phi_h near theta_h = 0, phi_d near
# theta_d = 0) are left out: theta_h, theta_d >= 0.02.
COORD_TOLERANCE = 1e-4


@pytest.mark.parametrize("table", ["isotropic", "anisotropic"])
def test_brdf_coords_port(scenes: ModuleType, rng: np.random.Generator, table: str) -> None:
    """The GLSL port (scene_brdf_coords.glsl) equals brdf.brdf_coords for random
    directions above the horizon, rendered into a float target."""
    from OpenGL import GL

    from wavetex.client.scene_renderer import draw_fullscreen

    info = brdf.isotropic_info() if table == "isotropic" else brdf.anisotropic_info(32)
    width, height = 64, 32
    wi, wo = (rng.normal(size=(height, width, 3)) for _ in range(2))
    for w in (wi, wo):
        w[..., 2] = np.abs(w[..., 2]) + 1e-3
        w /= np.linalg.norm(w, axis=-1, keepdims=True)
    wi, wo = wi.astype(np.float32), wo.astype(np.float32)
    textures = [_float_texture(wi), _float_texture(wo)]

    def setup(program: int) -> None:
        for unit, (name, texture) in enumerate(zip(("wi_tex", "wo_tex"), textures, strict=True)):
            GL.glActiveTexture(GL.GL_TEXTURE0 + unit)
            GL.glBindTexture(GL.GL_TEXTURE_2D, texture)
            GL.glUniform1i(GL.glGetUniformLocation(program, name), unit)

    source = "#version 330 core\n" + scenes.brdf_coords_source(info) + COORDS_MAIN
    try:
        got = draw_fullscreen(source, (width, height), setup)
    finally:
        GL.glDeleteTextures(2, textures)
    n = len(info["axes"])
    expected = brdf.brdf_coords(info, wi.astype(float), wo.astype(float))[..., ::-1]
    theta_h, _, theta_d, _ = brdf.dirs_to_half_diff(wi.astype(float), wo.astype(float))
    keep = (theta_h > 0.02) & (theta_d > 0.02)
    diff = got[..., :n] - expected
    periodic = np.array([a["periodic"] for a in reversed(info["axes"])])
    diff[..., periodic] -= np.round(diff[..., periodic])  # [0, 1) wraps
    assert np.abs(diff[keep]).max() < COORD_TOLERANCE
    assert (got[..., n:] == 0).all()


def test_frame_loop_is_the_render(scenes: ModuleType, tmp_path: Path) -> None:
    """render_frames (the loop the benchmarks time) draws what render returns, times each
    frame on its own, and keeps the depth of what the terrain covers."""
    args = scenes.SceneArgs(width=SIZE[0], height=SIZE[1], dem=bump_dem(tmp_path / "d.npy"),
                            grid=33, frames=2)  # fmt: skip
    frames = scenes.render_frames("terrain", image_container(), args)
    image, stats = scenes.render("terrain", image_container(), args)
    assert np.array_equal(frames.color, image)
    assert len(frames.seconds) == 2 and min(frames.seconds) > 0
    assert frames.level == stats["level"] and frames.texture_bytes == stats["texture_bytes"]
    assert frames.depth.shape == (SIZE[1], SIZE[0]) and frames.depth.dtype == np.float32
    covered = frames.depth > 0
    assert 0 < covered.mean() < 1  # the hill and the background
    assert set(scenes.BUILDERS) == set(scenes.SCENES)
    with pytest.raises(ValueError, match="unknown scene"):
        scenes.render_frames("teapot", image_container(), args)


def test_nodata_in_the_scenes(scenes: ModuleType) -> None:
    """Void samples (nodata: the sampler's mask) are left out: a volume's void half is
    transparent (the background shows through), and a DEM container's voids do not pull
    its own terrain down to the nodata value (they take the lowest valid elevation)."""
    grids = np.meshgrid(*[np.linspace(0, 1, s) for s in (12, 16, 20)], indexing="ij")
    data = (0.6 + 0.3 * grids[0]).astype(np.float32)
    data[6:] = np.nan  # array axis 0 (world x) >= 0.5: void
    c = encode(data[..., None], EncodeOptions(threshold=1e-3), kind="volume").container()
    assert c.manifest.nodata is not None
    camera = scenes.Camera(eye=(0.0, 0.0, 4.0), up=(0.0, 1.0, 0.0), ortho=1.2)
    args = scenes.SceneArgs(width=SIZE[0], height=SIZE[1], camera=camera, slices=8,
                            window=(0.3, 0.9), filter="nearest")  # fmt: skip
    image, _ = scenes.render("volume", c, args)
    box = scenes.volume_box(c.manifest)
    cols, rows = np.meshgrid(np.arange(SIZE[0]), np.arange(SIZE[1]))
    x = ((cols + 0.5) / SIZE[0] * 2 - 1) * 1.2 * SIZE[0] / SIZE[1]
    y = (1 - (rows + 0.5) / SIZE[1] * 2) * 1.2
    u = np.stack([x, y, np.zeros_like(x)], -1) @ np.linalg.inv(box).T + 0.5
    inside = np.all((u > 0.05) & (u < 0.95), axis=-1)
    background = np.asarray(scenes.BACKGROUND[:3]) * 255
    void, valid = inside & (u[..., 0] > 0.55), inside & (u[..., 0] < 0.45)
    assert void.sum() > 300 and valid.sum() > 300
    np.testing.assert_allclose(image[void][:, :3], np.broadcast_to(background, (void.sum(), 3)),
                               atol=1)  # fmt: skip
    assert np.abs(image[valid][:, :3] - background).max(axis=-1).min() > 10

    y2, x2 = np.mgrid[0:33, 0:33]
    dem = (1000 + 30 * x2 + 10 * y2).astype(np.int16)
    dem[10:20, 10:20] = -32768
    dem_c = encode(dem[..., None], EncodeOptions(threshold=0.5, nodata=-32768),
                   kind="image").container()  # fmt: skip
    elevation = scenes.container_dem(dem_c, 33)
    # the tree's error is below a metre here; a void would read -32768
    assert elevation.min() == pytest.approx(1000, abs=2)
    assert elevation.max() == pytest.approx(1000 + 30 * 32 + 10 * 32, abs=2)
    image, stats = scenes.render("terrain", dem_c, scenes.SceneArgs(width=SIZE[0],
                                 height=SIZE[1], grid=33))  # fmt: skip
    assert stats["elevation"] == "container" and stats["display"]["window"][0] >= 1000
