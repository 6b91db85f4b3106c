"""Fly-through: a paged quad zoom from the whole image to single texels, from a loopback
server, frame by frame.

    .venv/bin/python -m wavetex.bench.flythrough --out DIR [--quick] [--data DIR] [--work DIR]
        [--frames N] [--budget MB] [--page-nodes N]

A real ``wavetex serve`` (a child process on a free 127.0.0.1 port) holds the scale
containers of the speed section (16384^2 smooth noise and, with the shared data, the
aerial photo mirror-tiled; ``--quick``: 512^2 noise); each is rendered through
:class:`wavetex.client.remote.RemoteContainer` (one empty cache per dataset, kept over its
frames) by the paged quad (:mod:`wavetex.client.paging`, ``--budget`` MB of GPU
textures, linear filter) along :func:`wavetex.client.cli.zoom_path` from the whole image
to a region where one finest texel spans ``ZOOM`` pixels, ``--frames`` frames (default 60,
quick 8), each at the level it shows, refined until it converges. Per frame:

- ``fetched_bytes``, ``requests``: what its refinement fetched (whole verified container
  pages, a run of adjacent pages one Range GET); frame 0 also has ``open_fetched_bytes``
  and ``open_requests``, the base pyramid fetched when the paged textures are created
  (counted in the totals);
- ``resident_bytes``: GPU texture bytes holding data after it (base pyramid, resident
  pages, page table, feedback image); ``allocated_bytes`` the budget actually allocated;
- ``touched_bytes``: what its samples read, exact to the texel
  (:func:`wavetex.bench.stream.touched_bytes`, the reference walk, 4 taps per pixel);
  ``touched_page_bytes``: the pages it read (the paging unit);
- ``rounds`` (renders until nothing was missing), ``ms`` (its refinement: renders,
  feedback readbacks, fetches, uploads) and ``first_ms`` (its first render: what shows
  before any fetch);
- ``matches_unpaged``: every ``CHECK_EVERY``-th frame and the last, the converged frame
  against the unpaged render of the local file, bit for bit.

And the close-up (the last region) once more from cold (a new renderer, an empty cache):
its fetched, touched and resident bytes, the resident ones split into pages, base
pyramid and page table (the target: pages at most 2x the touched bytes).

Writes OUT/flythrough.json, OUT/flythrough.md (table) and, with matplotlib, one SVG plot
per dataset (OUT/flythrough-<key>.svg: bytes per frame, log scale).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from wavetex.bench import harness, probe
from wavetex.bench.stream import touched_bytes, upload
from wavetex.client.api import LocalServer

ZOOM = 4  # pixels per finest texel at the end of the path
CHECK_EVERY = 10
DEFAULT_BUDGET_MB = 32.0


def end_region(shape: tuple[int, ...], size: tuple[int, int]) -> tuple[float, float, float, float]:
    """The last region of the path: centred at (0.45, 0.45), ``ZOOM`` pixels per texel."""
    w, h = size[0] / ZOOM / shape[-1], size[1] / ZOOM / shape[-2]
    return 0.45 - w / 2, 0.45 - h / 2, 0.45 + w / 2, 0.45 + h / 2


def fly(
    name: str,
    local: Any,
    url: str,
    size: tuple[int, int],
    frames: int,
    budget: int,
    page_nodes: int,
    cache: Path,
) -> list[dict[str, Any]]:
    """The fly-through of one dataset (module docstring): one row per frame."""
    import wavetex.client.quad as quad
    from wavetex.client.cli import zoom_path
    from wavetex.client.paging import PagedTextures
    from wavetex.client.remote import RemoteContainer
    from wavetex.client.streaming import quad_level
    from wavetex.encoder.plan import FULL_REGION

    m = local.manifest
    path = zoom_path(FULL_REGION, end_region(m.shape, size), frames)
    rows: list[dict[str, Any]] = []
    remote = RemoteContainer.open(url, cache=cache)
    try:
        with quad.QuadRenderer(remote, "linear", budget=budget, page_nodes=page_nodes) as r:
            assert isinstance(r.textures, PagedTextures)
            opened = {"open_fetched_bytes": remote.stats.fetched_bytes,
                      "open_requests": remote.stats.requests}  # fmt: skip
            for i, region in enumerate(path):
                level = quad_level(m, size, region)
                start = time.perf_counter()
                got, stats = r.refine(size, level, (), region)
                seconds = time.perf_counter() - start
                points = quad.pixel_points(m.dims, size, (), region).reshape(-1, m.dims)
                touched = sum(touched_bytes(local, points, level, "linear").values())
                same = None
                if i % CHECK_EVERY == 0 or i == len(path) - 1:
                    with quad.QuadRenderer(local, "linear", max_level=level) as flat:
                        same = bool(np.array_equal(got, flat.render(size, level, (), region)))
                rows.append({
                    "dataset": name, "frame": i, "region": list(region), "level": level,
                    "levels": m.levels, "rounds": stats.rounds, "converged": stats.converged,
                    "fetched_bytes": stats.fetched_bytes, "requests": stats.requests,
                    "resident_bytes": stats.resident_bytes,
                    "allocated_bytes": r.textures.allocated_bytes,
                    "touched_bytes": touched, "touched_page_bytes": stats.touched_bytes,
                    "evicted_pages": stats.evicted, "ms": seconds * 1e3,
                    "first_ms": stats.first_ms, "matches_unpaged": same,
                    **(opened if i == 0 else {}),
                })  # fmt: skip
                row = rows[-1]
                harness.log(
                    f"  {name} frame {i}: level {level}/{m.levels}, {stats.rounds} rounds, "
                    f"fetched {stats.fetched_bytes / 1e3:.0f} kB in {stats.requests} requests, "
                    f"touched {touched / 1e3:.0f} kB, resident "
                    f"{stats.resident_bytes / 1e6:.2f} MB, {row['ms']:.0f} ms"
                    + ("" if same is None else f", same as unpaged: {same}")
                )
    finally:
        remote.close()
    return rows


def cold_close_up(
    local: Any, url: str, size: tuple[int, int], budget: int, page_nodes: int, cache: Path
) -> dict[str, Any]:
    """The last region of the path from cold (module docstring)."""
    import wavetex.client.quad as quad
    from wavetex.client.paging import PagedTextures
    from wavetex.client.remote import RemoteContainer
    from wavetex.client.streaming import quad_level

    m = local.manifest
    region = end_region(m.shape, size)
    level = quad_level(m, size, region)
    remote = RemoteContainer.open(url, cache=cache)
    try:
        with quad.QuadRenderer(remote, "linear", budget=budget, page_nodes=page_nodes) as r:
            opened = remote.stats.fetched_bytes, remote.stats.requests  # the base pyramid
            _, stats = r.refine(size, level, (), region)
            t = r.textures
            assert isinstance(t, PagedTextures)
            pages = len(t.lru) * t.layout.nbytes
            base, table = t.base_bytes, t.table_bytes
    finally:
        remote.close()
    points = quad.pixel_points(m.dims, size, (), region).reshape(-1, m.dims)
    touched = touched_bytes(local, points, level, "linear")
    return {
        "level": level, "rounds": stats.rounds,
        "fetched_bytes": opened[0] + stats.fetched_bytes, "base_fetched_bytes": opened[0],
        "requests": opened[1] + stats.requests, "touched_bytes": sum(touched.values()),
        "touched_node_bytes": sum(v for k, v in touched.items() if k != "base"),
        "resident_bytes": stats.resident_bytes, "resident_page_bytes": pages,
        "base_bytes": base, "table_bytes": table,
    }  # fmt: skip


def summary(rows: list[dict[str, Any]], budget: int) -> dict[str, Any]:
    """Totals of one dataset's frames: fetched / touched summed and per frame, resident
    against the budget and the touched bytes, rounds, times, exactness."""
    fetched = sum(r["fetched_bytes"] + r.get("open_fetched_bytes", 0) for r in rows)
    touched = sum(r["touched_bytes"] for r in rows)
    last = rows[-1]
    checked = [r["matches_unpaged"] for r in rows if r["matches_unpaged"] is not None]
    return {
        "dataset": rows[0]["dataset"],
        "frames": len(rows),
        "fetched_bytes": fetched,
        "requests": sum(r["requests"] + r.get("open_requests", 0) for r in rows),
        "touched_bytes": touched,
        "fetched_over_touched": fetched / max(touched, 1),
        "max_resident_bytes": max(r["resident_bytes"] for r in rows),
        "budget_bytes": budget,
        "close_up_resident_over_touched": last["resident_bytes"] / max(last["touched_bytes"], 1),
        "rounds_max": max(r["rounds"] for r in rows),
        "rounds_median": float(np.median([r["rounds"] for r in rows])),
        "all_converged": all(r["converged"] for r in rows),
        "ms_median": float(np.median([r["ms"] for r in rows])),
        "first_ms_median": float(np.median([r["first_ms"] for r in rows])),
        "matches_unpaged": all(checked) and bool(checked),
    }


def table(summaries: list[dict[str, Any]]) -> str:
    lines = [
        "| dataset | frames | fetched MB | touched MB | fetched/touched | requests "
        "| max resident MB (budget) | close-up resident/touched | rounds max (median) "
        "| ms/frame median (first render) | = unpaged | cold close-up: fetched / touched"
        " / resident pages kB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        lines.append(
            f"| {s['dataset']} | {s['frames']} | {s['fetched_bytes'] / 1e6:.2f} "
            f"| {s['touched_bytes'] / 1e6:.2f} | {s['fetched_over_touched']:.2f} "
            f"| {s['requests']} | {s['max_resident_bytes'] / 1e6:.2f} "
            f"({s['budget_bytes'] / 1e6:.1f}) | {s['close_up_resident_over_touched']:.2f} "
            f"| {s['rounds_max']} ({s['rounds_median']:g}) "
            f"| {s['ms_median']:.0f} ({s['first_ms_median']:.1f}) | {s['matches_unpaged']} "
            + _cold(s.get("cold_close_up"))
        )
    return "\n".join(lines) + "\n"


def _cold(c: dict[str, Any] | None) -> str:
    if c is None:
        return "| - |"
    kb = [c[k] / 1e3 for k in ("fetched_bytes", "touched_bytes", "resident_page_bytes")]
    return "| " + " / ".join(f"{v:.0f}" for v in kb) + " |"


def plot(out: Path, key: str, rows: list[dict[str, Any]]) -> Path | None:
    """Bytes per frame (fetched, touched, resident), log scale: OUT/flythrough-<key>.svg."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    frames = [r["frame"] for r in rows]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for field, label in (
        ("fetched_bytes", "fetched"),
        ("touched_bytes", "touched (exact)"),
        ("resident_bytes", "resident on the GPU"),
    ):
        ax.plot(frames, [max(r[field], 1) for r in rows], label=label)
    ax.set_yscale("log")
    ax.set_xlabel("frame (overview -> single texels)")
    ax.set_ylabel("bytes")
    ax.set_title(rows[0]["dataset"], fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / f"flythrough-{key}.svg"
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    extra = argparse.ArgumentParser(add_help=False)
    extra.add_argument("--frames", type=int)
    extra.add_argument("--budget", type=float, default=DEFAULT_BUDGET_MB)
    extra.add_argument("--page-nodes", type=int, default=256)
    own, rest = extra.parse_known_args(argv)
    args = harness.arguments(__doc__.splitlines()[0], rest)
    import httpx

    from wavetex.client.context import HeadlessContext

    size = (160, 120) if args.quick else (640, 480)
    frames = own.frames or (8 if args.quick else 60)
    budget = int(own.budget * (1 << 20))
    scale = harness.scale_containers(args.work, args.data, args.quick)
    rows: list[dict[str, Any]] = []
    summaries, plots = [], []
    with tempfile.TemporaryDirectory() as tmp:
        with (
            LocalServer(Path(tmp) / "server").start() as server,
            httpx.Client(base_url=server.url, timeout=120) as http,
        ):
            urls = {
                n: f"{server.url}/v1/datasets/{upload(http, Path(str(c.path)))}" for n, c in scale
            }
            context = HeadlessContext()
            try:
                renderer = probe.gl_renderer()
                for k, (name, c) in enumerate(scale):
                    harness.log(f"flythrough: {name}")
                    cache = Path(tmp) / f"cache{k}"
                    got = fly(name, c, urls[name], size, frames, budget, own.page_nodes, cache)
                    rows += got
                    summaries.append(summary(got, budget))
                    cold = cold_close_up(
                        c, urls[name], size, budget, own.page_nodes, Path(tmp) / f"cold{k}"
                    )
                    summaries[-1]["cold_close_up"] = cold
                    harness.log(f"  {name} cold close-up: {cold}")
                    plots.append(plot(args.out, str(k), got))
            finally:
                context.close()
    res = {
        "meta": harness.meta(
            args.quick,
            args.data,
            gl_renderer=renderer,
            size=size,
            frames=frames,
            budget_bytes=budget,
            page_nodes=own.page_nodes,
            zoom=ZOOM,
        ),  # fmt: skip
        "summaries": summaries,
        "rows": rows,
        "plots": [str(p) for p in plots if p],
    }
    harness.finish(args.out, "flythrough", res)
    (args.out / "flythrough.md").write_text(table(summaries))
    print(table(summaries))
    return 0


if __name__ == "__main__":
    sys.exit(main())
