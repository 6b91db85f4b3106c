"""The defaults, proved by pictures: every dataset encoded with no options and losslessly,
both rendered at the default views, the default render compared with the lossless one.

    .venv/bin/python -m wavetex.bench.defaults [--quick] [--data DIR] [--out DIR]
        [--images DIR] [--materials N]

For every dataset of ../shared/data (aerial/*.JPG, hdr/*.exr, dem/*.hgt, volume/*, every
material of brdf/merl_nbrdf.zip and ``analytic:ward``), as ``wavetex encode`` reads it:

1. encode with no options (the defaults) and with ``lossless`` (``encode_dataset`` of the
   reader's dataset, as the command does);
2. render both as ``wavetex render`` does by default (:func:`render`: the command's main
   in-process for the quad, the scene function it calls for the scenes): the ``quad``
   view with no size (the whole dataset at the finest level; 3D/4D: the slice at 0.5 of
   the leading axes), and the kind's default scene at its default size (:data:`SCENE`:
   photos and HDR have only the quad; DEM ``terrain`` with no ``--dem``; volumes
   ``volume``; BRDFs ``brdf``);
3. compare each default render with the lossless one on the 8-bit sRGB RGB of the PNGs
   (:func:`compare`): SSIM (``skimage.metrics.structural_similarity`` on Rec.601 luma,
   ``data_range`` 255, its default 7x7 window) and the mean FLIP error
   (``flip_evaluator.evaluate``, LDR, the lossless render as the reference; a frame
   larger than 2048^2, i.e. a whole photo, by its centre 2048^2); a dataset passes when
   every SSIM is >= :data:`SSIM_PASS`.

Writes ``OUT/defaults.json`` and ``.md`` (machine, commit, date, total time, one row per
dataset, a summary per kind) and, for one dataset of each kind (:data:`THUMBNAILS`),
``IMAGES/<kind>.png``: default | lossless | 4x the absolute difference, side by side.
``--keep-renders DIR`` keeps the renders and rows (:mod:`wavetex.bench.brdf` reuses the
BRDFs'). ``--quick``: one small crop of each kind (synthetic data without
../shared/data), the scenes at 160x120, written as ``defaults_quick``; images under
``OUT/images``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import sys
import tempfile
import time
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.bench import harness, probe
from wavetex.bench.datasets import DEFAULT_DATA, present, smooth_noise
from wavetex.encoder.readers import Dataset

FOLDERS = (  # (folder of ../shared/data, files, kind) of the images and volumes
    ("aerial", "*.JPG", "photo"),
    ("hdr", "*.exr", "hdr"),
    ("dem", "*.hgt", "dem"),
    ("volume", "*", "volume"),
)
KINDS = ("photo", "hdr", "dem", "volume", "brdf", "ward")
SCENE: dict[str, str | None] = {  # the kind's default scene (None: the quad is its scene)
    "photo": None,
    "hdr": None,
    "dem": "terrain",
    "volume": "volume",
    "brdf": "brdf",
    "ward": "brdf",
}
THUMBNAILS = {  # the dataset of each kind shown side by side (else the kind's first)
    "photo": "aerial/IMG_2168.JPG",
    "hdr": "hdr/Tiles_GoldenGate.exr",
    "dem": "dem/N37W118.hgt",
    "volume": "volume/MNI152_2009_template.nii.gz",
    "brdf": "merl/alum-bronze",
    "ward": "analytic:ward",
}
SSIM_PASS = 0.98
LUMA = (0.299, 0.587, 0.114)  # Rec.601
THUMB_SIZE = (480, 360)  # larger renders show their centre at 1:1 (width, height)
DIFF_GAIN = 4
FLAT_SPREAD = 0.05  # a lossless render whose luma spread (1-99%) is below this is flagged flat
FLIP_SIDE = 2048  # FLIP (30 s for a 16-megapixel photo here) sees at most the centre 2048^2
QUICK_SCENE_SIZE = (160, 120)  # --quick: the scenes smaller than their default 640x480
STATS_KEYS = (  # what the row keeps of the default encode's stats (those present)
    "ratio", "psnr", "metric", "peak", "rms", "max_abs_error", "median_rel_error",
    "rms_rel_error", "gpu_bytes", "source_bytes", "bits_per_texel", "encode_seconds", "note",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Case:
    """A dataset to measure: ``load()`` reads it (late: a hundred BRDF tables)."""

    name: str
    kind: str
    load: Callable[[], Dataset]
    note: str = ""


# --- the datasets -----------------------------------------------------------------------------


def _reader(source: str) -> Callable[[], Dataset]:
    def load() -> Dataset:
        from wavetex.encoder.readers import read_dataset

        return read_dataset(source)

    return load


def _cropped(source: str, shape: tuple[int, ...]) -> Callable[[], Dataset]:
    """The centre ``shape`` of the dataset ``source`` (its metadata kept)."""

    def load() -> Dataset:
        ds = _reader(source)()
        crop = tuple(
            slice((n - min(n, s)) // 2, (n - min(n, s)) // 2 + min(n, s))
            for n, s in zip(ds.data.shape, shape, strict=False)
        )
        return dataclasses.replace(ds, data=np.ascontiguousarray(ds.data[crop]))

    return load


def materials(zip_path: Path) -> list[str]:
    """The material names of a neural BRDF zip (its ``NAME.h5`` members), sorted."""
    with zipfile.ZipFile(zip_path) as z:
        return sorted({PurePosixPath(n).stem for n in z.namelist() if n.endswith(".h5")})


def full_cases(data: Path, max_materials: int | None = None) -> list[Case]:
    """Every dataset of ``data`` (module docstring), in folder order."""
    out = []
    for folder, pattern, kind in FOLDERS:
        for path in sorted((data / folder).glob(pattern)):
            if path.is_file():
                out.append(Case(f"{folder}/{path.name}", kind, _reader(str(path))))
    for z in sorted((data / "brdf").glob("*.zip")):
        names = materials(z)[:max_materials]
        out += [Case(f"merl/{m}", "brdf", _reader(f"{z}#{m}"), "neural MERL fit") for m in names]
    out.append(Case("analytic:ward", "ward", _reader("analytic:ward"), "analytic Ward, 32^4"))
    return out


def _synthetic(name: str, data: NDArray, kind: Any, axes: tuple[str, ...]) -> Dataset:
    channels = ("R", "G", "B")[: data.shape[-1]] if data.shape[-1] == 3 else ("value",)
    return Dataset(data=data, kind=kind, name=name, axes=axes, channel_names=channels, extra={})


def synthetic_cases() -> list[Case]:
    """Without ../shared/data: a smooth-noise photo, DEM (int16 metres) and volume, and
    the analytic Ward table at 16^4."""

    def photo() -> Dataset:
        return _synthetic("noise-photo", smooth_noise((128, 128), 3), "image", ("y", "x"))

    def dem() -> Dataset:
        z = (smooth_noise((128, 128), 1, seed=1).astype(np.int16) * 8 + 600).astype(np.int16)
        return _synthetic("noise-dem", z, "image", ("y", "x"))

    def volume() -> Dataset:
        v = smooth_noise((32, 32, 32), 1, seed=2)
        return _synthetic("noise-volume", v, "volume", ("z", "y", "x"))

    return [
        Case("synthetic photo 128^2", "photo", photo, "smooth noise"),
        Case("synthetic DEM 128^2", "dem", dem, "smooth noise, int16"),
        Case("synthetic volume 32^3", "volume", volume, "smooth noise"),
        Case("analytic:ward:16", "ward", _reader("analytic:ward:16"), "analytic Ward, 16^4"),
    ]


def quick_cases(data: Path | None) -> list[Case]:
    """One small crop of each kind of ``data``; :func:`synthetic_cases` without it."""
    if data is None:
        return synthetic_cases()
    first = {
        "photo": sorted((data / "aerial").glob("*.JPG"))[0],
        "hdr": sorted((data / "hdr").glob("*.exr"))[0],
        "dem": sorted((data / "dem").glob("*.hgt"))[0],
        "volume": sorted((data / "volume").glob("*.gz"))[0],
    }
    crops = {"photo": (256, 256), "hdr": (128, 128), "dem": (256, 256), "volume": (32, 32, 32)}
    out = []
    for kind, path in first.items():
        crop = crops[kind]
        label = "x".join(map(str, crop))
        out.append(Case(f"{path.parent.name}/{path.name} {label}", kind,
                        _cropped(str(path), crop), f"centre {label} crop"))  # fmt: skip
    out.append(Case("analytic:ward:16", "ward", _reader("analytic:ward:16"), "analytic Ward, 16^4"))
    return out


# --- rendering and comparing ------------------------------------------------------------------


def render(
    wct: Path, png: Path, scene: str | None = None, size: tuple[int, int] | None = None
) -> tuple[NDArray[np.uint8], dict]:
    """The picture ``wavetex render WCT -o PNG [--scene SCENE]`` makes with no other flags
    (with ``size``: ``--width W --height H``), as ``(H, W, C)`` uint8, and a record
    (``drawn``, ``ms_per_frame``), written to ``png`` too. The quad: the command's main
    in-process (``--frames 1 --json``), the PNG read back. A scene:
    :func:`wavetex.client.scenes.render`, which the command calls with the flags given
    (here none), drawing the frame once (``frames=0``: the command draws at least two);
    tests/bench/test_defaults.py holds the two paths to the same pixels. Raises
    RuntimeError with the command's message when the quad fails."""
    if scene is not None:
        return _render_scene(wct, png, scene, size)
    from wavetex.client.cli import render_main

    argv = [str(wct), "-o", str(png), "--frames", "1", "--json"]
    argv += ["--width", str(size[0]), "--height", str(size[1])] if size else []
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = render_main(argv)
    if rc:
        raise RuntimeError(f"render quad: {err.getvalue().strip()}")
    return read_png(png), json.loads(out.getvalue().strip().splitlines()[-1])


def _render_scene(
    wct: Path, png: Path, scene: str, size: tuple[int, int] | None
) -> tuple[NDArray[np.uint8], dict]:
    import wavetex.client  # noqa: F401  (EGL before any OpenGL import)
    from wavetex.client.scenes import SceneArgs
    from wavetex.client.scenes import render as render_scene
    from wavetex.encoder.container import Container
    from wavetex.encoder.output import write_image

    args = (
        SceneArgs(frames=0) if size is None else SceneArgs(frames=0, width=size[0], height=size[1])
    )
    container = Container.open(wct)
    try:
        pixels, stats = render_scene(scene, container, args)
    finally:
        close = getattr(container, "close", None)
        if callable(close):
            close()
    write_image(str(png), pixels)
    drawn = f"level {stats['level']}/{container.manifest.levels} {stats.get('filter', '')}"
    return pixels, {"drawn": drawn.rstrip(), "ms_per_frame": stats["ms_per_frame"]}


def read_png(path: Path) -> NDArray[np.uint8]:
    """``(H, W, C)`` uint8 of an 8-bit image file (row 0 = top)."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"{path}: {oiio.geterror()}")
    try:
        pixels = inp.read_image(oiio.UINT8)
    finally:
        inp.close()
    return np.asarray(pixels, np.uint8).reshape(inp.spec().height, inp.spec().width, -1)


def rgb(pixels: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The colour of an 8-bit render ``(H, W, C)``: RGB of RGB(A), gray of gray(+alpha)
    repeated; alpha is left out (every scene draws it opaque)."""
    if pixels.shape[-1] >= 3:
        return np.ascontiguousarray(pixels[..., :3])
    return np.repeat(pixels[..., :1], 3, axis=-1)


def luma(pixels: NDArray[np.uint8]) -> NDArray[np.float64]:
    """Rec.601 luma ``(H, W)`` float64 in 0..255 of an 8-bit render."""
    return rgb(pixels).astype(np.float64) @ np.asarray(LUMA)


def compare(test: NDArray[np.uint8], reference: NDArray[np.uint8]) -> dict[str, float]:
    """``ssim`` (luma, data_range 255, skimage's default window) and ``flip`` (mean FLIP
    error, LDR, ``reference`` as the reference; of the centre ``FLIP_SIDE``^2 pixels of a
    larger render) of two 8-bit renders of one size."""
    import flip_evaluator  # type: ignore[import-untyped]
    from skimage.metrics import structural_similarity

    if test.shape[:2] != reference.shape[:2]:
        raise ValueError(f"renders of different sizes: {test.shape} and {reference.shape}")
    a, b = luma(test), luma(reference)
    win = min(7, *a.shape) // 2 * 2 + 1 if min(a.shape) < 7 else 7
    ssim = float(structural_similarity(a, b, data_range=255, win_size=win))
    t, r = (np.ascontiguousarray(centre(rgb(x)), np.float32) / 255 for x in (test, reference))
    flip = float(flip_evaluator.evaluate(r, t, "LDR", applyMagma=False)[1])
    return {"ssim": ssim, "flip": flip}


def centre(pixels: NDArray[np.uint8], side: int = FLIP_SIDE) -> NDArray[np.uint8]:
    """The centre ``side`` x ``side`` pixels of a larger render (FLIP's part of a photo)."""
    y0, x0 = (max(0, (n - side) // 2) for n in pixels.shape[:2])
    return pixels[y0 : y0 + side, x0 : x0 + side]


def spread(pixels: NDArray[np.uint8]) -> float:
    """The 1-99 percentile spread of a render's luma, 0..1: near 0 for a blank (e.g. black)
    picture, which any encode matches; :data:`FLAT_SPREAD` flags it in the table."""
    p1, p99 = np.percentile(luma(pixels), (1, 99))
    return float(p99 - p1) / 255


def difference(test: NDArray[np.uint8], reference: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """``DIFF_GAIN`` times the absolute RGB difference, clipped: ``(H, W, 3)`` uint8."""
    d = np.abs(rgb(test).astype(np.int16) - rgb(reference).astype(np.int16)) * DIFF_GAIN
    return np.minimum(d, 255).astype(np.uint8)


def thumbnail_strip(test: NDArray[np.uint8], reference: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """default | lossless | difference, side by side with 4 px gaps, ``(H, W, 3)`` uint8;
    a render larger than :data:`THUMB_SIZE` shows its centre at 1:1."""
    w, h = THUMB_SIZE
    panels = []
    for p in (rgb(test), rgb(reference), difference(test, reference)):
        y0, x0 = max(0, (p.shape[0] - h) // 2), max(0, (p.shape[1] - w) // 2)
        panels.append(p[y0 : y0 + h, x0 : x0 + w])
    ph = max(p.shape[0] for p in panels)
    gap = np.full((ph, 4, 3), 255, np.uint8)
    row: list[NDArray[np.uint8]] = []
    for p in panels:
        padded = np.zeros((ph, p.shape[1], 3), np.uint8)
        padded[: p.shape[0]] = p
        row += [padded, gap]
    return np.concatenate(row[:-1], axis=1)


# --- one dataset ------------------------------------------------------------------------------


def slug(name: str) -> str:
    """A dataset's name as a file name: ``merl/alum-bronze`` -> ``merl-alum-bronze``."""
    return "".join(c if c.isalnum() else "-" for c in name)


def encode_both(
    ds: Dataset, work: Path, slug: str, options: dict[str, Any] | None = None
) -> tuple[dict[str, Any], dict[str, Path]]:
    """Encode ``ds`` with ``options`` (default: none, the defaults) and losslessly into
    ``work``: (the row's encode facts, {"default": path, "lossless": path})."""
    from wavetex.encoder.encoding import EncodeOptions, encode_dataset

    facts: dict[str, Any] = {}
    paths = {}
    for which, opts in (("default", options or {}), ("lossless", {"lossless": True})):
        started = time.perf_counter()
        encoded = encode_dataset(ds, EncodeOptions(**opts))
        seconds = time.perf_counter() - started
        paths[which] = work / f"{slug}-{which}.wct"
        encoded.write(str(paths[which]))
        m = encoded.manifest
        stats = m.stats
        if which == "default":
            facts.update({k: stats[k] for k in STATS_KEYS if k in stats})
            facts.update(
                encode_wall_seconds=seconds,
                transform=getattr(m, "transform", None),
                nodata=getattr(m, "nodata", None),
                quant=m.quant,
                node_count=m.node_count,
                options=opts,
            )
        else:
            facts.update(lossless_ratio=stats.get("ratio"), lossless_seconds=seconds)
    return facts, paths


def measure_case(
    case: Case,
    work: Path,
    options: dict[str, Any] | None = None,
    keep: bool = False,
    scene_size: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """The row of ``case`` (module docstring); ``options`` replace the defaults (tests);
    with ``keep`` the row carries the renders (``"renders"``: view -> (default, lossless));
    ``scene_size`` (width, height) replaces the scenes' default 640x480 (--quick)."""
    started = time.perf_counter()
    ds = case.load()
    row: dict[str, Any] = {
        "dataset": case.name,
        "kind": case.kind,
        "note": case.note,
        "shape": list(ds.data.shape[:-1]),
        "channels": int(ds.data.shape[-1]),
        "dtype": ds.data.dtype.name,
    }
    name = slug(case.name)
    facts, paths = encode_both(ds, work, name, options)
    del ds
    row.update(facts)
    renders: dict[str, tuple[NDArray[np.uint8], NDArray[np.uint8]]] = {}
    views = ["quad"] + ([s] if (s := SCENE[case.kind]) else [])
    for view in views:
        scene = None if view == "quad" else view
        size = scene_size if scene else None
        test, record = render(paths["default"], work / f"{name}-{view}-default.png", scene, size)
        ref, _ = render(paths["lossless"], work / f"{name}-{view}-lossless.png", scene, size)
        row[view] = {
            **compare(test, ref),
            "spread": spread(ref),
            "size": [int(test.shape[1]), int(test.shape[0])],
            "drawn": record.get("drawn"),
            "ms_per_frame": record.get("ms_per_frame"),
        }
        renders[view] = (test, ref)
    for p in paths.values():
        p.unlink(missing_ok=True)
    row["scene"] = views[-1]
    row["ssim_min"] = min(row[v]["ssim"] for v in views)
    row["pass"] = row["ssim_min"] >= SSIM_PASS
    row["seconds"] = time.perf_counter() - started
    (work / f"{name}.json").write_text(json.dumps(row, default=str))
    if keep:
        row["renders"] = renders
    return row


# --- the report -------------------------------------------------------------------------------


def summarize(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per kind (in :data:`KINDS` order): datasets, passed, min SSIM (over every view),
    mean FLIP (over every view), the default ratio's range, failures."""
    out = []
    for kind in KINDS:
        ok = [r for r in rows if r["kind"] == kind and "error" not in r]
        failed = [r for r in rows if r["kind"] == kind and "error" in r]
        if not ok and not failed:
            continue
        flips = [r[v]["flip"] for r in ok for v in dict.fromkeys(("quad", r["scene"]))]
        ratios = [r["ratio"] for r in ok if r.get("ratio") is not None]
        flat = sorted({v for r in ok for v in ("quad", r["scene"]) if _flat(r[v])})
        out.append({
            "kind": kind,
            "datasets": len(ok) + len(failed),
            "passed": sum(bool(r["pass"]) for r in ok),
            "failed_to_run": len(failed),
            "ssim_min": min((r["ssim_min"] for r in ok), default=None),
            "flip_mean": float(np.mean(flips)) if flips else None,
            "ratio_min": min(ratios, default=None),
            "ratio_max": max(ratios, default=None),
            "flat_views": flat,
            "flat_count": sum(_flat(r[v]) for r in ok for v in dict.fromkeys(("quad", r["scene"]))),
        })  # fmt: skip
    return out


def _flat(view: dict[str, Any]) -> bool:
    return view.get("spread", 1.0) < FLAT_SPREAD


def _ssim(view: dict[str, Any]) -> str:
    return f"{view['ssim']:.4f}" + (" (flat)" if _flat(view) else "")


def _f(value: Any, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def _psnr(r: dict[str, Any]) -> str:
    return "exact" if r.get("psnr") is None else f"{r['psnr']:.2f}"


def summary_table(summary: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "| kind | datasets | pass (SSIM >= 0.98) | min SSIM | mean FLIP | default ratio "
        "| flat renders |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        failed = f" ({s['failed_to_run']} failed to run)" if s["failed_to_run"] else ""
        flat = f"{s['flat_count']} ({', '.join(s['flat_views'])})" if s.get("flat_count") else "0"
        lines.append(
            f"| {s['kind']} | {s['datasets']} | {s['passed']}/{s['datasets']}{failed} "
            f"| {_f(s['ssim_min'], '.4f')} | {_f(s['flip_mean'], '.4f')} "
            f"| {_f(s['ratio_min'], '.3g')} - {_f(s['ratio_max'], '.3g')} | {flat} |"
        )
    return lines


def rows_table(rows: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "| dataset | kind | shape x C | ratio | PSNR dB | metric | encode s | quad SSIM "
        "| quad FLIP | scene | scene SSIM | scene FLIP | pass |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        shape = f"{'x'.join(map(str, r['shape']))} x{r['channels']}"
        if "error" in r:
            lines.append(f"| {r['dataset']} | {r['kind']} | {shape} | FAILED: {r['error']} "
                         "|||||||||")  # fmt: skip
            continue
        q, s = r["quad"], r.get(r["scene"]) if r["scene"] != "quad" else None
        scene = f"{r['scene']} | {_ssim(s)} | {s['flip']:.4f}" if s else "(quad) | - | -"
        lines.append(
            f"| {r['dataset']} | {r['kind']} | {shape} | {_f(r.get('ratio'), '.2f')} "
            f"| {_psnr(r)} | {r.get('metric') or '-'} | {r['encode_wall_seconds']:.2f} "
            f"| {_ssim(q)} | {q['flip']:.4f} | {scene} | {'yes' if r['pass'] else '**NO**'} |"
        )
    return lines


def markdown(record: dict[str, Any]) -> str:
    meta = record["meta"]
    quick = meta["mode"] == "quick"
    lines = [
        "# The defaults against lossless, as rendered" + (" (quick)" if quick else ""),
        "",
        f"Machine: {meta['machine']}; GL: {meta.get('gl_renderer')}. "
        f"Commit: {meta['commit']}. Date: {meta['date']} UTC. "
        f"Total time: {meta['wall_seconds']:.0f} s ({len(record['rows'])} datasets). "
        f"Regenerate: `.venv/bin/python -m wavetex.bench.defaults{' --quick' if quick else ''}`.",
        "",
        "Each dataset is encoded with no options and with `--lossless`, and both are rendered "
        "by `wavetex render` with its defaults: the quad (no size: the whole dataset at the "
        "finest level; 3D/4D the slice at 0.5 of the leading axes) and the kind's default "
        f"scene at {meta['scene_size']} (DEM: `--scene terrain`, volumes `--scene volume`, BRDFs "
        "`--scene brdf`; photos and HDR: the quad is their scene). SSIM: scikit-image on "
        "Rec.601 luma of the 8-bit renders, data_range 255; FLIP: mean error of "
        "flip-evaluator (LDR, the lossless render as reference; 0 = identical; of a whole "
        "photo its centre 2048^2). Pass: every "
        f"view's SSIM >= {SSIM_PASS}; (flat): the lossless render's luma spread (1-99%) is "
        f"below {FLAT_SPREAD} of the range, a blank picture that any encode matches. Ratio, "
        "PSNR and metric: the default encode's own report (`wavetex info`). Method: "
        "docs/accuracy.md.",
        "",
        "## Summary per kind",
        "",
        *summary_table(record["summary"]),
        "",
        "## Every dataset",
        "",
        *rows_table(record["rows"]),
        "",
    ]
    return "\n".join(lines)


# --- the run ----------------------------------------------------------------------------------


def run(
    cases: Sequence[Case],
    work: Path,
    images: Path | None,
    scene_size: tuple[int, int] | None = None,
) -> list[dict[str, Any]]:
    """Measure every case (a failure becomes a row with ``error``), writing the thumbnail
    of each kind's chosen dataset to ``images``."""
    from wavetex.encoder.output import write_image

    wanted = {c.kind: c.name for c in reversed(cases)}  # the kind's first, or THUMBNAILS'
    wanted.update({c.kind: c.name for c in cases if THUMBNAILS.get(c.kind) == c.name})
    rows = []
    for i, case in enumerate(cases):
        harness.log(f"defaults: [{i + 1}/{len(cases)}] {case.name}")
        try:
            row = measure_case(case, work, keep=images is not None, scene_size=scene_size)
        except Exception as exc:  # one dataset's failure is a row of the table
            harness.log(f"  FAILED: {type(exc).__name__}: {exc}")
            error = f"{type(exc).__name__}: {exc}"
            rows.append({"dataset": case.name, "kind": case.kind, "note": case.note,
                         "shape": [], "channels": 0, "error": error})  # fmt: skip
            continue
        renders = row.pop("renders", {})
        views = " ".join(f"{v} SSIM {row[v]['ssim']:.4f} FLIP {row[v]['flip']:.4f}"
                         for v in dict.fromkeys(("quad", row["scene"])))  # fmt: skip
        harness.log(f"  ratio {_f(row.get('ratio'), '.2f')} PSNR {_psnr(row)} {views} "
                    f"({row['seconds']:.1f} s)")  # fmt: skip
        if images is not None and wanted.get(case.kind) == case.name:
            images.mkdir(parents=True, exist_ok=True)
            for view, (test, ref) in renders.items():
                name = case.kind if view == row["scene"] else f"{case.kind}-{view}"
                write_image(str(images / f"{name}.png"), thumbnail_strip(test, ref))
            row["thumbnail"] = case.kind
        rows.append(row)
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one small crop of each kind")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    p.add_argument("--out", type=Path, default=harness.RESULTS, help="where the tables go")
    p.add_argument("--images", type=Path, help="thumbnails (default docs/images/defaults; "
                   "quick: OUT/images)")  # fmt: skip
    p.add_argument("--materials", type=int, help="the first N BRDF materials only")
    p.add_argument("--keep-renders", type=Path, metavar="DIR", help="keep every render's PNG "
                   "and row there (NAME-VIEW-default.png, ...-lossless.png, NAME.json), e.g. "
                   "for python -m wavetex.bench.brdf --renders DIR")  # fmt: skip
    args = p.parse_args(argv)
    data = args.data if present(args.data) else None
    if not args.quick and data is None:
        p.error(f"{args.data}: no shared data (use --quick for synthetic data)")
    images = args.images or (
        args.out / "images" if args.quick else probe.CHECKOUT / "docs" / "images" / "defaults"
    )
    commit = probe.commit()  # the code the run imports, at its start
    renderer = probe.egl_renderer()
    started = time.perf_counter()
    cases = quick_cases(data) if args.quick else full_cases(data, args.materials)  # type: ignore[arg-type]
    size = QUICK_SCENE_SIZE if args.quick else None
    if args.keep_renders:
        args.keep_renders.mkdir(parents=True, exist_ok=True)
        rows = run(cases, args.keep_renders, images, size)
    else:
        with tempfile.TemporaryDirectory(prefix="wavetex-defaults-") as tmp:
            rows = run(cases, Path(tmp), images, size)
    record: dict[str, Any] = {
        "meta": harness.rendered_meta(
            args.quick,
            data,
            commit,
            renderer,
            started,
            ssim_pass=SSIM_PASS,
            scene_size="x".join(map(str, QUICK_SCENE_SIZE)) if args.quick else "640x480",
            images=str(images),
        ),
        "summary": summarize(rows),
        "rows": rows,
    }
    name = "defaults_quick" if args.quick else "defaults"
    harness.write_results(args.out, name, record, markdown(record))
    harness.log(f"wrote {args.out / name}.json and .md")
    print("\n".join(summary_table(record["summary"])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
