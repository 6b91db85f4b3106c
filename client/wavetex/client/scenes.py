"""The paper's three applications, rendered headless with pyrender on EGL.

``render(scene, container, args)`` draws one of :data:`SCENES` with the container sampled
per fragment by the GLSL sampler (``wt_sample_lod``) through :class:`WavetexRenderer`;
the rest of each scene (a floor) is lit by pyrender's own shader. World space: z up, each
scene's object fits in about [-1, 1]^3; pyrender's cameras look down their -z axis.

- ``terrain``: a DEM (``args.dem``: SRTM ``.hgt``, ``.npy``/``.npz`` array, or an image;
  without one, the container itself when it is elevation data (:func:`is_elevation`:
  decoded at about ``args.grid`` samples a side), else matplotlib's
  ``jacksboro_fault_dem.npz``) as a grid mesh with exaggerated elevation, textured with a
  2D image container (uv over [0, 1], image row 0 = the DEM's row 0 = north = +y),
  Lambert-lit by a directional light. The colour (:func:`terrain_color`): photos as
  stored (sRGB), linear float images times the exposure, other data through the window
  (one channel: the hypsometric tint :data:`TINT`). The default camera sees the whole
  mesh (:func:`fit_distance`).
- ``volume``: a 3D container ray-marched per pixel (``shaders/scene_volume.glsl``, on one
  quad in front of the box: :func:`march_quad`), ``args.slices`` samples along the depth
  range (where as many view-aligned slices would cut each ray: :func:`view_depths`),
  front to back, premultiplied alpha, through the transfer function
  :func:`transfer_function`. ``args.skip`` (default on) skips uniform and empty space
  (the tree walk's stop level, ``wt_texel_stop``) and ends rays whose opacity saturates
  (:func:`volume_saturation`): the same picture as ``skip=False`` within one 8-bit step
  (tests/client/test_volume_skip.py says why). The window defaults
  to the encoder's ``stats["window"]`` (0.5-99.5 percentiles of the valid data).

Every scene writes linear radiance times ``args.exposure`` through the sRGB transfer
(``wt_display``); samples the sampler marks void (``wt_valid``) are left out (volume:
transparent; terrain: grey).
- ``brdf``: a sphere shaded per pixel from a BRDF container (``extra["brdf"]``: the 3D
  isotropic (theta_h, theta_d, phi_d) or 4D (theta_h, phi_h, theta_d, phi_d) grid) under a
  point and a directional light: ``f(wi, wo) cos(theta_i) radiance`` per light, with
  ``wi, wo`` in the frame (tangent along the parallels, bitangent, normal) and the table
  coordinates of :func:`wavetex.encoder.brdf.brdf_coords` ported to GLSL
  (:func:`brdf_coords_source`).

Renders are ``(H, W, 4)`` uint8 RGBA, row 0 = the top row.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import pyrender
import trimesh
from numpy.typing import NDArray
from OpenGL import EGL, GL
from pyrender.constants import MAX_N_LIGHTS, RenderFlags

from wavetex.client.context import HeadlessContext
from wavetex.client.paging import PagedTextures, refine, use_paging
from wavetex.client.scene_renderer import Shading, Uniform, WavetexRenderer, scene_glsl
from wavetex.client.textures import Textures, upload
from wavetex.encoder import brdf
from wavetex.encoder.container import Container, Manifest
from wavetex.encoder.decoder import decode
from wavetex.encoder.display import (
    Display,
    display_for,
    is_photo,
    manifest_nodata,
    valid_samples,
)
from wavetex.encoder.plan import DEFAULT_PAGE_NODES, PageLayout
from wavetex.encoder.readers import read_dataset
from wavetex.encoder.vocabulary import Filter
from wavetex.shaders import sampler_source

SCENES = ("terrain", "volume", "brdf")  # the keys of BUILDERS
BACKGROUND = (0.06, 0.07, 0.09, 1.0)
AMBIENT = (0.12, 0.12, 0.14)
# light direction = towards the light (world), color, intensity (pyrender units)
TERRAIN_LIGHT = ((-0.45, 0.55, 0.70), (1.0, 0.97, 0.92), 2.6)
BRDF_POINT_LIGHT = ((2.2, -2.0, 2.6), (1.0, 0.95, 0.9), 14.0)  # position, color, intensity
BRDF_DIRECTIONAL_LIGHT = ((-1.0, -0.7, 0.4), (0.75, 0.85, 1.0), 1.2)
VOLUME_OPACITY = 0.35  # alpha at v = 1 for slices REFERENCE_SPACING apart
VOLUME_LOW = (0.55, 0.12, 0.05)  # transfer function color at v = 0
VOLUME_HIGH = (1.0, 0.93, 0.80)  # ... and at v = 1
VOLUME_SKIP_ERROR = 2.0**-10  # early termination changes an 8-bit channel by < 1/4 step
# hypsometric tint of one-channel terrain data, sRGB colours at window fractions 0 .. 1
TINT = (
    (0.0, (0.20, 0.42, 0.25)),
    (0.25, (0.52, 0.66, 0.38)),
    (0.5, (0.86, 0.80, 0.55)),
    (0.75, (0.66, 0.50, 0.36)),
    (1.0, (0.96, 0.96, 0.96)),
)
VOID_COLOR = (0.35, 0.35, 0.35)  # terrain samples marked void (sRGB)
TERRAIN_FIT = 0.9  # the default terrain camera keeps the mesh within this NDC extent
REFERENCE_SPACING = 1.0 / 64
AXIS_COMPONENT = {"theta_h": "a.x", "phi_h": "a.y", "theta_d": "a.z", "phi_d": "a.w"}
DEFAULT_DEM = ("sample_data", "jacksboro_fault_dem.npz")


@dataclass(frozen=True)
class Camera:
    """A view in world units: ``eye`` looks at ``target``, ``up`` roughly up; perspective
    with a vertical field of ``yfov`` degrees, or orthographic of half-height ``ortho``."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    yfov: float = 35.0
    ortho: float | None = None

    @classmethod
    def parse(cls, text: str) -> Camera:
        """``"ex,ey,ez"`` or ``"ex,ey,ez,tx,ty,tz"``."""
        values = [float(v) for v in text.split(",")]
        if len(values) not in (3, 6):
            raise ValueError(f"camera {text!r}: give ex,ey,ez or ex,ey,ez,tx,ty,tz")
        return cls(eye=tuple(values[:3]), target=tuple(values[3:]) or (0.0, 0.0, 0.0))  # type: ignore[arg-type]

    def pose(self) -> NDArray[np.float64]:
        return look_at(self.eye, self.target, self.up)

    def pyrender_camera(self, aspect: float) -> pyrender.Camera:
        if self.ortho is not None:
            return pyrender.OrthographicCamera(self.ortho * aspect, self.ortho, 0.05, 50.0)
        return pyrender.PerspectiveCamera(np.radians(self.yfov), 0.05, 50.0, aspect)


@dataclass(frozen=True, kw_only=True)
class SceneArgs:
    """What :func:`render` reads from its ``args`` (any object with some of these
    attributes, e.g. an ``argparse.Namespace``; missing ones take these defaults)."""

    width: int = 640
    height: int = 480
    filter: Filter = "linear"
    level: int | None = None  # None: the finest the view can show (see view_level)
    camera: Camera | str | None = None  # None: the scene's default view
    dem: str | os.PathLike[str] | None = None  # terrain; None: matplotlib's jacksboro DEM
    grid: int = 257  # terrain: vertices along the DEM's longer side (odd: a centre vertex)
    relief: float = 0.35  # terrain: elevation range in world units (the width is 2)
    slices: int = 128  # volume: samples along the depth range (as many view-aligned slices)
    skip: bool = True  # volume: skip uniform space, end saturated rays (False: every sample)
    # volume, terrain data: the values mapped to 0, 1 (None: stats["window"])
    window: tuple[float, float] | None = None
    exposure: float | None = None  # linear radiance scale (None: 1; float images: the key)
    floor: bool | None = None  # a pyrender-lit floor (None: under the sphere, not the volume)
    frames: int = 1  # timed frames after the first (which compiles and uploads)
    # terrain: GPU texture bytes; a view whose level prefix exceeds it renders paged
    # (wavetex.client.paging), refined until it converges (None: never paged)
    budget: int | None = None
    page_nodes: int = DEFAULT_PAGE_NODES  # node rows per page of a paged render


# uploads the blobs' prefix down to a level, or (a budget the prefix exceeds) the pages
TexturesFor = Callable[[int], Textures | PagedTextures]


@dataclass
class Built:
    """A scene ready to draw: the pyrender ``scene``, the meshes the sampler shades,
    the bytes of their vertex data and the scene's facts for the statistics."""

    scene: pyrender.Scene
    shaded: list[tuple[pyrender.Mesh, Shading]]
    mesh_bytes: int
    stats: dict[str, Any] = field(default_factory=dict)


# builds a scene of a container with ``textures_for`` from :class:`SceneArgs`
Builder = Callable[[Container, TexturesFor, SceneArgs], Built]


def look_at(
    eye: Sequence[float] | NDArray, target: Sequence[float] | NDArray, up: Sequence[float]
) -> NDArray:
    """A camera/light pose (4, 4) float64: columns right, up, back (-z looks at target), eye."""
    eye_, target_ = np.asarray(eye, float), np.asarray(target, float)
    back = eye_ - target_
    back /= np.linalg.norm(back)
    right = np.cross(np.asarray(up, float), back)
    if np.linalg.norm(right) < 1e-9:  # looking along up
        right = np.cross((0.0, 1.0, 0.0), back)
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, np.cross(back, right), back], axis=1)
    pose[:3, 3] = eye_
    return pose


def _glsl_float(value: float) -> str:
    return f"{float(value):.9e}"


def _fragment(m: Manifest, filter: Filter, *parts: str, pages: PageLayout | None = None) -> str:
    """Sampler of ``m`` (``pages``: the paged one, with feedback), the scene defines and
    ``scene_common.glsl``, then ``parts``."""
    defines = (
        f"#define WT_MAX_LIGHTS {MAX_N_LIGHTS}\n#define WT_HORIZON {_glsl_float(brdf.HORIZON)}\n"
    )
    sampler = sampler_source(m, filter, pages=pages, feedback=pages is not None)
    return sampler + defines + scene_glsl("scene_common.glsl") + "".join(parts)


def _level(m: Manifest, level: int | None) -> int:
    return m.levels if level is None else int(level)


def view_level(
    m: Manifest,
    points: NDArray,
    coords: NDArray,
    pairs: NDArray,
    camera: Camera,
    size: tuple[int, int],
) -> int:
    """The finest level a view can show: ``h - ceil(log2 r)`` (clamped to 0..h), ``r`` the
    fewest finest-level texels per pixel along any visible edge ``pairs`` (E, 2) between
    world ``points`` (P, 3) whose normalized array coordinates are ``coords`` (P, n): where
    the data is most magnified on screen, the level must still give one texel per pixel.
    Occlusion is ignored (conservative: it can only ask for a finer level)."""
    width, height = size
    proj = camera.pyrender_camera(width / height).get_projection_matrix(width, height)
    clip = (proj @ np.linalg.inv(camera.pose()) @ np.c_[points, np.ones(len(points))].T).T
    front = clip[:, 3] > 1e-9
    ndc = clip[:, :3] / np.where(front, clip[:, 3], 1.0)[:, None]
    pixels = (ndc[:, :2] * 0.5 + 0.5) * (width, height)
    inside = front & np.all(np.abs(ndc) <= 1.0, axis=1)
    i, j = pairs[:, 0], pairs[:, 1]
    seen = inside[i] | inside[j]
    both = front[i] & front[j] & seen
    screen = np.linalg.norm(pixels[i] - pixels[j], axis=1)[both]
    texels = np.linalg.norm((coords[i] - coords[j]) * np.asarray(m.shape), axis=1)[both]
    if not screen.size:
        return m.levels
    r = float(np.min(texels / np.maximum(screen, 1e-9)))
    return int(
        np.clip(m.levels - max(0, math.ceil(math.log2(r))) if r > 1 else m.levels, 0, m.levels)
    )


def _mesh(material: pyrender.Material | None = None, **arrays: NDArray) -> pyrender.Mesh:
    return pyrender.Mesh([pyrender.Primitive(**arrays, material=material)])


def _floor(z: float) -> pyrender.Mesh:
    box = trimesh.creation.box(extents=(8.0, 8.0, 0.02))
    box.apply_translation((0.0, 0.0, z - 0.01))
    material = pyrender.MetallicRoughnessMaterial(
        baseColorFactor=(0.55, 0.55, 0.58, 1.0), metallicFactor=0.0, roughnessFactor=0.9
    )
    return pyrender.Mesh.from_trimesh(box, material=material, smooth=False)


def _light(scene: pyrender.Scene, towards: Sequence[float], color: Sequence[float], i: float):
    scene.add(pyrender.DirectionalLight(color=np.asarray(color), intensity=i),
              pose=look_at(towards, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)))  # fmt: skip


def _new_scene(camera: Camera, aspect: float) -> pyrender.Scene:
    scene = pyrender.Scene(bg_color=BACKGROUND, ambient_light=AMBIENT)
    scene.add(camera.pyrender_camera(aspect), pose=camera.pose())
    return scene


def _camera(value: Camera | str | None, default: Camera) -> Camera:
    if value is None:
        return default
    return Camera.parse(value) if isinstance(value, str) else value


# ---- terrain ----


def load_dem(path: str | os.PathLike[str] | None = None) -> NDArray[np.float64]:
    """Elevation ``(rows, cols)`` float64, row 0 = north (the top of an image), from an SRTM
    ``.hgt`` (voids become the lowest valid value), ``.npy``, ``.npz`` (key ``elevation`` or
    the first array) or an image (mean of its color channels). ``None``: matplotlib's
    ``jacksboro_fault_dem.npz``."""
    if path is None:
        import matplotlib

        path = Path(matplotlib.get_data_path()).joinpath(*DEFAULT_DEM)
    text = os.fspath(path)
    if text.endswith((".npz", ".npy")):
        try:
            loaded = np.load(text)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{text}: cannot read DEM ({exc})") from None
        if isinstance(loaded, np.ndarray):
            data = loaded
        else:
            with loaded:
                data = loaded["elevation" if "elevation" in loaded.files else loaded.files[0]]
    else:
        dataset = read_dataset(text)
        data = dataset.data[..., :3].astype(float).mean(axis=-1)
        void = dataset.extra.get("void_value")
        if void is not None:
            data[dataset.data[..., 0] == void] = np.nan
    data = np.asarray(data, float).squeeze()
    if data.ndim == 3:
        data = data[..., :3].mean(axis=-1)
    if data.ndim != 2 or min(data.shape) < 2:
        raise ValueError(f"{text}: a DEM must be a 2D array, got shape {data.shape}")
    return np.where(np.isfinite(data), data, np.nanmin(data))


def _resample(a: NDArray, rows: int, cols: int) -> NDArray:
    """Box-reduce by the integer factor that fits, then bilinear to ``(rows, cols)``, the
    corner samples on the corners."""
    k = min(a.shape[0] // rows, a.shape[1] // cols)
    if k > 1:
        h, w = a.shape[0] // k * k, a.shape[1] // k * k
        a = a[:h, :w].reshape(h // k, k, w // k, k).mean(axis=(1, 3))
    y, x = np.linspace(0, a.shape[0] - 1, rows), np.linspace(0, a.shape[1] - 1, cols)
    y0 = np.minimum(y.astype(int), a.shape[0] - 2)[:, None]
    x0 = np.minimum(x.astype(int), a.shape[1] - 2)[None, :]
    fy, fx = y[:, None] - y0, x[None, :] - x0
    top = a[y0, x0] * (1 - fx) + a[y0, x0 + 1] * fx
    bottom = a[y0 + 1, x0] * (1 - fx) + a[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def terrain_mesh(
    dem: NDArray, grid: int = 257, relief: float = 0.35
) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """The elevation mesh of ``dem`` (rows, cols), row 0 = north: ``(positions (V, 3),
    normals (V, 3), uv (V, 2) float32, faces (F, 3) uint32)``. Vertices are row-major over
    ``(ny, nx)`` (odd sizes, ``grid`` along the longer side); vertex ``(i, j)`` sits at
    ``x = (2 j/(nx-1) - 1) sx, y = (1 - 2 i/(ny-1)) sy`` (the longer side spans [-1, 1]),
    ``z`` = elevation scaled to ``[0, relief]``, ``uv = (j/(nx-1), i/(ny-1))`` (texture
    order: x = image column, y = image row)."""
    rows, cols = dem.shape
    long = max(rows, cols)
    ny, nx = (max(3, round(grid * s / long)) | 1 for s in (rows, cols))
    z = _resample(dem, ny, nx)
    span = float(np.ptp(z)) or 1.0
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    sx, sy = cols / long, rows / long
    positions = np.stack([(2 * u - 1) * sx, (1 - 2 * v) * sy, (z - z.min()) / span * relief], -1)
    i, j = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    a = (i * nx + j).ravel()
    faces = np.concatenate(
        [np.stack([a, a + nx, a + 1], -1), np.stack([a + nx, a + nx + 1, a + 1], -1)]
    )
    positions = positions.reshape(-1, 3)
    normals = trimesh.Trimesh(positions, faces, process=False).vertex_normals
    uv = np.stack([u, v], -1).reshape(-1, 2)
    return (positions.astype(np.float32), np.asarray(normals, np.float32),
            uv.astype(np.float32), faces.astype(np.uint32))  # fmt: skip


def is_elevation(m: Manifest) -> bool:
    """Elevation data: a 2D image container with one data channel that is not a photo
    (:func:`wavetex.encoder.display.is_photo`), e.g. an SRTM tile."""
    has_nodata, _ = manifest_nodata(m)
    one = m.channels - int(has_nodata) == 1
    return (
        m.kind == "image" and m.dims == 2 and one and not is_photo(m.kind, m.source_dtype, m.stats)
    )


def elevation_level(m: Manifest, grid: int) -> int:
    """The coarsest level with at least ``grid`` samples along the longer side (or the
    finest): where the terrain decodes a container's own elevation."""
    k = max(0, math.floor(math.log2(max(m.shape) / max(grid, 1))))
    return max(m.levels - k, 0)


def container_dem(container: Container, grid: int = 257) -> NDArray[np.float64]:
    """The elevation ``(rows, cols)`` float64 of an elevation container, decoded by the
    reference decoder at :func:`elevation_level`; void samples (NaN or the nodata value)
    become the lowest valid elevation, as in :func:`load_dem`."""
    m = container.manifest
    level = elevation_level(m, grid)
    container.require(m.levels)  # a URL: fetch all (the decoder checks every child word)
    data = decode(container, level)
    _, nodata = manifest_nodata(m)
    values = data[..., 0].astype(np.float64)
    valid = valid_samples(data[..., :1], nodata)
    if not valid.any():
        return np.zeros_like(values)
    return np.where(valid, values, values[valid].min())


def tint(t: NDArray) -> NDArray[np.float64]:
    """The hypsometric tint :data:`TINT` of window fractions ``t`` (...): sRGB ``(..., 3)``,
    piecewise linear, clamped (as ``wt_tint`` in GLSL)."""
    at = [stop for stop, _ in TINT]
    rgb = np.asarray([c for _, c in TINT])
    x = np.clip(np.asarray(t, float), 0.0, 1.0)
    return np.stack([np.interp(x, at, rgb[:, i]) for i in range(3)], axis=-1)


def _tint_source() -> str:
    """GLSL ``vec3 wt_tint(float t)``: :func:`tint` (``TINT`` as constant arrays)."""
    n = len(TINT)
    at = ", ".join(_glsl_float(stop) for stop, _ in TINT)
    rgb = ", ".join(f"vec3({', '.join(_glsl_float(c) for c in col)})" for _, col in TINT)
    return (
        f"const float wt_tint_at[{n}] = float[]({at});\n"
        f"const vec3 wt_tint_rgb[{n}] = vec3[]({rgb});\n"
        "vec3 wt_tint(float t) {\n"
        "    t = clamp(t, 0.0, 1.0);\n"
        f"    for (int i = 1; i < {n}; ++i) {{\n"
        "        if (t <= wt_tint_at[i]) return mix(wt_tint_rgb[i - 1], wt_tint_rgb[i],"
        " (t - wt_tint_at[i - 1]) / (wt_tint_at[i] - wt_tint_at[i - 1]));\n"
        "    }\n"
        f"    return wt_tint_rgb[{n - 1}];\n"
        "}\n"
    )


def _preview(container: Container, level: int = 7) -> NDArray[np.float32]:
    """The data at a coarse level (at most ``level``) in source units: what a default
    exposure is measured on."""
    m = container.manifest
    container.require(m.levels)  # a URL: fetch all (the decoder checks every child word)
    return decode(container, min(level, m.levels))


def terrain_color(container: Container, a: SceneArgs) -> tuple[int, dict[str, Uniform], Display]:
    """How the terrain colours its container (``WT_TERRAIN_COLOR``, its uniforms, and the
    :class:`~wavetex.encoder.display.Display` it follows): 0 photos, albedo = the sRGB
    decode of ``value / type max``; 1 linear float images, albedo = ``value * exposure``
    (default: the median luminance at 0.18); 2 other data, ``t = (value - lo) / (hi - lo)``
    through the window (default ``stats["window"]``), one channel through :func:`tint`,
    more as an sRGB colour. ``args.exposure`` scales the lit radiance of 0 and 2."""
    m = container.manifest
    preview = None
    if m.kind == "image" and np.issubdtype(np.dtype(m.source_dtype), np.floating):
        if a.window is None and a.exposure is None and not is_elevation(m):
            preview = _preview(container)
    d = display_for(m.kind, m.source_dtype, m.stats, window=a.window, exposure=a.exposure,
                    values=preview)  # fmt: skip
    if is_elevation(m) and d.mapping == "exposure":  # a float DEM: through its window
        d = display_for(m.kind, m.source_dtype, m.stats, window=_window(m))
    mode = {"photo": 0, "exposure": 1, "window": 2}[d.mapping]
    scale = d.exposure if mode == 1 else 1.0 / (d.hi - d.lo) if mode == 2 else 1.0 / d.hi
    uniforms: dict[str, Uniform] = {
        "wt_value_scale": scale,
        "wt_window": np.asarray((d.lo, d.hi), float),
        "wt_exposure": 1.0 if mode == 1 else float(a.exposure or 1.0),
    }
    return mode, uniforms, d


def _window(m: Manifest) -> tuple[float, float]:
    lo, hi = m.stats.get("window") or m.stats.get("range") or (0.0, 1.0)
    return float(lo), float(hi)


def fit_distance(
    points: NDArray, target: NDArray, direction: NDArray, camera: Camera, aspect: float,
    fit: float = TERRAIN_FIT,
) -> float:  # fmt: skip
    """The distance along unit ``direction`` from ``target`` at which a perspective
    ``camera`` (its ``yfov``, ``up``) looking at ``target`` sees every one of ``points``
    ``(P, 3)`` within ``fit`` of the frame's half-extent (bisection)."""
    tan_y = math.tan(math.radians(camera.yfov) / 2)

    def inside(distance: float) -> bool:
        pose = look_at(target + distance * direction, target, camera.up)
        local = (points - pose[:3, 3]) @ pose[:3, :3]
        depth = -local[:, 2]
        if depth.min() <= 0.05:
            return False
        x = np.abs(local[:, 0]) / (depth * tan_y * aspect)
        y = np.abs(local[:, 1]) / (depth * tan_y)
        return bool(max(x.max(), y.max()) <= fit)

    lo, hi = 0.1, 2.0
    while not inside(hi) and hi < 1e3:
        lo, hi = hi, 2 * hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if inside(mid) else (mid, hi)
    return hi


def _terrain(container: Container, textures_for: TexturesFor, a: SceneArgs) -> Built:
    m = container.manifest
    if m.dims != 2:
        raise ValueError(f"the terrain scene drapes a 2D image container, not {m.dims}D")
    own = a.dem is None and is_elevation(m)
    dem = container_dem(container, a.grid) if own else load_dem(a.dem)
    positions, normals, uv, faces = terrain_mesh(dem, a.grid, a.relief)
    centre = positions[len(positions) // 2]
    direction = np.array([0.22, -0.76, 0.62])
    direction /= np.linalg.norm(direction)
    distance = fit_distance(positions, centre, direction, Camera(eye=(0, 0, 1)),
                            a.width / a.height)  # fmt: skip
    default = Camera(eye=tuple(centre + distance * direction), target=tuple(centre))
    camera = _camera(a.camera, default)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    level = (
        a.level
        if a.level is not None
        else view_level(m, positions, uv[:, ::-1], edges, camera, (a.width, a.height))
    )
    textures = textures_for(level)
    scene = _new_scene(camera, a.width / a.height)
    _light(scene, *TERRAIN_LIGHT)
    mesh = _mesh(positions=positions, normals=normals, texcoord_0=uv, indices=faces)
    scene.add(mesh)
    mode, color_uniforms, display = terrain_color(container, a)
    uniforms: dict[str, Uniform] = {"wt_level": level, **color_uniforms}
    head = f"#define WT_TERRAIN_COLOR {mode}\n#define WT_DATA_CHANNELS {_data_channels(m)}\n"
    head += f"#define WT_VOID_COLOR vec3({', '.join(_glsl_float(c) for c in VOID_COLOR)})\n"
    pages = textures.layout if isinstance(textures, PagedTextures) else None
    fragment = _fragment(
        m, a.filter, head, _tint_source(), scene_glsl("scene_terrain.glsl"), pages=pages
    )
    shading = Shading(fragment, textures, uniforms)
    size = sum(x.nbytes for x in (positions, normals, uv, faces))
    ny = int(np.count_nonzero(uv[:, 0] == 0))
    stats = {
        "grid": [ny, len(uv) // ny],
        "elevation": "container" if own else "dem",
        "display": display.record(),
    }
    return Built(scene, [(mesh, shading)], size, stats)


def _data_channels(m: Manifest) -> int:
    has_nodata, _ = manifest_nodata(m)
    return m.channels - int(has_nodata)


# ---- volume ----


def volume_box(m: Manifest) -> NDArray[np.float64]:
    """(3, 3) float64, column i = the world vector spanning array axis i of the volume:
    ``world = box @ (u - 0.5)`` for normalized array coordinates ``u``. Axis directions and
    voxel sizes come from ``extra["affine"]`` (or ``extra["spacing"]``), scaled so that the
    longest edge is 2."""
    extra = m.extra
    if "affine" in extra:
        axes = np.asarray(extra["affine"], float)[:3, :3]
    else:
        axes = np.diag(np.asarray(extra.get("spacing", (1.0, 1.0, 1.0)), float))
    box = axes * np.asarray(m.shape, float)[None, :]
    return box * (2.0 / np.linalg.norm(box, axis=0).max())


def world_to_texture(box: NDArray) -> NDArray[np.float64]:
    """(4, 4): world position -> texture-order volume coordinates (x = array axis 2)."""
    out = np.eye(4)
    out[:3, :3] = np.linalg.inv(box)[::-1]
    out[:3, 3] = 0.5
    return out


def transfer_function(
    values: NDArray, window: tuple[float, float], spacing_ratio: float,
    opacity: float = VOLUME_OPACITY, exposure: float = 1.0,
) -> NDArray[np.float64]:  # fmt: skip
    """The volume transfer function (as ``scene_volume.glsl``): premultiplied RGBA
    ``(..., 4)`` of data ``values`` (...): ``v = clamp((value - lo) / (hi - lo), 0, 1)``,
    ``alpha = 1 - (1 - opacity v^2) ** spacing_ratio``, color ``exposure * mix(VOLUME_LOW,
    VOLUME_HIGH, v)``; ``spacing_ratio`` = slice spacing / :data:`REFERENCE_SPACING`."""
    lo, hi = window
    v = np.clip((np.asarray(values, float) - lo) / (hi - lo), 0.0, 1.0)[..., None]
    alpha = 1.0 - (1.0 - opacity * v * v) ** spacing_ratio
    color = (np.asarray(VOLUME_LOW) * (1 - v) + np.asarray(VOLUME_HIGH) * v) * exposure
    return np.concatenate([color * alpha, alpha], axis=-1)


def volume_window(container: Container) -> tuple[float, float]:
    """The transfer function's default window: the encoder's ``stats["window"]`` (the 0.5
    and 99.5 percentiles of the valid data), else :func:`auto_window`."""
    window = container.manifest.stats.get("window")
    if window is not None and float(window[1]) > float(window[0]):
        return float(window[0]), float(window[1])
    return auto_window(container)


def auto_window(container: Container) -> tuple[float, float]:
    """A transfer function window for containers written without ``stats["window"]``, from
    the finest base level (a small box-filtered copy): ``(0.25 hi, hi)``, ``hi`` its 99.5th
    percentile."""
    m = container.manifest
    values = container.base_level(m.base_levels)[..., 0]
    hi = float(np.percentile(values, 99.5)) or 1.0
    return 0.25 * hi, hi


def view_depths(
    box: NDArray, pose: NDArray, count: int, znear: float = 0.05
) -> tuple[float, float, float]:
    """The depth range (along the view direction of camera ``pose``, from its eye) that the
    box (centred at the origin) spans, cut ``count`` ways: ``(near, far, spacing)`` in
    world units, ``spacing = (far - near) / count``; ``near`` stays in front of the
    camera's ``znear``. The march samples each ray at depths ``far - (k + 0.5) spacing``,
    ``k = 0 .. count - 1``: where ``count`` view-aligned slices would cut it."""
    forward, eye = -pose[:3, 2], pose[:3, 3]
    corners = np.stack(np.meshgrid(*[(-0.5, 0.5)] * 3, indexing="ij"), -1).reshape(-1, 3) @ box.T
    depth = (corners - eye) @ forward
    near, far = max(float(depth.min()), 1.01 * znear), float(depth.max())
    return near, far, (far - near) / count


def march_quad(box: NDArray, pose: NDArray, near: float) -> tuple[NDArray, NDArray]:
    """One quad perpendicular to the view direction of camera ``pose`` at depth ``near``,
    covering every ray (perspective or parallel) that meets the box (centred at the
    origin): ``(positions (4, 3) float32, faces (2, 3) uint32)``. Its centre is on the
    view line through the box centre; its half side is the box's bounding radius plus the
    eye's distance from that line (a ray from the eye to a box point crosses the plane
    between the two)."""
    right, up, forward, eye = pose[:3, 0], pose[:3, 1], -pose[:3, 2], pose[:3, 3]
    corners = np.stack(np.meshgrid(*[(-0.5, 0.5)] * 3, indexing="ij"), -1).reshape(-1, 3) @ box.T
    radius = float(np.linalg.norm(corners, axis=1).max())
    along = float(eye @ forward)
    half = radius + float(np.linalg.norm(eye - along * forward))
    centre = (near + along) * forward
    offsets = np.array([(-1, -1), (1, -1), (1, 1), (-1, 1)], float) * half
    positions = centre + offsets[:, :1] * right + offsets[:, 1:] * up
    faces = np.array([(0, 1, 2), (0, 2, 3)], np.uint32)
    return positions.astype(np.float32), faces


def volume_saturation(exposure: float) -> float:
    """The opacity at which a ray ends (early termination): what the rest of the ray would
    add changes an output channel by at most ``(1 - A) max(color, background)`` (premultiplied
    colours composite to at most ``A_rest`` times the brightest colour; the background is
    covered by at most ``A_rest``), so ``1 - A`` = :data:`VOLUME_SKIP_ERROR` over the
    larger of the two keeps the change below a quarter of a step of 255."""
    brightest = max(max(VOLUME_HIGH), max(VOLUME_LOW)) * exposure
    return 1.0 - VOLUME_SKIP_ERROR / max(brightest, max(BACKGROUND[:3]), 1e-30)


def volume_fragment(m: Manifest, filter: Filter, skip: bool = True, steps: bool = False) -> str:
    """The volume scene's fragment shader for ``m``: ``skip=False`` defines ``WT_NO_SKIP``
    (the unskipped march: every sample walks the tree, no early termination);
    ``steps=True`` defines ``WT_VOLUME_STEPS`` (red = samples walked / 255, for tests)."""
    head = ("" if skip else "#define WT_NO_SKIP\n") + ("#define WT_VOLUME_STEPS\n" if steps else "")
    return _fragment(m, filter, head, scene_glsl("scene_volume.glsl"))


def _volume_probe(box: NDArray, n: int = 9) -> tuple[NDArray, NDArray, NDArray]:
    """Points of an ``n``^3 lattice through the volume (world, and normalized array
    coordinates) and its edges along each axis: where :func:`view_level` measures."""
    u = np.stack(np.meshgrid(*[np.linspace(0, 1, n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    index = np.arange(n**3).reshape(n, n, n)
    pairs = np.concatenate(
        [
            np.stack(
                [np.take(index, range(n - 1), axis), np.take(index, range(1, n), axis)], -1
            ).reshape(-1, 2)
            for axis in range(3)
        ]
    )
    return (u - 0.5) @ box.T, u, pairs


def _volume(container: Container, textures_for: TexturesFor, a: SceneArgs) -> Built:
    m = container.manifest
    if m.dims != 3:
        raise ValueError(f"the volume scene renders a 3D container, not {m.dims}D")
    box = volume_box(m)
    camera = _camera(a.camera, Camera(eye=(-1.7, 2.5, 1.3)))
    level = (
        a.level
        if a.level is not None
        else view_level(m, *_volume_probe(box), camera, (a.width, a.height))
    )
    textures = textures_for(level)
    scene = _new_scene(camera, a.width / a.height)
    _light(scene, *TERRAIN_LIGHT)
    pose = camera.pose()
    near, far, spacing = view_depths(box, pose, a.slices)
    positions, faces = march_quad(box, pose, near)
    # pyrender draws meshes with alpha < 1 after the solid ones
    material = pyrender.MetallicRoughnessMaterial(alphaMode="BLEND", baseColorFactor=(1, 1, 1, 0.5))
    mesh = _mesh(material, positions=positions, indices=faces)
    scene.add(mesh)
    if a.floor:  # off by default: a floor under a scan looks odd
        corners = np.abs(box).sum(axis=1) / 2
        scene.add(_floor(-float(corners[2]) - 0.02))
    window = a.window or volume_window(container)
    uniforms: dict[str, Uniform] = {
        "wt_level": level,
        "wt_world_to_tex": world_to_texture(box),
        "wt_window": np.asarray(window, float),
        "wt_opacity": VOLUME_OPACITY,
        "wt_spacing_ratio": spacing / REFERENCE_SPACING,
        "wt_low_color": np.asarray(VOLUME_LOW),
        "wt_high_color": np.asarray(VOLUME_HIGH),
        "wt_exposure": float(a.exposure or 1.0),
        "wt_eye": pose[:3, 3],
        "wt_forward": -pose[:3, 2],
        "wt_ortho": int(camera.ortho is not None),
        "wt_far": far,
        "wt_spacing": spacing,
        "wt_steps": int(a.slices),
        "wt_saturation": volume_saturation(float(a.exposure or 1.0)),
    }
    fragment = volume_fragment(m, a.filter, skip=a.skip)
    shading = Shading(fragment, textures, uniforms, blend="premultiplied")
    stats = {
        "slices": a.slices,
        "slice_spacing": spacing,
        "skip": a.skip,
        "window": [float(w) for w in window],
        "display": {"mapping": "transfer", "window": [float(w) for w in window],
                    "exposure": float(a.exposure or 1.0), "srgb": False},
    }  # fmt: skip
    return Built(scene, [(mesh, shading)], positions.nbytes + faces.nbytes, stats)


# ---- brdf ----


def brdf_coords_source(kind_info: dict[str, Any]) -> str:
    """GLSL (no ``#version``) defining ``vec4 wt_brdf_coords(vec3 wi, vec3 wo)``: the table
    coordinates of :func:`wavetex.encoder.brdf.brdf_coords` for ``kind_info`` (a table's
    ``extra["brdf"]``) in TEXTURE order (x = the last table axis), unused components 0, and
    ``WT_BRDF_SWIZZLE`` (``xyz`` or ``xyzw``) selecting the table's components."""
    axes = kind_info["axes"]
    terms = [
        f"wt_brdf_axis({AXIS_COMPONENT[ax['name']]}, {_glsl_float(ax['size'])}, "
        f"{_glsl_float(ax['max'])}, {str(ax['spacing'] == 'square').lower()}, "
        f"{str(bool(ax['periodic'])).lower()})"
        for ax in reversed(axes)
    ]
    terms += ["0.0"] * (4 - len(terms))
    head = f"#define WT_BRDF_COORDS(a) vec4({', '.join(terms)})\n"
    head += f"#define WT_BRDF_SWIZZLE {'xyzw'[: len(axes)]}\n"
    return head + scene_glsl("scene_brdf_coords.glsl")


def _brdf(container: Container, textures_for: TexturesFor, a: SceneArgs) -> Built:
    m = container.manifest
    info = m.extra.get("brdf")
    if info is None or len(info["axes"]) != m.dims or m.dims not in (3, 4):
        raise ValueError("the brdf scene needs a BRDF table container (extra['brdf'], 3D or 4D)")
    camera = _camera(a.camera, Camera(eye=(0.0, -4.0, 1.3), target=(0.0, 0.0, -0.1)))
    scene = _new_scene(camera, a.width / a.height)
    position, color, intensity = BRDF_POINT_LIGHT
    light = pyrender.PointLight(color=np.asarray(color), intensity=intensity)
    scene.add(light, pose=look_at(position, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)))
    _light(scene, *BRDF_DIRECTIONAL_LIGHT)
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    positions = np.asarray(sphere.vertices, np.float32)
    normals = positions / np.linalg.norm(positions, axis=1, keepdims=True)
    faces = np.asarray(sphere.faces, np.uint32)
    mesh = _mesh(positions=positions, normals=normals, indices=faces)
    scene.add(mesh)
    if a.floor is None or a.floor:
        scene.add(_floor(-1.0))
    level = _level(m, a.level)  # table coordinates follow directions, not the screen
    textures = textures_for(level)
    uniforms: dict[str, Uniform] = {
        "wt_level": level,
        "wt_pole": np.array([0.0, 0.0, 1.0]),
        "wt_exposure": float(a.exposure or 1.0),
    }
    parts = (brdf_coords_source(info), scene_glsl("scene_brdf.glsl"))
    shading = Shading(_fragment(m, a.filter, *parts), textures, uniforms, samples_per_fragment=2)
    stats = {
        "parameterization": info["parameterization"],
        "display": {"mapping": "exposure", "exposure": float(a.exposure or 1.0), "srgb": True},
    }
    return Built(scene, [(mesh, shading)], positions.nbytes * 2 + faces.nbytes, stats)


BUILDERS: dict[str, Builder] = {"terrain": _terrain, "volume": _volume, "brdf": _brdf}


@contextlib.contextmanager
def _context() -> Iterator[None]:
    """The current GL context, or a new headless one for the call."""
    if EGL.eglGetCurrentContext():
        yield
        return
    with HeadlessContext():
        yield


def _scene_args(args: Any) -> SceneArgs:
    if isinstance(args, SceneArgs):
        return args
    given = {f.name: getattr(args, f.name) for f in fields(SceneArgs) if hasattr(args, f.name)}
    return SceneArgs(**{k: v for k, v in given.items() if v is not None or k == "level"})


@dataclass
class Frames:
    """What :func:`render_frames` drew and measured: the last ``color`` ``(H, W, 4)`` uint8
    and linear ``depth`` ``(H, W)`` float32 (0: background; row 0 = top), the first
    frame's seconds (it compiles and uploads) and each later frame's, the level and the
    texture bytes uploaded, ``fragments`` and ``samples`` per frame (see :func:`render`),
    the :class:`Built` scene's facts and mesh bytes, and its camera ``(camera, pose)``."""

    color: NDArray[np.uint8]
    depth: NDArray[np.float32]
    first_seconds: float
    seconds: list[float]
    level: int
    texture_bytes: int
    fragments: int
    samples: int
    mesh_bytes: int
    stats: dict[str, Any]
    camera: tuple[pyrender.Camera, NDArray[np.float64]]


def render_frames(scene: str, container: Container, args: Any = None) -> Frames:
    """The frame loop of :func:`render` in the current GL context: build ``scene`` (one of
    :data:`SCENES`), draw it once (compiling and uploading), then ``args.frames`` more,
    each timed on its own (so that a benchmark can take medians), keeping the depth
    buffer (for the terrain: the sample positions). ``args``: see :class:`SceneArgs`."""
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r} (one of {', '.join(SCENES)})")
    a = _scene_args(args if args is not None else SceneArgs())
    uploaded: list[Textures | PagedTextures] = []
    levels: list[int] = []  # the level each was made for
    m = container.manifest

    def textures_for(level: int) -> Textures | PagedTextures:
        if not 0 <= level <= m.levels:
            raise ValueError(f"level {level} outside 0..{m.levels}")
        if scene == "terrain" and a.budget is not None and use_paging(m, level, a.budget):
            uploaded.append(PagedTextures(container, a.budget, a.page_nodes))
        else:
            uploaded.append(upload(container, max_level=level))
        levels.append(level)
        return uploaded[-1]

    renderer = WavetexRenderer(a.width, a.height)
    try:
        built = BUILDERS[scene](container, textures_for, a)
        for mesh, shading in built.shaded:
            renderer.shade(mesh, shading)
        flags = RenderFlags.OFFSCREEN | RenderFlags.RGBA
        start = time.perf_counter()
        paged = uploaded[0] if isinstance(uploaded[0], PagedTextures) else None
        if paged is None:
            color, depth = renderer.render(built.scene, flags)
        else:  # refined until every page the frame reads is resident: the unpaged frame
            drawn: list[Any] = []
            refined = refine(paged, lambda: drawn.append(renderer.render(built.scene, flags)))
            color, depth = drawn[-1]
            built.stats["paging"] = {
                k: getattr(refined, k)
                for k in ("rounds", "converged", "fetched_bytes", "requests",
                          "resident_bytes", "touched_bytes", "first_ms")
            }  # fmt: skip
        first = time.perf_counter() - start
        fragments, samples = renderer.take_fragments()
        frames = max(int(a.frames), 0)
        seconds = []
        for _ in range(frames):
            start = time.perf_counter()
            color, depth = renderer.render(built.scene, flags)
            seconds.append(time.perf_counter() - start)
        if frames:
            fragments, samples = (x // frames for x in renderer.take_fragments())
        error = GL.glGetError()
        if error != GL.GL_NO_ERROR:
            raise RuntimeError(f"OpenGL error {error:#x} rendering {scene}")
        camera = built.scene.main_camera_node
        pose = built.scene.get_pose(camera)
    finally:
        renderer.delete()
        for textures in uploaded:
            textures.delete()
    return Frames(
        color=np.ascontiguousarray(color),
        depth=np.asarray(depth, np.float32),
        first_seconds=first,
        seconds=seconds,
        level=levels[0],
        texture_bytes=sum(t.nbytes for t in uploaded),
        fragments=int(fragments),
        samples=int(samples),
        mesh_bytes=built.mesh_bytes,
        stats=built.stats,
        camera=(camera.camera, pose),
    )


def render(
    scene: str, container: Container, args: Any = None
) -> tuple[NDArray[np.uint8], dict[str, Any]]:
    """Render ``scene`` (one of :data:`SCENES`) of ``container`` as ``(height, width, 4)``
    uint8 RGBA (row 0 = top) with statistics: ``first_frame_ms`` (compiles shaders),
    ``ms_per_frame`` (mean of ``args.frames`` more, readback included), ``fragments``
    (that ran the sampler, per frame, from GL_SAMPLES_PASSED), ``samples_per_frame`` and
    ``samples_per_second`` (``wt_sample`` calls; linear filtering walks ``2**n`` texels
    each), ``bytes_uploaded`` (texture + mesh), ``texture_bytes``, plus per-scene facts.
    ``args``: see :class:`SceneArgs`. Uses the current GL context, else a headless one."""
    a = _scene_args(args if args is not None else SceneArgs())
    with _context():
        f = render_frames(scene, container, a)
    seconds = sum(f.seconds) / len(f.seconds) if f.seconds else f.first_seconds
    stats = {
        "scene": scene,
        "width": a.width,
        "height": a.height,
        "filter": a.filter,
        "level": f.level,
        "container_bytes": sum(spec.nbytes for spec in container.manifest.blobs.values()),
        "first_frame_ms": 1e3 * f.first_seconds,
        "ms_per_frame": 1e3 * seconds,
        "fragments": f.fragments,
        "samples_per_frame": f.samples,
        "samples_per_second": f.samples / seconds if seconds > 0 else 0.0,
        "bytes_uploaded": f.texture_bytes + f.mesh_bytes,
        "texture_bytes": f.texture_bytes,
        **f.stats,
    }
    return f.color, stats
