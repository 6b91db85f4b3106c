"""What the ``bench_*.py`` scripts share: the datasets, the machine, timing, a container
cache, the early-exit switch and a scene frame loop that keeps per-frame times and depth.

Not a script. The scripts load it (and ``encode.py``, whose error function, baselines and
synthetic data they reuse) with :func:`sibling`, as benchmarks/ is a folder of scripts.

Datasets (:func:`datasets`): every folder of ../shared/data, as ``Item(name, kind, data,
meta)`` with ``data`` ``(*shape, C)`` in its file dtype:

- ``photo``: aerial/*.JPG, centre crops (``PHOTO_CROP``; quick: 256^2, the first photo);
- ``hdr``: hdr/*.exr as they are (quick: a 128^2 crop of the first);
- ``dem``: the 16 SRTM tiles mosaicked to 4801^2 (shared edges once, voids filled with the
  tile's lowest valid value), a centre crop of ``DEM_CROP`` (quick: 256^2);
- ``volume``: volume/* as they are (quick: 32^3 crops);
- ``brdf``: neural MERL materials ``BRDF_MATERIALS`` on the MERL grid and the analytic
  anisotropic Ward table (4D); quick: the analytic Ward table at 8^4 only.

Without the shared data only the synthetic items exist (``synthetic(...)``).
"""

from __future__ import annotations

import contextlib
import functools
import importlib.metadata
import importlib.util
import json
import math
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT_DATA = ROOT.parent / "shared" / "data"
PHOTO_CROP = (2048, 2048)
DEM_CROP = (2401, 2401)
BRDF_MATERIALS = (
    "gold-metallic-paint",
    "alum-bronze",
    "chrome",
    "blue-fabric",
    "green-plastic",
    "pink-felt",
)
SCALE_2D = (16384, 16384)  # the synthetic scale datasets (quick: SCALE_QUICK_*)
SCALE_3D = (512, 512, 512)
SCALE_QUICK_2D = (512, 512)
SCALE_QUICK_3D = (64, 64, 64)
SCALE_THRESHOLD = 4.0  # the scale containers the render and stream sections reuse
SCALE_PHOTO_THRESHOLD = 16.0
STARTED = time.perf_counter()


def log(msg: str) -> None:
    print(f"[{time.perf_counter() - STARTED:7.1f} s] {msg}", file=sys.stderr, flush=True)


@functools.cache
def sibling(name: str) -> ModuleType:
    """The script ``benchmarks/<name>.py`` as a module (loaded once)."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}_module", HERE / f"{name}.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def enc() -> ModuleType:
    """``benchmarks/encode.py``: errors(), peak_of(), resize(), bc_encode() ..."""
    return sibling("encode")


# --- the machine --------------------------------------------------------------------------

PACKAGES = (
    "numpy",
    "numba",
    "zfpy",
    "etcpak",
    "texture2ddecoder",
    "glymur",
    "onnxruntime",
    "PyOpenGL",
    "pyrender-maintained",
    "matplotlib",
    "OpenImageIO",
)


def versions() -> dict[str, str]:
    out = {"wavetex": _version("wavetex")}
    for pkg in PACKAGES:
        out[pkg] = _version(pkg)
    with contextlib.suppress(Exception):
        import glymur

        out["openjpeg"] = str(glymur.version.openjpeg_version)
    return out


def _version(pkg: str) -> str:
    try:
        return importlib.metadata.version(pkg)
    except importlib.metadata.PackageNotFoundError:
        return "absent"


def commit() -> str:
    try:
        r = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=10,
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return (r.stdout.strip() or "unknown") + (" (modified tree)" if dirty.stdout else "")
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


def meta(quick: bool, data: Path | None, **extra: Any) -> dict[str, Any]:
    return {
        "mode": "quick" if quick else "full",
        "machine": enc().machine(),
        "versions": versions(),
        "commit": commit(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "data": str(data) if data else "absent: synthetic data only",
        "load_start": " ".join(f"{v:.2f}" for v in os.getloadavg()),
        **extra,
    }


def finish(out: Path, name: str, res: dict[str, Any]) -> None:
    """Write ``out/<name>.json`` with the wall time and the load at the end."""
    res["meta"]["wall_seconds"] = time.perf_counter() - STARTED
    res["meta"]["load_end"] = " ".join(f"{v:.2f}" for v in os.getloadavg())
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(res, indent=1, default=_json_default) + "\n")
    log(f"wrote {out / name}.json")


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON: {type(value)}")


def arguments(description: str) -> Any:
    """The scripts' common options: --quick, --data, --out, --work."""
    import argparse

    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="small crops, for CI")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    p.add_argument("--out", type=Path, required=True, help="where the JSON goes")
    p.add_argument("--work", type=Path, help="container cache shared by the scripts")
    args = p.parse_args()
    present = any((args.data / f).is_dir() for f in ("aerial", "hdr", "dem", "volume", "brdf"))
    args.data = args.data if present else None
    args.work = args.work or args.out / "work"
    args.work.mkdir(parents=True, exist_ok=True)
    return args


# --- timing -------------------------------------------------------------------------------


def median_seconds(fn: Callable[[], Any], repeats: int) -> tuple[Any, float, list[float]]:
    """(last result, median seconds, every run's seconds) of ``repeats`` runs of ``fn``."""
    times, result = [], None
    for _ in range(repeats):
        result = None
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return result, statistics.median(times), times


# --- data ---------------------------------------------------------------------------------


@dataclass
class Item:
    """A dataset: ``data`` ``(*shape, C)``; ``meta``: the reader's metadata for encode()."""

    name: str
    kind: str
    data: NDArray
    meta: dict[str, Any] = field(default_factory=dict)
    note: str = ""

    @property
    def texels(self) -> int:
        return math.prod(self.data.shape[:-1])

    @property
    def source_bits_per_texel(self) -> float:
        return 8 * self.data.shape[-1] * self.data.dtype.itemsize


def _read(source: str) -> tuple[NDArray, dict[str, Any]]:
    from wavetex.encoder.readers import read_dataset

    d = read_dataset(source)
    meta = {"kind": d.kind, "name": d.name, "axes": d.axes, "channel_names": d.channel_names}
    return d.data, {**meta, "extra": d.extra}


def photos(data: Path, quick: bool) -> list[Item]:
    fit = enc().fit
    out = []
    crop = (256, 256) if quick else PHOTO_CROP
    for path in sorted((data / "aerial").glob("*.JPG"))[: 1 if quick else None]:
        a, m = _read(str(path))
        note = f"centre {crop[0]}x{crop[1]} crop of {a.shape[0]}x{a.shape[1]}"
        out.append(Item(f"aerial/{path.name}", "photo", fit(a, crop), m, note))
    return out


def whole_photo(data: Path) -> Item:
    """The first aerial photo, whole (the render and stream series)."""
    path = sorted((data / "aerial").glob("*.JPG"))[0]
    a, m = _read(str(path))
    return Item(f"aerial/{path.name}", "photo", a, m, "whole photo")


def hdrs(data: Path, quick: bool) -> list[Item]:
    out = []
    for path in sorted((data / "hdr").glob("*.exr"))[: 1 if quick else None]:
        a, m = _read(str(path))
        note = ""
        if quick:
            a, note = enc().fit(a, (128, 128)), "centre 128x128 crop"
        out.append(Item(f"hdr/{path.name}", "hdr", np.ascontiguousarray(a), m, note))
    return out


def dem_mosaic(data: Path) -> NDArray[np.int16] | None:
    """The 4x4 SRTM tiles as one (4801, 4801) int16 array, row 0 = north (N39), column 0 =
    west (W119); neighbours share an edge, kept once; voids = the tile's lowest valid value."""
    tiles = {p.stem: p for p in (data / "dem").glob("*.hgt")}
    lats = sorted({int(n[1:3]) for n in tiles}, reverse=True)
    lons = sorted({int(n[4:7]) for n in tiles}, reverse=True)
    if not tiles or len(tiles) != len(lats) * len(lons):
        return None
    rows = []
    for lat in lats:
        row = []
        for lon in lons:
            t = np.fromfile(tiles[f"N{lat:02d}W{lon:03d}"], ">i2").reshape(1201, 1201)
            t = t.astype(np.int16)
            void = t == -32768
            if void.any():
                t[void] = t[~void].min()
            row.append(t[:-1, :-1])
        rows.append(np.concatenate(row, axis=1))
    body = np.concatenate(rows, axis=0)
    return np.pad(body, ((0, 1), (0, 1)), mode="edge")  # the last shared edge, approximately


def dems(data: Path, quick: bool) -> list[Item]:
    mosaic = dem_mosaic(data)
    if mosaic is None:
        return []
    crop = (256, 256) if quick else DEM_CROP
    a = enc().fit(mosaic[..., None], crop)
    note = f"centre {crop[0]}x{crop[1]} of the {mosaic.shape[0]}x{mosaic.shape[1]} mosaic"
    meta = {"kind": "image", "name": "srtm-mosaic", "axes": ("y", "x")}
    return [Item("dem/N36-39 W116-119 mosaic", "dem", a, meta, note)]


def volumes(data: Path, quick: bool) -> list[Item]:
    out = []
    for path in sorted((data / "volume").glob("*")):
        a, m = _read(str(path))
        note = ""
        if quick:
            a, note = enc().fit(a, (32, 32, 32)), "centre 32^3 crop"
        out.append(Item(f"volume/{path.name}", "volume", np.ascontiguousarray(a), m, note))
    return out


def brdfs(data: Path | None, quick: bool) -> list[Item]:
    if quick:
        a, m = _read("analytic:ward:8")
        return [Item("analytic:ward:8", "brdf", a, m, "analytic Ward table at 8^4")]
    out = []
    zips = sorted((data / "brdf").glob("*.zip")) if data else []
    for z in zips[:1]:
        for material in BRDF_MATERIALS:
            a, m = _read(f"{z}#{material}")
            out.append(Item(f"merl/{material}", "brdf", a, m, "neural MERL fit, MERL grid"))
    a, m = _read("analytic:ward")
    out.append(Item("analytic:ward", "brdf", a, m, "analytic anisotropic Ward, 32^4"))
    return out


def synthetic(shape: tuple[int, ...], channels: int, seed: int = 0) -> Item:
    """encode.py's uint8 smooth noise (octaves of random grids, smoothstep-interpolated)."""
    name = "synthetic " + "x".join(map(str, shape)) + (" RGB" if channels == 3 else "")
    a = enc().smooth_noise(shape, channels, seed)
    kind = "photo" if len(shape) == 2 else "volume"
    meta = {"kind": "image" if len(shape) == 2 else "volume", "name": name}
    return Item(name, kind, a, meta, "smooth noise (benchmarks/encode.py)")


def datasets(data: Path | None, quick: bool) -> list[Item]:
    """Every real dataset (module docstring), loaded now."""
    if data is None:
        return [synthetic((128,) * 2 if quick else (1024,) * 2, 3)] + brdfs(None, quick)
    items: list[Item] = []
    for loader in (photos, hdrs, dems, volumes):
        items += loader(data, quick)
    return items + brdfs(data, quick)


# --- containers ---------------------------------------------------------------------------


def encode_item(item: Item, **options: Any) -> tuple[Any, float]:
    """``encode(item.data, EncodeOptions(**options))`` with the item's metadata:
    (Encoded, seconds)."""
    from wavetex.encoder.encoding import EncodeOptions, encode

    t = time.perf_counter()
    encoded = encode(item.data, EncodeOptions(**options), **item.meta)
    return encoded, time.perf_counter() - t


def cached(work: Path, key: str, make: Callable[[], Any]) -> Any:
    """The container ``work/<key>.wct``, encoded by ``make()`` (an Encoded) when absent."""
    from wavetex.encoder.container import Container

    path = work / f"{key}.wct"
    if not path.exists():
        tmp = path.with_suffix(".tmp")
        make().write(str(tmp))
        os.replace(tmp, path)
    return Container.open(path)


def mirror_photo(data: Path, shape: tuple[int, int]) -> Item:
    """The first aerial photo mirror-tiled (or centre-cropped) to ``shape``: real detail
    at every level over a scale-sized texture."""
    path = sorted((data / "aerial").glob("*.JPG"))[0]
    a, m = _read(str(path))
    name = f"aerial/{path.name} mirror-tiled to " + "x".join(map(str, shape))
    return Item(name, "photo", enc().fit(a, shape), m, "the photo mirror-tiled")


@dataclass(frozen=True)
class Scale:
    """A 2D scale dataset: ``make()`` builds it (only when the cache lacks its container
    ``key``, encoded at ``threshold``, which the render and stream series reuse)."""

    name: str
    key: str
    threshold: float
    make: Callable[[], Item]


def scales(data: Path | None, quick: bool) -> list[Scale]:
    """The synthetic smooth noise, and the photo mirror-tiled (with the shared data)."""
    shape = SCALE_QUICK_2D if quick else SCALE_2D
    size = "x".join(map(str, shape))
    out = [Scale(f"synthetic {size} RGB", f"scale-noise-{size}", SCALE_THRESHOLD,
                 lambda: synthetic(shape, 3))]  # fmt: skip
    if data:
        path = sorted((data / "aerial").glob("*.JPG"))[0]
        out.append(Scale(f"aerial/{path.name} mirror-tiled to {size}", f"scale-photo-{size}",
                         SCALE_PHOTO_THRESHOLD, lambda: mirror_photo(data, shape)))  # fmt: skip
    return out


def scale_containers(work: Path, data: Path | None, quick: bool) -> list[tuple[str, Any]]:
    """(name, container) of each scale dataset: from the cache, or encoded now."""
    return [
        (s.name, cached(work, s.key, lambda s=s: encode_item(s.make(), threshold=s.threshold)[0]))
        for s in scales(data, quick)
    ]


# --- GL -----------------------------------------------------------------------------------


@contextlib.contextmanager
def early_exit(enabled: bool) -> Iterator[None]:
    """Compile the sampler with (``True``) or without the walk's early exit
    (``WT_NO_EARLY_EXIT``) in the quad renderer and the scenes created meanwhile."""
    import wavetex.client.quad as quad
    import wavetex.client.scenes as scenes
    import wavetex.shaders as shaders

    if enabled:
        yield
        return
    saved = quad.quad_sources, scenes.sampler_source
    quad.quad_sources = functools.partial(shaders.quad_sources, early_exit=False)
    scenes.sampler_source = functools.partial(shaders.sampler_source, early_exit=False)
    try:
        yield
    finally:
        quad.quad_sources, scenes.sampler_source = saved


def gl_renderer() -> str:
    from OpenGL import GL

    return f"{GL.glGetString(GL.GL_RENDERER).decode()} ({GL.glGetString(GL.GL_VERSION).decode()})"


@dataclass
class Frames:
    """What :func:`scene_frames` measured: the last color ``(H, W, 4)`` uint8 and linear
    depth ``(H, W)`` float32 (0: background; row 0 = top), per-frame seconds, the level
    and the texture bytes uploaded, the scene's facts, and its camera."""

    color: NDArray
    depth: NDArray
    first_seconds: float
    seconds: list[float]
    level: int
    texture_bytes: int
    fragments: int
    samples: int
    stats: dict[str, Any]
    camera: Any


def scene_frames(scene: str, container: Any, args: Any, frames: int) -> Frames:
    """:func:`wavetex.client.scenes.render`'s frame loop (same builders, renderer and
    uploads), timing each of ``frames`` frames after the first (which compiles and
    uploads) on its own, so that the benchmark can take medians, and keeping the depth
    buffer (the terrain's sample positions). Needs a current GL context."""
    from OpenGL import GL
    from pyrender.constants import RenderFlags

    from wavetex.client import scenes
    from wavetex.client.scene_renderer import WavetexRenderer
    from wavetex.client.textures import upload

    uploaded: list[Any] = []

    def textures_for(level: int) -> Any:
        uploaded.append(upload(container, max_level=level))
        return uploaded[-1]

    renderer = WavetexRenderer(args.width, args.height)
    try:
        built = scenes._BUILDERS[scene](container, textures_for, args)
        for mesh, shading in built.shaded:
            renderer.shade(mesh, shading)
        flags = RenderFlags.OFFSCREEN | RenderFlags.RGBA
        t = time.perf_counter()
        color, depth = renderer.render(built.scene, flags)
        first = time.perf_counter() - t
        fragments, samples = renderer.take_fragments()
        times = []
        for _ in range(frames):
            t = time.perf_counter()
            color, depth = renderer.render(built.scene, flags)
            times.append(time.perf_counter() - t)
        if frames:
            fragments, samples = (x // frames for x in renderer.take_fragments())
        if GL.glGetError() != GL.GL_NO_ERROR:
            raise RuntimeError(f"OpenGL error rendering {scene}")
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
        seconds=times,
        level=uploaded[0].max_level,
        texture_bytes=sum(t.nbytes for t in uploaded),
        fragments=int(fragments),
        samples=int(samples),
        stats=built.stats,
        camera=(camera.camera, pose),
    )


def terrain_uv(frames: Frames, dem_shape: tuple[int, int]) -> NDArray[np.float64]:
    """The texture coordinates ``(k, 2)`` (array order: image row, column) at the pixel
    centres the terrain covers, from the depth buffer: each pixel unprojected to the mesh,
    whose ``uv`` is affine in world x, y (:func:`wavetex.client.scenes.terrain_mesh`)."""
    camera, pose = frames.camera
    height, width = frames.depth.shape
    ys, xs = np.nonzero(frames.depth > 0)
    z = frames.depth[ys, xs].astype(np.float64)
    t = math.tan(camera.yfov / 2)
    aspect = camera.aspectRatio or width / height
    ndc_x = (xs + 0.5) / width * 2 - 1
    ndc_y = 1 - (ys + 0.5) / height * 2  # row 0 = top
    view = np.stack([ndc_x * t * aspect * z, ndc_y * t * z, -z, np.ones_like(z)], axis=0)
    world = (pose @ view)[:3].T
    rows, cols = dem_shape
    long = max(rows, cols)
    sx, sy = cols / long, rows / long
    u = (world[:, 0] / sx + 1) / 2
    v = (1 - world[:, 1] / sy) / 2
    return np.clip(np.stack([v, u], axis=1), 0.0, 1.0)


# --- what samples touch -------------------------------------------------------------------


def touched_bytes(
    container: Any, points: NDArray, level: int, filter: str = "linear"
) -> dict[str, int]:
    """Bytes of each blob that the reference walk reads for samples at ``points`` ``(m, n)``
    (normalized, array order) at ``level``: the base texels it starts from, every node it
    visits (each coefficient texture holding that node level: one texel), and the child
    words of the steps it takes; the walk stops at the zero group (the early exit), as
    ``wt_texel`` and :func:`wavetex.encoder.decoder.sample` do. ``linear``: the ``2**n``
    taps of each point."""
    from wavetex.encoder.decoder import TreeReader
    from wavetex.encoder.haar import child_offsets

    m = container.manifest
    r = TreeReader(container)
    size = np.array(m.level_shape(level), np.int64)
    t = np.asarray(points, np.float64) * (np.array(m.shape, np.float64) / (1 << (m.levels - level)))
    if filter == "linear":
        lo = np.floor(t - 0.5).astype(np.int64)
        texels = np.concatenate([np.clip(lo + c, 0, size - 1) for c in child_offsets(m.dims)])
    else:
        texels = np.clip(np.floor(t).astype(np.int64), 0, size - 1)
    texels = np.unique(texels, axis=0)
    base = m.blobs["base"]
    texel_bytes = base.components * np.dtype(base.dtype).itemsize
    out = {name: 0 for name in m.blobs}
    b = m.base_levels
    if level <= b:
        out["base"] = len(texels) * texel_bytes
        return out
    shift = level - b
    base_pos = texels >> shift
    out["base"] = len(np.unique(base_pos, axis=0)) * texel_bytes
    z = 1 << m.dims
    node = z + np.ravel_multi_index(tuple(base_pos.T), m.level_shape(b)).astype(np.int64)
    weights = (1 << (m.dims - 1 - np.arange(m.dims))).astype(np.int64)
    pointer = r.pointer
    visited: list[tuple[int, NDArray]] = []  # (node level - b, unique nodes)
    stepped: list[NDArray] = []
    for i in range(shift):
        visited.append((i, np.unique(node)))
        if i + 1 == shift:
            break
        q = ((texels >> (shift - 1 - i)) & 1) @ weights
        stepped.append(np.unique(node))
        child = pointer[node]
        keep = child != 0
        node, texels = child[keep] + q[keep], texels[keep]
        if node.size == 0:
            break
    for name, _, comps, levels in m.coeff_textures:
        spec = m.blobs[name]
        per = comps * np.dtype(spec.dtype).itemsize
        out[name] = per * sum(len(nodes) for i, nodes in visited if i < levels)
    words = np.unique(np.concatenate(stepped) >> 5) if stepped else np.zeros(0)
    out["children"] = 8 * len(words)
    return out
