"""Image tiles of 2D datasets for the viewers people already have (Leaflet, MapLibre,
OpenSeadragon): ``/v1/datasets/{id}/tiles/{z}/{x}/{y}.png`` (or ``.webp``) and a TileJSON
document, decoded here by the reference decoder (:mod:`wavetex.encoder.decoder`).

Zoom ``z`` is the wavetex level: at ``z`` the dataset is ``ceil(shape / 2**(h - z))``
texels (as OpenSeadragon numbers its levels, so z 0 is one texel and z h the finest), cut
into tiles of :data:`TILE` texels from the top left; tile ``(x, y)`` holds the texels of
columns ``[x T, (x + 1) T)`` and rows ``[y T, (y + 1) T)`` of that level, exactly the
values ``decode(level=z)`` gives there, through the display mapping of
:mod:`wavetex.encoder.display` (the CLI's: photos as stored, float images by exposure,
other data by a window; ``?window=LO,HI`` and ``?exposure=E`` as in ``wavetex decode``).
Texels past the dataset's edge are transparent (a Leaflet tile is always T x T).
``maxzoom`` is the finest level whose tree fits :data:`READER_BUDGET` bytes of this
server's memory (the walk dequantizes node levels ``b .. z - 1``): every level on a
dataset of ordinary size, and viewers overzoom the last one on a huge one.

Answers are immutable: a strong ETag names the dataset's bytes, the tile and the display,
``Cache-Control: public, max-age=31536000, immutable``, and ``If-None-Match`` gets 304.
"""

from __future__ import annotations

import hashlib
import io
import math
import threading
from collections import OrderedDict
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.container import Container, Manifest
from wavetex.encoder.decoder import TreeReader, format_bytes, sample, tree_memory, tree_prefix
from wavetex.encoder.display import (
    Display,
    display_for,
    manifest_nodata,
    parse_exposure,
    parse_window,
    to_pixels,
    valid_samples,
)
from wavetex.encoder.errors import InputError
from wavetex.server.errors import NotFound, ParameterError

TILE = 256  # texels per axis of a tile
READER_BUDGET = 1 << 30  # bytes of dequantized tree all datasets' tile readers hold at most
FORMATS = {"png": "image/png", "webp": "image/webp"}
IMMUTABLE = "public, max-age=31536000, immutable"
EXPOSURE_TEXELS = 1 << 16  # the default exposure of float images: from a level this small


def tile_counts(m: Manifest, z: int) -> tuple[int, int]:
    """Tiles ``(across, down)`` of level ``z``."""
    rows, cols = m.level_shape(z)
    return -(-cols // TILE), -(-rows // TILE)


def max_zoom(m: Manifest, budget: int = READER_BUDGET) -> int:
    """The finest level whose tiles this server decodes (module docstring)."""
    z = m.levels
    while z > m.base_levels and tree_memory(m, z) > budget:
        z -= 1
    return z


def check_tile(m: Manifest, z: int, x: int, y: int, budget: int = READER_BUDGET) -> None:
    """A :class:`NotFound` (404) for a tile that does not exist: not a 2D dataset, a level
    outside ``0..maxzoom``, or a tile outside the level's grid."""
    if m.dims != 2:
        raise NotFound(f"tiles are for 2D datasets; this is a {m.dims}D {m.kind}")
    top = max_zoom(m, budget)
    if not 0 <= z <= top:
        why = "" if top == m.levels else f" (finer levels need {format_bytes(tree_memory(m, z))})"
        raise NotFound(f"no tiles at z {z}: this dataset has tiles at z 0..{top}{why}")
    across, down = tile_counts(m, z)
    if not (0 <= x < across and 0 <= y < down):
        raise NotFound(f"no tile {z}/{x}/{y}: level {z} has {across} x {down} tiles")


def display_options(
    window: str | None, exposure: float | None
) -> tuple[tuple[float, float] | None, float | None]:
    """``?window=LO,HI`` and ``?exposure=E`` parsed as the CLI parses them (422 if bad)."""
    try:
        return parse_window(window), parse_exposure(exposure)
    except InputError as exc:
        raise ParameterError(str(exc)) from None


class TileReaders:
    """Per dataset, the :class:`TreeReader` of the finest level asked for so far (a reader
    of level z serves every coarser one), least recently used dropped past ``budget``
    bytes in all; and the default display of each dataset (thread-safe)."""

    def __init__(self, budget: int = READER_BUDGET) -> None:
        self.budget = budget
        self._readers: OrderedDict[str, TreeReader] = OrderedDict()
        self._displays: dict[tuple[str, Any, Any], Display] = {}
        self._lock = threading.Lock()
        self._building: dict[str, threading.Lock] = {}

    def reader(self, key: str, container: Container, z: int) -> TreeReader:
        with self._lock:
            building = self._building.setdefault(key, threading.Lock())
        with building:  # one build per dataset at a time; others wait and share it
            with self._lock:
                r = self._readers.get(key)
                if r is not None and r.node_levels >= tree_prefix(r.m, z)[0]:
                    self._readers.move_to_end(key)
                    return r
            r = TreeReader(container, z)
            r.coeffs, r.pointer  # noqa: B018  (built here, outside the cache's lock)
            with self._lock:
                self._readers[key] = r
                while len(self._readers) > 1 and self._held() > self.budget:
                    self._readers.popitem(last=False)
            return r

    def _held(self) -> int:
        return sum(r.memory() for r in self._readers.values())

    def display(
        self,
        key: str,
        container: Container,
        window: tuple[float, float] | None,
        exposure: float | None,
    ) -> Display:
        """The display of every tile of a dataset: the CLI's for its kind; a float image's
        default exposure from the first level of at most :data:`EXPOSURE_TEXELS` texels,
        so that it is one for all tiles."""
        m = container.manifest
        with self._lock:
            known = self._displays.get((key, window, exposure))
        if known is not None:
            return known
        values = valid = None
        if exposure is None and window is None and np.dtype(m.source_dtype).kind == "f":
            level = 0
            while level < m.levels and math.prod(m.level_shape(level + 1)) <= EXPOSURE_TEXELS:
                level += 1
            values = level_values(self.reader(key, container, level), level)
            valid = valid_samples(values, manifest_nodata(m)[1])
        display = display_for(
            m.kind, m.source_dtype, m.stats, window=window, exposure=exposure,
            values=values, valid=valid, transform=m.transform,
        )  # fmt: skip
        with self._lock:
            self._displays[(key, window, exposure)] = display
        return display


def level_values(
    r: TreeReader, z: int, rows: tuple[int, int] | None = None, cols: tuple[int, int] | None = None
) -> NDArray[np.float32]:
    """The decoded values (source units) of level ``z`` in ``rows`` x ``cols`` (texel
    ranges, default: all), by the reference walk: ``(rows, cols, data channels)``."""
    m = r.m
    shape = m.level_shape(z)
    r0, r1 = rows or (0, shape[0])
    c0, c1 = cols or (0, shape[1])
    step = float(1 << (m.levels - z))  # finest texels per texel of level z
    # the texel centres, normalized (decoder.sample's coordinates): texel i exactly
    u = (np.arange(r0, r1) + 0.5) * step / m.shape[0]
    v = (np.arange(c0, c1) + 0.5) * step / m.shape[1]
    points = np.stack(np.meshgrid(u, v, indexing="ij"), axis=-1).reshape(-1, 2)
    return sample(r, points, level=z).reshape(r1 - r0, c1 - c0, -1)


def render_tile(
    readers: TileReaders,
    key: str,
    container: Container,
    z: int,
    x: int,
    y: int,
    fmt: str,
    window: tuple[float, float] | None = None,
    exposure: float | None = None,
) -> bytes:
    """The encoded image (``png`` or ``webp``, RGBA) of tile ``z/x/y`` (module docstring)."""
    from PIL import Image

    m = container.manifest
    rows, cols = m.level_shape(z)
    r0, c0 = y * TILE, x * TILE
    r1, c1 = min(r0 + TILE, rows), min(c0 + TILE, cols)
    display = readers.display(key, container, window, exposure)
    values = level_values(readers.reader(key, container, z), z, (r0, r1), (c0, c1))
    pixels = np.zeros((TILE, TILE, 4), np.uint8)
    valid = valid_samples(values, manifest_nodata(m)[1])
    pixels[: r1 - r0, : c1 - c0] = to_pixels(values, display, valid)
    out = io.BytesIO()
    if fmt == "webp":
        Image.fromarray(pixels, "RGBA").save(out, "WEBP", lossless=True, exact=True)
    else:
        Image.fromarray(pixels, "RGBA").save(out, "PNG")
    return out.getvalue()


def tile_etag(key: str, z: int, x: int, y: int, fmt: str, window: Any, exposure: Any) -> str:
    """A strong ETag: the dataset's bytes (its sha256), the tile and the display."""
    what = f"{key}/{z}/{x}/{y}.{fmt}?window={window}&exposure={exposure}&tile={TILE}"
    return '"' + hashlib.sha256(what.encode()).hexdigest()[:32] + '"'


def tilejson(m: Manifest, dataset_id: str, base_url: str, query: str) -> dict[str, Any]:
    """The TileJSON 3.0.0 document of a 2D dataset (``base_url``: the server's root URL;
    ``query``: the display options, passed on to every tile)."""
    if m.dims != 2:
        raise NotFound(f"tiles are for 2D datasets; this is a {m.dims}D {m.kind}")
    suffix = f"?{query}" if query else ""
    template = f"{base_url}v1/datasets/{dataset_id}/tiles/{{z}}/{{x}}/{{y}}.png{suffix}"
    return {
        "tilejson": "3.0.0",
        "name": m.name,
        "scheme": "xyz",
        "tiles": [template],
        "minzoom": 0,
        "maxzoom": max_zoom(m),
        "tileSize": TILE,
        # not geographic: the level-0 texel is the unit (Leaflet's CRS.Simple)
        "wavetex": {"shape": list(m.shape), "levels": m.levels, "kind": m.kind},
    }
