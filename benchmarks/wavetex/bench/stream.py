"""Streaming: the bytes a view fetches and keeps, against the dataset and against the bytes
its samples touch.

    .venv/bin/python -m wavetex.bench.stream --out DIR [--quick] [--data DIR] [--work DIR]

A real loopback ``wavetex serve`` (a child process on a free 127.0.0.1 port) holds the
containers (uploaded as .wct, stored as they are); each view is rendered from its URL
through :class:`wavetex.client.remote.RemoteContainer` with an empty cache (so it fetches
only what that view needs: the level prefix, or for a quad region the server's plan), and
its frame is compared with the same view of the local file. Per view:

- ``fetched_bytes`` (stored in the cache), ``wire_bytes`` (received, compressed where the
  server compressed a whole prefix), ``requests``, from the client's ``FetchStats``;
- ``gpu_bytes``: the texture bytes the client allocates (the level prefix; a region
  plan fills part of it);
- ``touched_bytes``: what the frame's samples read, from the reference walk at its
  pixel-centre sample positions (linear filter: the 4 taps each): the base texels, each
  visited node's texels in the coefficient textures, the child words of the steps taken
  (:func:`touched_bytes`). Terrain positions come from the depth buffer;
- against ``full_bytes`` (every blob), the .wct file and the source array.

Views at 640x480, linear: the photo (default encode) draped on the terrain (the scene's
camera), the photo as quad overview, a close-up (region 0.45..0.55), and the close-up
after the overview (the cache warm); the 16384^2 scale containers of the speed section (smooth
noise, the photo mirror-tiled) as quad overview and close-up.
``--quick``: 160x120, a photo crop, 512^2. Writes OUT/stream.json.
"""

from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from wavetex.bench import datasets as ds
from wavetex.bench import harness, probe
from wavetex.client.api import LocalServer, wait_for

if TYPE_CHECKING:  # the scenes load OpenGL: imported once a context exists
    from wavetex.client.scenes import Frames

CLOSE_UP = (0.45, 0.45, 0.55, 0.55)


def upload(http: Any, path: Path) -> str:
    """Upload ``path`` (.wct, stored as it is): the dataset id."""
    with open(path, "rb") as f:
        r = http.post("/v1/datasets", params={"filename": path.name}, content=f)
    r.raise_for_status()
    job = wait_for(http, r.json(), quiet=True)
    if job["state"] != "done":
        raise RuntimeError(f"{path}: upload failed: {job.get('error')}")
    return str(job["dataset_id"])


def _row(name: str, view: str, local: Any, remote: Any, level: int, gpu: int,
         touched: dict[str, int], same: bool, **extra: Any) -> dict[str, Any]:  # fmt: skip
    from wavetex.encoder.container import page_span
    from wavetex.encoder.plan import full_bytes, level_prefix

    m = local.manifest
    s = remote.stats
    prefix = level_prefix(m, level).blobs
    paged = m.page_size or 1  # v4: what the client verifies and so fetches, whole pages
    return {
        "dataset": name,
        "view": view,
        "level": level,
        "levels": m.levels,
        "base_levels": m.base_levels,
        "source_bytes": m.stats.get("source_bytes"),
        "file_bytes": Path(str(local.path)).stat().st_size,
        "full_bytes": full_bytes(m),
        "prefix_bytes": level_prefix(m, level).nbytes,
        "prefix_page_bytes": sum(
            page_span(0, end, paged, m.blobs[name].nbytes)[1] for name, end in prefix.items()
        ),
        "fetched_bytes": s.fetched_bytes,
        "wire_bytes": s.wire_bytes,
        "requests": s.requests,
        "cached_bytes": s.cached_bytes,
        "gpu_bytes": gpu,
        "touched_bytes": sum(touched.values()),
        "touched": touched,
        "matches_local": same,
        **extra,
    }


def quad_views(name: str, local: Any, url: str, size: tuple[int, int], rows: list) -> None:
    import wavetex.client.quad as quad
    from wavetex.client.remote import RemoteContainer
    from wavetex.client.streaming import quad_level
    from wavetex.encoder.plan import FULL_REGION, View

    m = local.manifest
    views = (  # (view, region, cache folder): the last one reuses the overview's cache
        ("quad overview", FULL_REGION, "a"),
        ("quad close-up", CLOSE_UP, "b"),
        ("quad close-up after the overview", CLOSE_UP, "a"),
    )
    with tempfile.TemporaryDirectory() as cache:
        for view, region, folder in views:
            remote = RemoteContainer.open(url, cache=Path(cache) / folder)
            try:
                level = quad_level(m, size, region)
                with quad.QuadRenderer(remote, "linear", max_level=level, view=View(region)) as r:
                    got = r.render(size, level, (), region)
                    gpu = r.textures.nbytes
            finally:
                remote.close()
            with quad.QuadRenderer(local, "linear", max_level=level) as r:
                want = r.render(size, level, (), region)
            points = quad.pixel_points(m.dims, size, (), region).reshape(-1, m.dims)
            touched = touched_bytes(local, points, level, "linear")
            plan = remote.stats.plans[-1]["bytes"] if remote.stats.plans else None
            rows.append(
                _row(name, view, local, remote, level, gpu, touched,
                     bool(np.array_equal(got, want)), plan_bytes=plan, region=list(region))
            )  # fmt: skip
            _log(rows[-1])


def terrain_view(name: str, local: Any, url: str, args: Any, dem_shape: tuple, rows: list) -> None:
    from dataclasses import replace

    from wavetex.client.remote import RemoteContainer
    from wavetex.client.scenes import render_frames

    with tempfile.TemporaryDirectory() as cache:
        remote = RemoteContainer.open(url, cache=Path(cache))
        try:
            got = render_frames("terrain", remote, replace(args, frames=0))
            want = render_frames("terrain", local, replace(args, frames=0))
            uv = terrain_uv(want, dem_shape)
            touched = touched_bytes(local, uv, want.level, "linear")
            rows.append(
                _row(
                    name,
                    "terrain (scene camera)",
                    local,
                    remote,
                    got.level,
                    got.texture_bytes,
                    touched,
                    bool(np.array_equal(got.color, want.color)),
                    covered_pixels=len(uv),
                )  # fmt: skip
            )
            _log(rows[-1])
        finally:
            remote.close()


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
    from wavetex.encoder.tree import WORD_BITS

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
    for t in m.coeff_textures:
        per = t.components * np.dtype(m.blobs[t.blob].dtype).itemsize
        out[t.blob] = per * sum(len(nodes) for i, nodes in visited if i < t.levels)
    words = np.unique(np.concatenate(stepped) // WORD_BITS) if stepped else np.zeros(0)
    out["children"] = 8 * len(words)
    return out


def _log(r: dict[str, Any]) -> None:
    harness.log(
        f"  {r['dataset']} {r['view']}: level {r['level']}/{r['levels']}, fetched "
        f"{r['fetched_bytes'] / 1e6:.2f} MB (wire {r['wire_bytes'] / 1e6:.2f}) of "
        f"{r['full_bytes'] / 1e6:.2f}, GPU {r['gpu_bytes'] / 1e6:.2f}, touched "
        f"{r['touched_bytes'] / 1e6:.3f} MB; same as local: {r['matches_local']}"
    )


def main() -> int:
    args = harness.arguments(__doc__.splitlines()[0])
    import httpx

    from wavetex.client.context import HeadlessContext

    size = (160, 120) if args.quick else (640, 480)
    if args.data:
        photo = ds.photos(args.data, True)[0] if args.quick else ds.whole_photo(args.data)
    else:
        photo = ds.synthetic((256,) * 2 if args.quick else (2048,) * 2, 3)
    photo_c = harness.cached(args.work, f"stream-photo-{'quick' if args.quick else 'full'}",
                        lambda: harness.encode_item(photo)[0])  # fmt: skip
    scale = harness.scale_containers(args.work, args.data, args.quick)
    dem_path, dem_shape = None, None
    if args.data and (args.data / "dem" / "N36W117.hgt").exists():
        from wavetex.encoder.readers import read_dataset

        tile = read_dataset(str(args.data / "dem" / "N36W117.hgt")).data[..., 0]
        tile = tile[: tile.shape[1] * 3 // 4]
        dem_path = args.work / "stream-dem.npy"
        np.save(dem_path, tile)
        dem_shape = tile.shape
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        with (
            LocalServer(Path(tmp) / "server").start() as server,
            httpx.Client(base_url=server.url, timeout=120) as http,
        ):
            base = server.url
            urls = {
                key: f"{base}/v1/datasets/{upload(http, Path(str(c.path)))}"
                for key, c in [("photo", photo_c), *scale]
            }
            context = HeadlessContext()
            try:
                renderer = probe.gl_renderer()
                if dem_shape is None:
                    from wavetex.client.scenes import load_dem

                    dem_shape = load_dem(None).shape
                from wavetex.client.scenes import SceneArgs

                scene_args = SceneArgs(width=size[0], height=size[1], dem=dem_path)
                harness.log(f"stream: {photo.name}")
                terrain_view(photo.name, photo_c, urls["photo"], scene_args, dem_shape, rows)
                quad_views(photo.name, photo_c, urls["photo"], size, rows)
                for name, c in scale:
                    harness.log(f"stream: {name}")
                    quad_views(name, c, urls[name], size, rows)
            finally:
                context.close()
    res = {
        "meta": harness.meta(args.quick, args.data, gl_renderer=renderer, size=size),
        "rows": rows,
        "notes": [
            "fetched = bytes stored in the client's cache for the view (an empty cache, except "
            "'after the overview'); wire = bytes received (a whole level prefix comes "
            "compressed where the server offers zstd/gzip); GPU = texture bytes allocated.",
            "touched = the bytes that the reference walk reads for the frame's samples (linear: "
            "4 taps per pixel), exact to the texel: a lower bound for any paging scheme.",
        ],
    }
    harness.finish(args.out, "stream", res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
