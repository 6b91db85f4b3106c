"""Volume rendering: the ray march with skipping on against off, side by side in one run.

    .venv/bin/python -m wavetex.bench.volume --out DIR [--quick] [--data DIR] [--work DIR]

Each volume of ``--data``/volume (the CT phantom and the two MRIs; default encode, 40 dB
target) is drawn by the volume scene of :mod:`wavetex.client.scenes` (default camera,
128 samples along the depth range, the linear filter, the level the view picks) twice:
``skip=False`` (``WT_NO_SKIP``: every sample walks the tree, every ray to its end) and
``skip=True`` (the default: uniform space from the walk's stop level, early termination).
Per variant: the median of ``FRAMES`` frames after the first (which compiles and
uploads), wall seconds and this process's CPU seconds (all its threads, llvmpipe's
included: on a shared machine CPU seconds follow the work, wall seconds the load), the
samples walked per pixel (``WT_VOLUME_STEPS``: one more frame each), the largest
difference of the two images in 8-bit steps and the pixels that differ, and the load
average before and after; OUT/volume-NAME.png is the picture with skipping on.
``--quick``: 160x120, centre 32^3 crops, 32 samples, 1 frame.
Writes OUT/volume.json and OUT/volume.md (the table).
"""

from __future__ import annotations

import contextlib
import functools
import statistics
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from wavetex.bench import datasets as ds
from wavetex.bench import harness, probe
from wavetex.bench.renders import write_png

FRAMES = 3


@contextlib.contextmanager
def counting_steps() -> Iterator[None]:
    """Compile the volume scenes created meanwhile with ``WT_VOLUME_STEPS`` (red = the
    samples walked / 255)."""
    import wavetex.client.scenes as scenes

    saved = scenes.volume_fragment
    scenes.volume_fragment = functools.partial(saved, steps=True)
    try:
        yield
    finally:
        scenes.volume_fragment = saved


def timed_frames(container: Any, args: Any, count: int) -> dict[str, Any]:
    """Draw the volume scene of ``container`` once (compiling, uploading), then ``count``
    frames: the last color (H, W, 4) uint8, each frame's wall and CPU seconds, the level."""
    from pyrender.constants import RenderFlags

    from wavetex.client.scene_renderer import WavetexRenderer
    from wavetex.client.scenes import BUILDERS
    from wavetex.client.textures import Textures, upload

    uploaded: list[Textures] = []

    def textures_for(level: int) -> Textures:
        uploaded.append(upload(container, max_level=level))
        return uploaded[-1]

    renderer = WavetexRenderer(args.width, args.height)
    walls, cpus = [], []
    try:
        built = BUILDERS["volume"](container, textures_for, args)
        for mesh, shading in built.shaded:
            renderer.shade(mesh, shading)
        flags = RenderFlags.OFFSCREEN | RenderFlags.RGBA
        start = time.perf_counter()
        color, _ = renderer.render(built.scene, flags)
        first = time.perf_counter() - start
        for _ in range(count):
            wall, cpu = time.perf_counter(), time.process_time()
            color, _ = renderer.render(built.scene, flags)
            walls.append(time.perf_counter() - wall)
            cpus.append(time.process_time() - cpu)
        renderer.take_fragments()
    finally:
        renderer.delete()
        for textures in uploaded:
            textures.delete()
    level = uploaded[0].max_level
    return {"color": np.ascontiguousarray(color), "first": first, "wall": walls, "cpu": cpus,
            "level": level}  # fmt: skip


def volume_row(
    item: ds.Item, container: Any, args: Any, frames: int, png: Path | None = None
) -> dict[str, Any]:
    """Skipping off, then on, on the same warm context; the difference; the steps; the
    picture with skipping on written to ``png``."""
    m = container.manifest
    load_before = probe.load_average()
    runs = {
        skip: timed_frames(container, replace(args, skip=skip), frames) for skip in (False, True)
    }
    steps = {}
    with counting_steps():
        for skip in (False, True):
            color = timed_frames(container, replace(args, skip=skip), 0)["color"]
            steps[skip] = float(color[..., 0].astype(float).mean())
    off, on = runs[False], runs[True]
    if png is not None:
        png.parent.mkdir(parents=True, exist_ok=True)
        write_png(png, on["color"])
    diff = np.abs(on["color"].astype(int) - off["color"].astype(int))
    row = {
        "volume": item.name.removeprefix("volume/"),
        "shape": list(m.shape),
        "levels": m.levels,
        "base_levels": m.base_levels,
        "level": on["level"],
        "psnr": m.stats.get("psnr"),
        "window": m.stats.get("window"),
        "off_ms": 1e3 * statistics.median(off["wall"]),
        "on_ms": 1e3 * statistics.median(on["wall"]),
        "off_cpu_s": statistics.median(off["cpu"]),
        "on_cpu_s": statistics.median(on["cpu"]),
        "off_first_ms": 1e3 * off["first"],
        "on_first_ms": 1e3 * on["first"],
        "walked_per_pixel_off": steps[False],
        "walked_per_pixel_on": steps[True],
        "max_diff_8bit": int(diff.max()),
        "pixels_differing": int((diff.max(axis=-1) > 0).sum()),
        "pixels": int(diff.shape[0] * diff.shape[1]),
        "load_before": load_before,
        "load_after": probe.load_average(),
    }
    row["speedup_wall"] = row["off_ms"] / row["on_ms"]
    row["speedup_cpu"] = row["off_cpu_s"] / row["on_cpu_s"]
    return row


def table(rows: list[dict[str, Any]]) -> str:
    """The markdown table of the rows."""
    lines = [
        "| volume | shape | level | frame ms off / on | speedup | CPU s off / on | speedup (CPU) "
        "| samples walked per pixel off / on | max difference (8-bit steps) | pixels differing "
        "| load (1 min) before / after |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['volume']} | {'x'.join(map(str, r['shape']))} | {r['level']}/{r['levels']} "
            f"| {r['off_ms']:.0f} / {r['on_ms']:.0f} | {r['speedup_wall']:.2f}x "
            f"| {r['off_cpu_s']:.2f} / {r['on_cpu_s']:.2f} | {r['speedup_cpu']:.2f}x "
            f"| {r['walked_per_pixel_off']:.1f} / {r['walked_per_pixel_on']:.1f} "
            f"| {r['max_diff_8bit']} | {r['pixels_differing']} of {r['pixels']} "
            f"| {r['load_before'].split()[0]} / {r['load_after'].split()[0]} |"
        )
    return "\n".join(lines) + "\n"


def main() -> int:
    args = harness.arguments(__doc__.splitlines()[0])
    from wavetex.client.context import HeadlessContext

    size = (160, 120) if args.quick else (640, 480)
    frames = 1 if args.quick else FRAMES
    commit = probe.commit()
    started = time.perf_counter()
    context = HeadlessContext()
    try:
        from wavetex.client.scenes import SceneArgs

        renderer = probe.gl_renderer()
        base = SceneArgs(width=size[0], height=size[1], slices=32 if args.quick else 128)
        if args.data:
            items = ds.volumes(args.data, args.quick)
        else:
            items = [ds.synthetic((32,) * 3 if args.quick else (128,) * 3, 1, seed=1)]
        rows = []
        for item in items:
            key = "volume-" + item.name.replace("/", "-")
            c = harness.cached(args.work, key, lambda: harness.encode_item(item)[0])  # noqa: B023
            harness.log(f"volume: {item.name} {c.manifest.shape}")
            png = args.out / f"volume-{item.name.removeprefix('volume/').split('.')[0]}.png"
            rows.append(volume_row(item, c, base, frames, png))
            r = rows[-1]
            harness.log(
                f"  off {r['off_ms']:.0f} ms, on {r['on_ms']:.0f} ms ({r['speedup_wall']:.2f}x; "
                f"CPU {r['speedup_cpu']:.2f}x), max diff {r['max_diff_8bit']}"
            )
    finally:
        context.close()
    res = {
        "meta": harness.rendered_meta(
            args.quick, args.data, commit, renderer, started, size=size, frames=frames
        ),  # fmt: skip
        "rows": rows,
        "notes": [
            f"frame ms: median of {frames} frames after the first, pyrender's render with "
            "readback; CPU s: this process's CPU seconds per frame (llvmpipe's threads).",
            "off: WT_NO_SKIP (every sample walks, no early termination); on: the default.",
        ],
    }
    harness.finish(args.out, "volume", res)
    (args.out / "volume.md").write_text(table(rows))
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
