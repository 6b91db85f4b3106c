"""Sampler benchmark in the layout of the paper's Table 1: ``wt_sample`` throughput against
plain texture fetches, measured side by side on the same renderer.

    .venv/bin/python -m wavetex.bench.sampler [--quick] [--frames N] [--out DIR]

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


def rates(quad: Any, container: Container, filter: Filter, frames: int) -> tuple[float, float]:
    """Samples per second of ``wt_sample`` and of the plain fetch, ``n x n`` (the dataset's
    size): rounds of one ``wt_sample`` frame then ``PLAIN_FRAMES`` plain frames in one
    framebuffer (both see the same machine load), the first round a warm-up; medians."""
    n = container.manifest.shape[0]
    wt: list[float] = []
    plain: list[float] = []
    fetch = Plain(quad, n, filter)
    with quad.QuadRenderer(container, filter) as renderer, quad.framebuffer((n, n)):
        for _ in range(frames + 1):
            renderer.use((n, n))
            wt += quad.timed_draws(renderer.vao, 1)
            fetch.use()
            plain += quad.timed_draws(fetch.vao, PLAIN_FRAMES)
    fetch.close()
    return n * n / statistics.median(wt[1:]), n * n / statistics.median(plain[PLAIN_FRAMES:])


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


def cells(quad: Any, sizes: tuple[int, ...], frames: int) -> list[dict[str, Any]]:
    """Every (size, row, filter) cell, measured."""
    out = []
    for n in sizes:
        data = synthetic(n)
        for row, last in ROWS:
            h = int(np.ceil(np.log2(n)))
            b = 0 if last == 0 else h - last
            start = time.perf_counter()
            container = encode(data, EncodeOptions(target_ratio=6, base_levels=b)).container()
            m = container.manifest
            log(f"{n}^2 {row}: b={b}, encoded in {time.perf_counter() - start:.1f} s")
            for filter in FILTERS:
                wt, plain = rates(quad, container, filter, frames)
                evaluated = h - b
                target = 2 * evaluated + 1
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
                    }
                )
                c = out[-1]
                log(
                    f"  {filter}: wt_sample {wt / 1e6:.2f} M/s, plain {plain / 1e6:.2f} M/s, "
                    f"{c['fetches_per_sample']:.1f} fetches/sample (target <= {target})"
                )
    return out


def markdown(res: dict[str, Any]) -> str:
    meta = res["meta"]
    sizes = sorted({c["size"] for c in res["cells"]})
    by = {(c["size"], c["row"], c["filter"]): c for c in res["cells"]}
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
    for row, _ in ROWS:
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
    args = p.parse_args()
    sizes = (64, 128) if args.quick else (1024, 2048)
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
        res = {"meta": meta, "cells": cells(quad, sizes, frames)}
    finally:
        context.close()
    text = markdown(res)
    write_results(out, "sampler", res, text)
    print(text)
    log(f"wrote {out / 'sampler.md'} and sampler.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
