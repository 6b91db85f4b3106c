"""Streaming: the bytes a view fetches and keeps, against the dataset and against the bytes
its samples touch.

    .venv/bin/python benchmarks/bench_stream.py --out DIR [--quick] [--data DIR] [--work DIR]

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
  (:func:`bench_common.touched_bytes`). Terrain positions come from the depth buffer;
- against ``full_bytes`` (every blob), the .wct file and the source array.

Views at 640x480, linear: the photo (default encode) draped on the terrain (the scene's
camera), the photo as quad overview, a close-up (region 0.45..0.55), and the close-up
after the overview (the cache warm); the 16384^2 scale containers of bench_speed.py (smooth
noise, the photo mirror-tiled) as quad overview and close-up.
``--quick``: 160x120, a photo crop, 512^2. Writes OUT/stream.json.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path
from typing import Any

import bench_common as bc  # benchmarks/ is the script's folder, first on sys.path
import numpy as np

from wavetex.client.api import LocalServer

CLOSE_UP = (0.45, 0.45, 0.55, 0.55)


def upload(http: Any, path: Path) -> str:
    """Upload ``path`` (.wct, stored as it is): the dataset id."""
    from wavetex.client.api import _request, wait_for

    with open(path, "rb") as f:
        job = _request(http, "POST", "/v1/datasets", params={"filename": path.name}, content=f)
    job = wait_for(http, job, quiet=True)
    if job["state"] != "done":
        raise RuntimeError(f"{path}: upload failed: {job.get('error')}")
    return str(job["dataset_id"])


def _row(name: str, view: str, local: Any, remote: Any, level: int, gpu: int,
         touched: dict[str, int], same: bool, **extra: Any) -> dict[str, Any]:  # fmt: skip
    from wavetex.encoder.plan import full_bytes, level_prefix

    m = local.manifest
    s = remote.stats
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
    from wavetex.client.streaming import FULL_REGION, View, quad_level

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
            touched = bc.touched_bytes(local, points, level, "linear")
            plan = remote.stats.plans[-1]["bytes"] if remote.stats.plans else None
            rows.append(
                _row(name, view, local, remote, level, gpu, touched,
                     bool(np.array_equal(got, want)), plan_bytes=plan, region=list(region))
            )  # fmt: skip
            _log(rows[-1])


def terrain_view(name: str, local: Any, url: str, args: Any, dem_shape: tuple, rows: list) -> None:
    from wavetex.client.remote import RemoteContainer

    with tempfile.TemporaryDirectory() as cache:
        remote = RemoteContainer.open(url, cache=Path(cache))
        try:
            got = bc.scene_frames("terrain", remote, args, 0)
            want = bc.scene_frames("terrain", local, args, 0)
            uv = bc.terrain_uv(want, dem_shape)
            touched = bc.touched_bytes(local, uv, want.level, "linear")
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


def _log(r: dict[str, Any]) -> None:
    bc.log(
        f"  {r['dataset']} {r['view']}: level {r['level']}/{r['levels']}, fetched "
        f"{r['fetched_bytes'] / 1e6:.2f} MB (wire {r['wire_bytes'] / 1e6:.2f}) of "
        f"{r['full_bytes'] / 1e6:.2f}, GPU {r['gpu_bytes'] / 1e6:.2f}, touched "
        f"{r['touched_bytes'] / 1e6:.3f} MB; same as local: {r['matches_local']}"
    )


def main() -> int:
    args = bc.arguments(__doc__.splitlines()[0])
    import httpx

    from wavetex.client.context import HeadlessContext

    size = (160, 120) if args.quick else (640, 480)
    if args.data:
        photo = bc.photos(args.data, True)[0] if args.quick else bc.whole_photo(args.data)
    else:
        photo = bc.synthetic((256,) * 2 if args.quick else (2048,) * 2, 3)
    photo_c = bc.cached(args.work, f"stream-photo-{'quick' if args.quick else 'full'}",
                        lambda: bc.encode_item(photo)[0])  # fmt: skip
    scale = bc.scale_containers(args.work, args.data, args.quick)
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
                renderer = bc.gl_renderer()
                if dem_shape is None:
                    from wavetex.client.scenes import load_dem

                    dem_shape = load_dem(None).shape
                from wavetex.client.scenes import SceneArgs

                scene_args = SceneArgs(width=size[0], height=size[1], dem=dem_path)
                bc.log(f"stream: {photo.name}")
                terrain_view(photo.name, photo_c, urls["photo"], scene_args, dem_shape, rows)
                quad_views(photo.name, photo_c, urls["photo"], size, rows)
                for name, c in scale:
                    bc.log(f"stream: {name}")
                    quad_views(name, c, urls[name], size, rows)
            finally:
                context.close()
    res = {
        "meta": bc.meta(args.quick, args.data, gl_renderer=renderer, size=size),
        "rows": rows,
        "notes": [
            "fetched = bytes stored in the client's cache for the view (an empty cache, except "
            "'after the overview'); wire = bytes received (a whole level prefix comes "
            "compressed where the server offers zstd/gzip); GPU = texture bytes allocated.",
            "touched = the bytes that the reference walk reads for the frame's samples (linear: "
            "4 taps per pixel), exact to the texel: a lower bound for any paging scheme.",
        ],
    }
    bc.finish(args.out, "stream", res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
