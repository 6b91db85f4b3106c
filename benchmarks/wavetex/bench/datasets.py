"""The benchmarks' data: every folder of ../shared/data, and synthetic data without it.

Datasets (:func:`datasets`): every folder of ../shared/data, as ``Item(name, kind, data,
meta)`` with ``data`` ``(*shape, C)`` in its file dtype:

- ``photo``: aerial/*.JPG, centre crops (``PHOTO_CROP``; quick: 256^2, the first photo);
- ``hdr``: hdr/*.exr as they are (quick: a 128^2 crop of the first);
- ``dem``: the 16 SRTM tiles mosaicked to 4801^2 (shared edges once, voids filled with the
  tile's lowest valid value), a centre crop of ``DEM_CROP`` (quick: 256^2);
- ``volume``: volume/* as they are (quick: 32^3 crops);
- ``brdf``: neural MERL materials ``BRDF_MATERIALS`` on the MERL grid and the analytic
  anisotropic Ward table (4D); quick: the analytic Ward table at 8^4 only.

Without the shared data only the synthetic items exist (:func:`synthetic`: smooth noise,
:func:`smooth_noise`). The scale datasets (:func:`scales`) are built only when the
container cache lacks them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.bench.baselines import resample_axis, resize, taps_linear, to_dtype
from wavetex.bench.probe import CHECKOUT

DEFAULT_DATA = CHECKOUT.parent / "shared" / "data"
KINDS = ("aerial", "hdr", "dem", "volume", "brdf")  # the folders of the shared data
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


def present(data: Path) -> bool:
    """Whether ``data`` holds any folder of the shared data."""
    return any((data / f).is_dir() for f in KINDS)


def smooth_noise(shape: tuple[int, ...], channels: int, seed: int = 0) -> NDArray[np.uint8]:
    """uint8 smooth noise: octaves of random grids (amplitude ~ size^-0.75) summed at 1/8 of
    ``shape``, then upsampled in slabs (so the float field is never full size); smoothstep
    interpolation throughout, so that the data is not the linear baseline's own output."""
    rng = np.random.default_rng(seed)
    coarse = tuple(max(2, s // 8) for s in shape)
    noise = np.zeros((*coarse, channels), np.float32)
    g = 2
    while g <= max(coarse):
        grid = rng.standard_normal((*(min(g, c) + 1 for c in coarse), channels))
        noise += resize(grid.astype(np.float32), coarse, "smoothstep") * np.float32(g**-0.75)
        g *= 2
    noise -= noise.min()
    noise *= np.float32(255 / max(float(noise.max()), 1e-6))
    out = np.empty((*shape, channels), np.uint8)
    rows = taps_linear(coarse[0], shape[0], smoothstep=True)
    step = max(1, (1 << 24) // (math.prod(shape[1:]) * channels))
    for r in range(0, shape[0], step):
        slab = resample_axis(noise, 0, (rows[0][r : r + step], rows[1][r : r + step]))
        out[r : r + step] = to_dtype(
            resize(slab, slab.shape[:1] + shape[1:], "smoothstep"), out.dtype
        )
    return out


def fit(a: NDArray, shape: tuple[int, ...]) -> NDArray:
    """Centre-crop ``a`` to ``shape`` where larger, mirror-tile (symmetric pad) where smaller."""
    crop = tuple(
        slice((n - min(n, s)) // 2, (n - min(n, s)) // 2 + min(n, s))
        for n, s in zip(a.shape, shape, strict=False)
    )
    a = a[crop]
    pad = [(0, s - n) for n, s in zip(a.shape, shape, strict=False)] + [(0, 0)]
    return np.ascontiguousarray(np.pad(a, pad, mode="symmetric") if any(p[1] for p in pad) else a)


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
            a, note = fit(a, (128, 128)), "centre 128x128 crop"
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
    a = fit(mosaic[..., None], crop)
    note = f"centre {crop[0]}x{crop[1]} of the {mosaic.shape[0]}x{mosaic.shape[1]} mosaic"
    meta = {"kind": "image", "name": "srtm-mosaic", "axes": ("y", "x")}
    return [Item("dem/N36-39 W116-119 mosaic", "dem", a, meta, note)]


def volumes(data: Path, quick: bool) -> list[Item]:
    out = []
    for path in sorted((data / "volume").glob("*")):
        a, m = _read(str(path))
        note = ""
        if quick:
            a, note = fit(a, (32, 32, 32)), "centre 32^3 crop"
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
    """An item of :func:`smooth_noise` (uint8, ``channels`` channels)."""
    name = "synthetic " + "x".join(map(str, shape)) + (" RGB" if channels == 3 else "")
    a = smooth_noise(shape, channels, seed)
    kind = "photo" if len(shape) == 2 else "volume"
    meta = {"kind": "image" if len(shape) == 2 else "volume", "name": name}
    return Item(name, kind, a, meta, "smooth noise")


def datasets(data: Path | None, quick: bool) -> list[Item]:
    """Every real dataset (module docstring), loaded now."""
    if data is None:
        return [synthetic((128,) * 2 if quick else (1024,) * 2, 3)] + brdfs(None, quick)
    items: list[Item] = []
    for loader in (photos, hdrs, dems, volumes):
        items += loader(data, quick)
    return items + brdfs(data, quick)


def mirror_photo(data: Path, shape: tuple[int, int]) -> Item:
    """The first aerial photo mirror-tiled (or centre-cropped) to ``shape``: real detail
    at every level over a scale-sized texture."""
    path = sorted((data / "aerial").glob("*.JPG"))[0]
    a, m = _read(str(path))
    name = f"aerial/{path.name} mirror-tiled to " + "x".join(map(str, shape))
    return Item(name, "photo", fit(a, shape), m, "the photo mirror-tiled")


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
