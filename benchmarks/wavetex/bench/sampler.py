"""Sampler benchmark in the layout of the paper's Table 1: ``wt_sample`` throughput against
plain texture fetches, measured side by side on the same renderer.

    .venv/bin/python -m wavetex.bench.sampler [--quick] [--frames N] [--out DIR]
        [--fine-levels 0,1 [--same-tree]] [--image PHOTO] [--sizes 2048] [--rows "last 4"]

Datasets: synthetic RGB u8 images of 1024^2 and 2048^2 texels (smooth color waves plus
detail: fine noise over a disc and sharp stripes), encoded at ``target_ratio`` 6 (u8
coefficients, opponent color) with base levels ``0`` ("all levels"), ``h - 4`` ("last 4")
and ``h - 3`` ("last 3"): a sample evaluates ``h - b`` node levels.

Each cell: ``wt_sample`` (the finest level) on a full-screen quad of the dataset's size into
an RGBA32F target (filter nearest or linear compiled in), beside a plain fetch of an RGBA8
texture of the same size into the same target (nearest: ``texelFetch``; linear:
``texture()`` with GL_LINEAR, one hardware bilinear fetch). They run interleaved, so both
see the same machine load: ``frames`` rounds (after one warm-up round) of one ``wt_sample``
frame then 4 plain frames, each frame finished with ``glFinish``; samples per second =
pixels / median frame time. "Fetches per sample" = plain rate / ``wt_sample`` rate: how
many plain fetches one sample costs. The target is at most ``2 * (h - b) + 1`` (one
coefficient and one child fetch per evaluated level, plus the base texel), marked met or
missed. The paper's Table 1 (NVIDIA GeForce 6800, millions of texels per second) stands
beside ours; it has no linear "all levels" entry.

``--same-tree`` adds each count again at the first one's threshold in threshold mode (no
chroma cut): one tree for all of them in fewer bytes as the count grows, so the walks are
as deep and only the fetch differs; their ``relative_cost`` is against the first count's
same-tree cell.

``--fine-levels 0,1`` (format version 5): each (size, levels) cell is encoded once per
count of 4-bit fine levels at the same ``target_ratio`` (so the same GPU bytes), and their
``wt_sample`` frames run interleaved in the same rounds (one frame of each, then the plain
frames): the cost per sample of the fine-level fetch against the 8-bit path (fine levels
0, where the fine code is compiled out) on the same machine load; each cell records
``fine_levels`` and, beside the first count's cell, ``relative_cost`` (its rate / this
cell's rate). ``--image PHOTO``: the centre ``n x n`` crop of an 8-bit RGB photo instead
of the synthetic image; ``--sizes``, ``--rows``: a subset of the table.

``--quick``: 64^2 and 128^2, 2 frames, written to a temporary folder unless ``--out``.
Writes OUT/sampler.json and OUT/sampler.md (default OUT: benchmarks/results), naming the
machine and the GL renderer.
"""

from __future__ import annotations

import argparse
import datetime
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from wavetex.bench import probe
from wavetex.bench.harness import RESULTS, write_results
from wavetex.client.context import HeadlessContext
from wavetex.encoder.container import Container
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.errors import InputError
from wavetex.encoder.readers import read_dataset
from wavetex.encoder.vocabulary import FILTERS, Filter
from wavetex.shaders import quad_vertex_source

PLAIN_FRAMES = 4  # plain frames per wt_sample frame
ROWS = (("all levels", 0), ("last 4", 4), ("last 3", 3))  # evaluated levels (0: all)
# The paper's Table 1: millions of texels per second by dataset size.
PAPER = {
    ("all levels", "nearest"): {1024: 14.8, 2048: 12.4},
    ("last 4", "nearest"): {1024: 61.1, 2048: 61.0},
    ("last 4", "linear"): {1024: 6.91, 2048: 6.92},
    ("last 3", "nearest"): {1024: 72.2, 2048: 72.2},
    ("last 3", "linear"): {1024: 7.86, 2048: 7.84},
}
PLAIN_FRAGMENT = """
uniform sampler2D plain;
uniform vec2 size;
out vec4 color;
void main() {
#if LINEAR
    color = texture(plain, gl_FragCoord.xy / size);
#else
    color = texelFetch(plain, ivec2(gl_FragCoord.xy), 0);
#endif
}
"""


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def synthetic(n: int, seed: int = 0) -> NDArray[np.uint8]:
    """``(n, n, 3)`` uint8: smooth color waves, fine noise over a disc, sharp stripes."""
    rng = np.random.default_rng(seed)
    y, x = np.meshgrid(*[np.linspace(0, 1, n, dtype=np.float32)] * 2, indexing="ij")
    rgb = [0.5 + 0.35 * np.sin(7 * x + 3 * y + 2 * c) * np.cos(5 * y - 2 * c) for c in range(3)]
    image = np.stack(rgb, axis=-1)
    disc = (x - 0.35) ** 2 + (y - 0.6) ** 2 < 0.06
    image[disc] += 0.15 * rng.standard_normal((int(disc.sum()), 3), np.float32)
    image[(x > 0.7) & (np.floor(y * 64) % 2 == 0)] *= 0.5
    return np.clip(np.rint(image * 255), 0, 255).astype(np.uint8)


def rates(
    quad: Any, containers: list[Container], filter: Filter, frames: int
) -> tuple[list[float], float]:
    """Samples per second of ``wt_sample`` on each container (all ``n x n``, the datasets'
    size) and of the plain fetch: rounds of one ``wt_sample`` frame per container then
    ``PLAIN_FRAMES`` plain frames in one framebuffer (all see the same machine load), the
    first round a warm-up; medians."""
    n = containers[0].manifest.shape[0]
    wt: list[list[float]] = [[] for _ in containers]
    plain: list[float] = []
    fetch = Plain(quad, n, filter)
    renderers = [quad.QuadRenderer(c, filter) for c in containers]
    try:
        with quad.framebuffer((n, n)):
            for _ in range(frames + 1):
                for renderer, times in zip(renderers, wt, strict=True):
                    renderer.use((n, n))
                    times += quad.timed_draws(renderer.vao, 1)
                fetch.use()
                plain += quad.timed_draws(fetch.vao, PLAIN_FRAMES)
    finally:
        for renderer in renderers:
            renderer.close()
        fetch.close()
    return [n * n / statistics.median(t[1:]) for t in wt], n * n / statistics.median(
        plain[PLAIN_FRAMES:]
    )


class Plain:
    """An RGBA8 ``n x n`` texture and the plain-fetch program of one filter."""

    def __init__(self, quad: Any, n: int, filter: str) -> None:
        from OpenGL import GL

        self.gl, self.quad, self.n = GL, quad, n
        fragment = f"#version 330 core\n#define LINEAR {int(filter == 'linear')}\n{PLAIN_FRAGMENT}"
        self.program = quad.link_program(quad_vertex_source(), fragment)
        self.texture = int(GL.glGenTextures(1))
        GL.glBindTexture(GL.GL_TEXTURE_2D, self.texture)
        mode = GL.GL_LINEAR if filter == "linear" else GL.GL_NEAREST
        for name in (GL.GL_TEXTURE_MIN_FILTER, GL.GL_TEXTURE_MAG_FILTER):
            GL.glTexParameteri(GL.GL_TEXTURE_2D, name, mode)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAX_LEVEL, 0)
        texels = np.random.default_rng(1).integers(0, 256, (n, n, 4), np.uint8)
        GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
        GL.glTexImage2D(
            GL.GL_TEXTURE_2D,
            0,
            GL.GL_RGBA8,
            n,
            n,
            0,
            GL.GL_RGBA,
            GL.GL_UNSIGNED_BYTE,
            cast(Any, texels),
        )
        self.vao = int(GL.glGenVertexArrays(1))

    def use(self) -> None:
        GL = self.gl
        GL.glUseProgram(self.program)
        GL.glActiveTexture(GL.GL_TEXTURE0)
        GL.glBindTexture(GL.GL_TEXTURE_2D, self.texture)
        GL.glUniform1i(GL.glGetUniformLocation(self.program, "plain"), 0)
        GL.glUniform2f(GL.glGetUniformLocation(self.program, "size"), self.n, self.n)

    def close(self) -> None:
        GL = self.gl
        GL.glDeleteProgram(self.program)
        GL.glDeleteTextures(1, [self.texture])
        GL.glDeleteVertexArrays(1, [self.vao])


def photo_crop(path: Path, n: int) -> NDArray[np.uint8]:
    """The centre ``(n, n, 3)`` crop of an 8-bit RGB(A) photo (its first three channels)."""
    data = read_dataset(path).data
    if data.dtype != np.uint8 or data.ndim != 3 or data.shape[2] < 3:
        raise InputError(f"{path}: --image takes an 8-bit RGB photo")
    h, w = data.shape[:2]
    if min(h, w) < n:
        raise InputError(f"{path}: {h}x{w} is smaller than a {n}^2 crop")
    y, x = (h - n) // 2, (w - n) // 2
    return np.ascontiguousarray(data[y : y + n, x : x + n, :3])


def cells(
    quad: Any,
    sizes: tuple[int, ...],
    frames: int,
    fine: tuple[int, ...] = (0,),
    image: Path | None = None,
    rows: tuple[tuple[str, int], ...] = ROWS,
    same_tree: bool = False,
) -> list[dict[str, Any]]:
    """Every (size, row, filter) cell, measured, once per count of fine levels in ``fine``
    (their frames interleaved: :func:`rates`); ``same_tree``: also each count at the first
    one's threshold in threshold mode (one tree for all, fewer bytes as the count grows)."""
    out = []
    for n in sizes:
        data = synthetic(n) if image is None else photo_crop(image, n)
        for row, last in rows:
            h = int(np.ceil(np.log2(n)))
            b = 0 if last == 0 else h - last
            containers: list[Container] = []
            kinds: list[tuple[int, bool]] = []  # (fine levels, same tree as the first)
            for f, same in [(f, False) for f in fine] + [(f, True) for f in fine if same_tree]:
                start = time.perf_counter()
                options = EncodeOptions(target_ratio=6, base_levels=b, fine_levels=f)
                if same:  # the first one's threshold, no chroma cut: the same nodes for all
                    threshold = containers[0].manifest.selection["threshold"]
                    options = EncodeOptions(
                        threshold=threshold, quant="u8", base_levels=b, fine_levels=f
                    )
                containers.append(encode(data, options).container())
                kinds.append((f, same))
                log(
                    f"{n}^2 {row}: b={b}, fine levels {f}{' (same tree)' if same else ''},"
                    f" {containers[-1].manifest.node_count} nodes,"
                    f" encoded in {time.perf_counter() - start:.1f} s"
                )
            for filter in FILTERS:
                wts, plain = rates(quad, containers, filter, frames)
                evaluated = h - b
                target = 2 * evaluated + 1
                first = {same: wts[kinds.index((fine[0], same))] for _, same in kinds}
                for (f, same), container, wt in zip(kinds, containers, wts, strict=True):
                    m = container.manifest
                    out.append(
                        {
                            "size": n,
                            "row": row,
                            "base_levels": b,
                            "evaluated_levels": evaluated,
                            "filter": filter,
                            "wt_sample_per_s": wt,
                            "plain_per_s": plain,
                            "fetches_per_sample": plain / wt,
                            "target_fetches": target,
                            "met": plain / wt <= target,
                            "paper_mtexels_per_s": PAPER.get((row, filter), {}).get(n),
                            "gpu_bytes": m.stats.get("gpu_bytes"),
                            "psnr": m.stats.get("psnr"),
                            "nodes": m.node_count,
                            **(
                                {
                                    "fine_levels": f,
                                    "same_tree": same,
                                    "relative_cost": first[same] / wt,
                                }
                                if len(fine) > 1
                                else {}
                            ),
                        }
                    )
                    c = out[-1]
                    log(
                        f"  {filter} fine {f}{' same tree' if same else ''}: "
                        f"wt_sample {wt / 1e6:.3f} M/s "
                        f"({1e9 / wt:.0f} ns/sample), plain {plain / 1e6:.2f} M/s, "
                        f"{c['fetches_per_sample']:.1f} fetches/sample (target <= {target})"
                    )
    return out


def markdown(res: dict[str, Any]) -> str:
    meta = res["meta"]
    sizes = sorted({c["size"] for c in res["cells"]})
    by: dict[tuple[int, str, str], dict[str, Any]] = {}
    for c in res["cells"]:  # with several fine-level counts, the first one's
        by.setdefault((c["size"], c["row"], c["filter"]), c)
    lines = [
        "# Sampler benchmark (paper Table 1 layout)",
        "",
        f"- machine: {meta['machine']}",
        f"- renderer: {meta['renderer']} ({meta['gl_version']})",
        f"- mode: {meta['mode']}, median of {meta['frames']} frames, {meta['date']}",
        "- cells: wt_sample millions of samples/s (paper's GeForce 6800, millions of texels/s)",
        "",
        "| levels | " + " | ".join(f"{n}^2 {f}" for n in sizes for f in FILTERS) + " |",
        "|---|" + "---:|" * (len(sizes) * len(FILTERS)),
    ]
    for row in dict.fromkeys(c["row"] for c in res["cells"]):  # the rows measured
        cells_ = []
        for n in sizes:
            for f in FILTERS:
                c = by[(n, row, f)]
                paper = c["paper_mtexels_per_s"]
                cells_.append(
                    f"{c['wt_sample_per_s'] / 1e6:.2f} ({'-' if paper is None else paper})"
                )
        lines.append(f"| {row} | " + " | ".join(cells_) + " |")
    lines += [
        "",
        "## Against plain fetches on the same renderer",
        "",
        "| size | levels | b | evaluated | filter | wt_sample M/s | plain M/s "
        "| fetches/sample | target <= | met | paper M/s |",
        "|---:|---|---:|---:|---|---:|---:|---:|---:|---|---:|",
    ]
    for c in res["cells"]:
        paper = c["paper_mtexels_per_s"]
        lines.append(
            f"| {c['size']}^2 | {c['row']} | {c['base_levels']} | {c['evaluated_levels']} "
            f"| {c['filter']} | {c['wt_sample_per_s'] / 1e6:.2f} | {c['plain_per_s'] / 1e6:.1f} "
            f"| {c['fetches_per_sample']:.1f} | {c['target_fetches']} "
            f"| {'met' if c['met'] else 'missed'} | {'-' if paper is None else paper} |"
        )
    if any("fine_levels" in c for c in res["cells"]):
        lines += [
            "",
            "## 4-bit fine levels (format 5) against the 8-bit path, interleaved frames",
            "",
            "| size | levels | filter | fine levels | nodes | GPU bytes | PSNR | M samples/s "
            "| ns/sample | cost vs first |",
            "|---:|---|---|---|---:|---:|---:|---:|---:|---:|",
        ]
        for c in res["cells"]:
            psnr = "-" if c["psnr"] is None else f"{c['psnr']:.2f}"
            fine = f"{c['fine_levels']}{' (same tree)' if c['same_tree'] else ''}"
            lines.append(
                f"| {c['size']}^2 | {c['row']} | {c['filter']} | {fine} | {c['nodes']} "
                f"| {c['gpu_bytes']} | {psnr} | {c['wt_sample_per_s'] / 1e6:.3f} "
                f"| {1e9 / c['wt_sample_per_s']:.0f} | {c['relative_cost']:.3f} |"
            )
    met = sum(c["met"] for c in res["cells"])
    lines += [
        "",
        f"Target (at most 2 x evaluated levels + 1 plain fetches per sample): met in {met} of "
        f"{len(res['cells'])} cells. Plain linear is one hardware bilinear fetch; wt_sample "
        "linear walks the tree for each of its 4 texels.",
    ]
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="64^2 and 128^2, 2 frames")
    p.add_argument("--frames", type=int, help="timed frames per cell (default 5; quick 2)")
    p.add_argument("--out", type=Path, help="output folder (default benchmarks/results)")
    p.add_argument(
        "--fine-levels",
        default="0",
        help="comma-separated counts of 4-bit fine levels, measured side by side (default 0)",
    )
    p.add_argument(
        "--same-tree",
        action="store_true",
        help="also each fine count at the first count's threshold (one tree, fewer bytes)",
    )
    p.add_argument("--image", type=Path, help="an 8-bit RGB photo: its centre crops")
    p.add_argument("--sizes", help="comma-separated sizes (default 1024,2048; quick 64,128)")
    p.add_argument("--rows", help="comma-separated rows of the table (default all)")
    args = p.parse_args()
    try:
        sizes: tuple[int, ...] = (64, 128) if args.quick else (1024, 2048)
        if args.sizes:
            sizes = tuple(int(v) for v in args.sizes.split(","))
        fine = tuple(int(v) for v in args.fine_levels.split(","))
    except ValueError:
        p.error("--sizes and --fine-levels take comma-separated integers")
    rows: tuple[tuple[str, int], ...] = ROWS
    if args.rows:
        wanted = [v.strip() for v in args.rows.split(",")]
        rows = tuple(r for r in ROWS if r[0] in wanted)
        if len(rows) != len(wanted):
            p.error(f"--rows: expected some of {', '.join(r for r, _ in ROWS)}")
    frames = args.frames or (2 if args.quick else 5)
    out = args.out or (Path(tempfile.mkdtemp()) if args.quick else RESULTS)
    context = HeadlessContext()  # before OpenGL loads
    try:
        from OpenGL import GL

        import wavetex.client.quad as quad

        meta = {
            "mode": "quick" if args.quick else "full",
            "frames": frames,
            "machine": probe.machine(),
            "renderer": GL.glGetString(GL.GL_RENDERER).decode(),
            "gl_version": GL.glGetString(GL.GL_VERSION).decode(),
            "date": datetime.date.today().isoformat(),
        }
        log(f"{meta['renderer']}: sizes {sizes}, {frames} frames")
        if args.image is not None:
            meta["image"] = str(args.image)
        res = {
            "meta": meta,
            "cells": cells(quad, sizes, frames, fine, args.image, rows, args.same_tree),
        }
    except InputError as exc:
        log(f"wavetex.bench.sampler: {exc}")
        return 2
    finally:
        context.close()
    text = markdown(res)
    write_results(out, "sampler", res, text)
    print(text)
    log(f"wrote {out / 'sampler.md'} and sampler.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
