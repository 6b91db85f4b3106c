"""Time against error: encode seconds and decode samples per second, per threshold.

    .venv/bin/python -m wavetex.bench.speed --out DIR [--quick] [--data DIR] [--work DIR]

For each case and each ``threshold`` (``--threshold``: the selection a user sets by hand):
the encode (``encode()``, median of ``repeats`` runs; it includes the encoder's own error
measurement, a full decode), the PSNR, bits per texel, and the samples per second of the
three decoders on the same points, the pixel centres of a quad frame over the whole
dataset at its finest level (3D/4D: the slice through 0.5 of the leading axes): a
``VIEW`` (1024^2) frame nearest, a ``LINEAR_VIEW`` (512^2) frame linear; medians of 3:

- numpy: :func:`wavetex.encoder.decoder.sample` on a ``TreeReader`` (dequantized
  beforehand, its cost reported apart; the numba walk where numba is installed);
- onnx: :class:`wavetex.encoder.onnx_decoder.OnnxDecoder` (onnxruntime, CPU, a warm-up
  run first: the session build is not timed);
- GL: the quad renderer (:class:`wavetex.client.quad.QuadRenderer`) on EGL, one frame of
  the view = one sample per pixel, median of ``GL_FRAMES`` frames after one warm-up;
  its nearest frame is compared with numpy's values (``gl_max_diff``, data units).

Cases: the first photo (the same crop as the rate-distortion series), the brainmask
volume, the gold-metallic-paint BRDF (3D table), and the scale data: 512^3 uint8 and
16384^2 RGB smooth noise, and the photo mirror-tiled to 16384^2 (single encode runs; the
first threshold's 16384^2 containers stay in the work folder for the render and stream
series). ``--quick``: crops, 64^3 and 512^2, fewer thresholds, 128^2 views, single runs.
Writes OUT/speed.json.
"""

from __future__ import annotations

import functools
import gc
import sys
import time
from typing import Any

import numpy as np

from wavetex.bench import datasets as ds
from wavetex.bench import harness, probe
from wavetex.encoder.metrics import peak_value
from wavetex.encoder.vocabulary import FILTERS

VIEW = (1024, 1024)  # nearest; linear (2**n walks per sample): LINEAR_VIEW
LINEAR_VIEW = (512, 512)
GL_FRAMES = 5


def cases(data: Any, quick: bool) -> list[tuple[Any, list[float], int, str | None]]:
    """(item or its maker, thresholds, encode repeats, cache key of the first threshold's
    container)."""
    out: list[tuple[Any, list[float], int, str | None]] = []

    def relative(item: ds.Item, exponents: tuple[int, ...]) -> list[float]:
        peak = peak_value(item.meta.get("kind", "array"), item.data.dtype, item.data)
        return [float(f"{peak * 2.0**-k:.3g}") for k in exponents]

    if data:
        photo = ds.photos(data, quick)[:1]
        volume = [v for v in ds.volumes(data, quick) if "brainmask" in v.name][:1]
    else:
        photo, volume = [ds.synthetic((256,) * 2 if quick else (2048,) * 2, 3)], []
    brdf = ds.brdfs(data, quick)[:1]
    integer, floating = ((5, 3, 1), (8, 5, 2)) if quick else ((5, 4, 3, 2, 1), (8, 6, 5, 4, 2))
    for item in photo + volume:
        out.append((item, relative(item, integer), 1 if quick else 3, None))
    for item in brdf:
        out.append((item, relative(item, floating), 1 if quick else 3, None))
    s3 = ds.SCALE_QUICK_3D if quick else ds.SCALE_3D
    thresholds = [4.0, 64.0] if quick else [4.0, 16.0, 64.0]
    out.append((lambda: ds.synthetic(s3, 1, seed=1), thresholds, 1, None))
    for scale in ds.scales(data, quick):
        more = 16.0 if scale.threshold < 16.0 else 4 * scale.threshold
        out.append((scale.make, [scale.threshold, more], 1, scale.key))
    return out


def view_points(m: Any, size: tuple[int, int]) -> tuple[np.ndarray, tuple[float, ...]]:
    import wavetex.client.quad as quad

    leading = (0.5,) * max(m.dims - 2, 0)
    return quad.pixel_points(m.dims, size, leading).reshape(-1, m.dims), leading


def measure(item: ds.Item, threshold: float, repeats: int, work: Any, quick: bool,
            key: str | None) -> dict:  # fmt: skip
    import wavetex.client.quad as quad
    from wavetex.encoder.decoder import TreeReader, sample
    from wavetex.encoder.onnx_decoder import OnnxDecoder

    def encode() -> Any:
        return harness.encode_item(item, threshold=threshold)[0]

    encoded, encode_sec, encode_runs = harness.median_seconds(encode, repeats)
    m = encoded.manifest
    if key:  # reused by the render and stream sections
        container = harness.cached(work, key, functools.partial(lambda e: e, encoded))
    else:
        container = encoded.container()
    del encoded
    gc.collect()
    s = m.stats
    row: dict[str, Any] = {
        "dataset": item.name,
        "kind": item.kind,
        "shape": list(item.data.shape[:-1]),
        "threshold": threshold,
        "peak": peak_value(item.meta.get("kind", "array"), item.data.dtype, item.data),
        "encode_seconds": encode_sec,
        "encode_runs": encode_runs,
        "psnr": s["psnr"],
        "rms": s["rms"],
        "ratio": s["ratio"],
        "bits_per_texel": s["bits_per_texel"],
        "gpu_bytes": s["gpu_bytes"],
        "levels": m.levels,
        "base_levels": m.base_levels,
        "nodes": m.node_count,
    }
    sizes = {"nearest": (128, 128), "linear": (64, 64)} if quick else {
        "nearest": VIEW, "linear": LINEAR_VIEW}  # fmt: skip
    runs = 1 if quick else 3
    views = {f: view_points(m, size) for f, size in sizes.items()}
    leading = views["nearest"][1]
    row["points"] = {f: len(v[0]) for f, v in views.items()}
    t = time.perf_counter()
    reader = TreeReader(container)
    _ = reader.coeffs, reader.pointer, reader.base
    row["numpy_prepare_seconds"] = time.perf_counter() - t
    sample(reader, views["nearest"][0][:1000])  # numba compiles here
    onnx = OnnxDecoder(container)
    values = {}
    for filter in FILTERS:
        points, size = views[filter][0], sizes[filter]
        got, sec, _ = harness.median_seconds(
            functools.partial(sample, reader, points, filter=filter), runs
        )
        values[filter] = got
        row[f"numpy_{filter}_per_s"] = len(points) / sec
        onnx.sample(points[:1024], filter=filter)  # builds the session
        _, sec, _ = harness.median_seconds(
            functools.partial(onnx.sample, points, filter=filter), runs
        )
        row[f"onnx_{filter}_per_s"] = len(points) / sec
        with quad.QuadRenderer(container, filter) as renderer:
            frame = renderer.render(size, None, leading)
            if filter == "nearest":
                diff = np.abs(frame.reshape(-1, m.channels).astype(np.float64) - got)
                row["gl_max_diff"] = float(diff.max())
            frames = 2 if quick else GL_FRAMES
            times = renderer.frame_times(size, frames + 1, None, leading)[1:]
        row[f"gl_{filter}_per_s"] = len(points) / float(np.median(times))
    harness.log(
        f"  t={threshold:g}: {encode_sec:.2f} s encode, PSNR {s['psnr']}, ratio {s['ratio']:.1f}; "
        + ", ".join(f"{k[:-6]} {v / 1e6:.2f}" for k, v in row.items() if k.endswith("_per_s"))
        + " M/s"
    )
    return row


def main() -> int:
    args = harness.arguments(__doc__.splitlines()[0])
    from wavetex.client.context import HeadlessContext

    context = HeadlessContext()
    try:
        renderer = probe.gl_renderer()
        rows = []
        for item, thresholds, repeats, key in cases(args.data, args.quick):
            item = item() if callable(item) else item
            harness.log(f"speed: {item.name} {item.data.shape} thresholds {thresholds}")
            for i, t in enumerate(thresholds):
                rows.append(
                    measure(item, t, repeats, args.work, args.quick, key if i == 0 else None)
                )
            del item
            gc.collect()
    finally:
        context.close()
    res = {
        "meta": harness.meta(args.quick, args.data, gl_renderer=renderer, view=VIEW),
        "rows": rows,
        "notes": [
            "Encode: median of 3 runs for the photo, the volume and the BRDF, one run for the "
            "scale data; every encode includes the encoder's error measurement (a decode).",
            "Decoders: the same points for all three (a quad frame's pixel centres at the "
            "finest level), medians of 3 runs (GL: of 5 frames after a warm-up); GL samples per "
            "second = pixels / frame time.",
        ],
    }
    harness.finish(args.out, "speed", res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
