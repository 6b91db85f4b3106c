"""Rendering: milliseconds per frame of the four scenes at 640x480, variant against variant.

    .venv/bin/python -m wavetex.bench.render --out DIR [--quick] [--data DIR] [--work DIR]

Scenes: ``quad`` (the quad renderer, :class:`wavetex.client.quad.QuadRenderer`: the whole
photo at the level its view shows, and a close-up of the region 0.45..0.55 at the finest
level), ``terrain`` (the photo draped on the SRTM tile N36W117, as wavetex.bench.renders),
``volume`` (brainmask.mgz, 128 slices) and ``brdf`` (the neural MERL fit of
gold-metallic-paint, 60 dB), each through :mod:`wavetex.client.scenes`' builders and
renderer, at the level the scene picks. Every scene in every combination of:

- evaluation: the tree walked from the root (``base_levels=0``, "all levels") against
  the last 3 levels only (``base_levels = h - 3``: the paper's partial evaluation, the
  coarser levels pre-evaluated into the base texture);
- filter: nearest against linear (``2**n`` walks per sample);
- early exit: on (the walk stops at a node without children) against off
  (``WT_NO_EARLY_EXIT``: it goes on through the zero group, adding zeros).

Plus, for scale, the 16384^2 containers of the speed section (smooth noise, and the photo
mirror-tiled; the encoder's own base levels) as quad overview and close-up. ms per frame =
the median of ``FRAMES`` frames after the first (which compiles and uploads; reported as
``first_ms``), each to glFinish (scenes: pyrender's render, readback included). Encodes
use the defaults (40 dB; BRDF 60 dB). ``--quick``: 160x120, crops, the analytic Ward
table, 32 slices, 1 frame. Writes OUT/render.json.
"""

from __future__ import annotations

import contextlib
import functools
import statistics
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from wavetex.bench import datasets as ds
from wavetex.bench import harness, probe
from wavetex.encoder.vocabulary import FILTERS

FRAMES = 5
CLOSE_UP = (0.45, 0.45, 0.55, 0.55)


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


def inputs(data: Path | None, quick: bool, tmp: Path) -> dict[str, Any]:
    """(item, encode options) per scene, and the DEM path for the terrain."""
    if data:
        photo = ds.photos(data, True)[0] if quick else ds.whole_photo(data)
        volume = next(v for v in ds.volumes(data, quick) if "brainmask" in v.name)
        dem = data / "dem" / "N36W117.hgt"
    else:
        photo = ds.synthetic((256,) * 2 if quick else (2048,) * 2, 3)
        volume, dem = ds.synthetic((32,) * 3 if quick else (256,) * 3, 1, seed=1), None
    brdf = ds.brdfs(data, quick)[0]
    dem_path = None
    if dem is not None and dem.exists():
        from wavetex.encoder.readers import read_dataset

        tile = read_dataset(str(dem)).data[..., 0]
        dem_path = tmp / "dem.npy"
        np.save(dem_path, tile[: tile.shape[1] * 3 // 4])  # the northern 4:3 window
    return {
        "photo": (photo, {}),
        "volume": (volume, {}),
        "brdf": (brdf, {"target_psnr": 60} if not quick else {"target_ratio": 4}),
        "dem": dem_path,
    }


def container(work: Path, item: ds.Item, key: str, base: int | None, options: dict) -> Any:
    """``item`` encoded with ``base_levels = base`` (None: h - 3, at least 1), cached:
    (container, base levels, h)."""
    levels = max(int(np.ceil(np.log2(n))) for n in item.data.shape[:-1])
    b = max(levels - 3, 1) if base is None else base
    c = harness.cached(
        work, f"render-{key}-b{b}", lambda: harness.encode_item(item, base_levels=b, **options)[0]
    )
    return c, b, levels


def quad_rows(c: Any, name: str, size: tuple[int, int], frames: int, extra: dict) -> list[dict]:
    import wavetex.client.quad as quad
    from wavetex.client.streaming import quad_level
    from wavetex.encoder.plan import FULL_REGION

    m = c.manifest
    rows = []
    for view, region in (("overview", FULL_REGION), ("close-up", CLOSE_UP)):
        level = quad_level(m, size, region)
        for filter in FILTERS:
            for exit_ in (True, False):
                with early_exit(exit_), quad.QuadRenderer(c, filter, max_level=level) as r:
                    times = r.frame_times(size, frames + 1, level, (), region)
                rows.append(
                    {
                        "scene": "quad",
                        "view": view,
                        "dataset": name,
                        "filter": filter,
                        "early_exit": exit_,
                        "level": level,
                        "levels": m.levels,
                        "base_levels": m.base_levels,
                        "first_ms": 1e3 * times[0],
                        "ms_per_frame": 1e3 * statistics.median(times[1:]),
                        "frames": frames,
                        "samples_per_frame": size[0] * size[1] * (1 if filter == "nearest" else 4),
                        "texture_bytes": r.textures.nbytes,
                        **extra,
                    }
                )
                harness.log(
                    f"  quad {view} {filter} exit={exit_}: {rows[-1]['ms_per_frame']:.1f} ms"
                )
    return rows


def scene_rows(scene: str, c: Any, name: str, args: Any, frames: int, extra: dict) -> list[dict]:
    from dataclasses import replace

    from wavetex.client.scenes import render_frames

    m = c.manifest
    rows = []
    for filter in FILTERS:
        for exit_ in (True, False):
            with early_exit(exit_):
                f = render_frames(scene, c, replace(args, filter=filter, frames=frames))
            rows.append(
                {
                    "scene": scene,
                    "view": "default camera",
                    "dataset": name,
                    "filter": filter,
                    "early_exit": exit_,
                    "level": f.level,
                    "levels": m.levels,
                    "base_levels": m.base_levels,
                    "first_ms": 1e3 * f.first_seconds,
                    "ms_per_frame": 1e3 * statistics.median(f.seconds),
                    "frames": frames,
                    "fragments": f.fragments,
                    "samples_per_frame": f.samples,
                    "texture_bytes": f.texture_bytes,
                    **extra,
                }
            )
            harness.log(f"  {scene} {filter} exit={exit_}: {rows[-1]['ms_per_frame']:.0f} ms")
    return rows


def main() -> int:
    args = harness.arguments(__doc__.splitlines()[0])
    from wavetex.client.context import HeadlessContext

    size = (160, 120) if args.quick else (640, 480)
    frames = 1 if args.quick else FRAMES
    context = HeadlessContext()
    try:
        from wavetex.client.scenes import SceneArgs

        renderer = probe.gl_renderer()
        ins = inputs(args.data, args.quick, args.work)
        slices = 32 if args.quick else 128
        base = SceneArgs(width=size[0], height=size[1], dem=ins["dem"], slices=slices)
        rows: list[dict[str, Any]] = []
        for key, scene in (("photo", "quad"), ("photo", "terrain"), ("volume", "volume"),
                           ("brdf", "brdf")):  # fmt: skip
            item, options = ins[key]
            for b in (0, None):
                c, b_used, h = container(args.work, item, key, b, options)
                evaluation = "all levels" if b_used == 0 else f"last {h - b_used}"
                extra = {
                    "evaluation": evaluation,
                    "psnr": c.manifest.stats.get("psnr"),
                    "gpu_bytes": c.manifest.stats.get("gpu_bytes"),
                }
                harness.log(f"render: {scene} {item.name} b={b_used} ({evaluation})")
                if scene == "quad":
                    rows += quad_rows(c, item.name, size, frames, extra)
                else:
                    rows += scene_rows(scene, c, item.name, base, frames, extra)
        for name, scale in harness.scale_containers(args.work, args.data, args.quick):
            m = scale.manifest
            harness.log(f"render: quad {name} (scale, b={m.base_levels})")
            extra = {
                "evaluation": f"encoder's choice (b={m.base_levels})",
                "psnr": m.stats.get("psnr"),
                "gpu_bytes": m.stats.get("gpu_bytes"),
                "scale": True,
                "shape": list(m.shape),
            }
            rows += quad_rows(scale, name, size, frames, extra)
    finally:
        context.close()
    res = {
        "meta": harness.meta(args.quick, args.data, gl_renderer=renderer, size=size, frames=frames),
        "rows": rows,
        "notes": [
            f"ms per frame: median of {frames} frames after the first, each finished with "
            "glFinish; scenes include pyrender's readback of color and depth.",
            "'last 3' = base_levels h - 3: the sampler walks at most 3 node levels; 'all "
            "levels' = base_levels 0: it walks from the root.",
        ],
    }
    harness.finish(args.out, "render", res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
