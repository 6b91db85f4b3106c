"""BRDF quality where it is seen: the brdf scene of the default encode, and of a rank-k
SVD in the log domain at equal bytes, against the scene of the lossless table.

    .venv/bin/python -m wavetex.bench.brdf [--quick] [--data DIR] [--out DIR]
        [--materials N] [--factors float16|float32]

For every material of ../shared/data/brdf/merl_nbrdf.zip (neural MERL fits on the MERL
grid, 90 x 90 x 180 x RGB) and the analytic Ward table (32^4 x RGB):

- **wavetex**: the table encoded with no options (the defaults) and losslessly;
- **SVD**: per channel a rank-k factorization of the log-domain table ``asinh(x / s)``
  (``s`` the default encode's own transform scale; rows = the first two table axes,
  columns = the rest: :func:`wavetex.bench.baselines.svd_factors`), the factors stored as
  ``--factors`` (float16 by default, as a GPU texture would hold them), ``k`` the largest
  rank whose factor bytes fit the default encode's GPU bytes; its reconstruction
  ``s sinh(...)``, clamped at 0 (a BRDF is not negative), encoded losslessly so that the
  same scene renders it;
- each rendered by ``wavetex render --scene brdf`` (640x480, the default camera, exposure
  and sRGB transfer; :func:`wavetex.bench.defaults.render`) and compared in image space
  with the lossless table's render: PSNR of the 8-bit sRGB RGB over the sphere's pixels
  (:func:`sphere_mask`: the floor and background are drawn without the table), SSIM
  (scikit-image, Rec.601 luma of the whole frame, data_range 255) and mean FLIP; and in
  table space: PSNR of the log-domain table (asinh with the same ``s``, peak = its range).

``--renders DIR`` (a ``wavetex.bench.defaults --keep-renders DIR`` run of the same
commit) reuses its default and lossless renders and the default encode's facts, so only
the SVD is computed here. Writes ``OUT/brdf.json`` and ``.md`` (machine, commit, date,
total time, one row per material, where each method wins), after every table (so that a
run cut short leaves its table so far; ``--resume`` keeps those rows). ``--quick``: the analytic
Ward table at 16^4 only, written as ``brdf_quick``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.bench import baselines, harness, probe
from wavetex.bench.datasets import DEFAULT_DATA, present
from wavetex.bench.defaults import compare, materials, read_png, render, slug
from wavetex.encoder.readers import Dataset

# the brdf scene's default view (wavetex.client.scenes: the sphere of radius 1 at the
# origin, seen from this camera); the mask test holds the two to each other
CAMERA_EYE = (0.0, -4.0, 1.3)
CAMERA_TARGET = (0.0, 0.0, -0.1)
SIZE = (640, 480)
FACTORS = {"float16": np.float16, "float32": np.float32}


def sphere_mask(
    width: int = SIZE[0], height: int = SIZE[1], radius: float = 1.02
) -> NDArray[np.bool_]:
    """``(height, width)``: the pixels (row 0 = top) whose centre ray from the brdf scene's
    default camera hits the sphere of ``radius`` at the origin, i.e. that show the table
    (the unit sphere, widened by 2% for the multisampled rim's blended pixels)."""
    from wavetex.client.scenes import Camera

    camera = Camera(eye=CAMERA_EYE, target=CAMERA_TARGET)
    proj = camera.pyrender_camera(width / height).get_projection_matrix(width, height)
    pose = camera.pose()
    x = (np.arange(width) + 0.5) / width * 2 - 1
    y = 1 - (np.arange(height) + 0.5) / height * 2
    xx, yy = np.meshgrid(x / proj[0, 0], y / proj[1, 1])
    d = np.stack([xx, yy, -np.ones_like(xx)], axis=-1) @ pose[:3, :3].T
    o = pose[:3, 3]
    b = d @ o
    disc = b * b - (d * d).sum(-1) * (o @ o - radius * radius)
    return np.asarray(disc > 0)


def psnr(test: NDArray[np.uint8], reference: NDArray[np.uint8], mask: NDArray[np.bool_]) -> float:
    """PSNR (dB, peak 255) of the RGB of two 8-bit renders over ``mask``; inf when equal."""
    d = test[..., :3][mask].astype(np.float64) - reference[..., :3][mask].astype(np.float64)
    mse = float(np.mean(d * d))
    return math.inf if mse == 0 else 10 * math.log10(255.0**2 / mse)


def coded_psnr(test: NDArray, source: NDArray, scale: float) -> float:
    """PSNR (dB) of ``test`` against ``source`` in the log domain ``asinh(x / scale)``,
    the peak the coded source's range."""
    from wavetex.encoder.transform import forward

    t = {"type": "asinh", "scale": scale}
    a, b = forward(source, t).astype(np.float64), forward(test, t).astype(np.float64)
    rms = float(np.sqrt(np.mean((a - b) ** 2)))
    peak = float(a.max() - a.min()) or 1.0
    return math.inf if rms == 0 else 20 * math.log10(peak / rms)


def _reused(renders: Path | None, name: str, wait: float = 0.0) -> dict[str, Any] | None:
    """A :mod:`wavetex.bench.defaults` row of ``name`` kept in ``renders`` with its brdf
    scene's default and lossless PNGs (waiting up to ``wait`` seconds for a run still
    writing them), or None."""
    if renders is None:
        return None
    base = renders / slug(name)
    files = [
        Path(f"{base}-brdf-default.png"),
        Path(f"{base}-brdf-lossless.png"),
        Path(f"{base}.json"),  # written last
    ]
    deadline = time.perf_counter() + wait
    while not files[-1].exists() and time.perf_counter() < deadline:
        time.sleep(2.0)
    if not all(f.exists() for f in files):
        return None
    row: dict[str, Any] = json.loads(files[-1].read_text())
    if row.get("brdf", {}).get("size") != list(SIZE):  # e.g. a --quick run's small scenes
        return None
    return {**row, "pngs": files[:2]}


def measure(
    ds: Dataset,
    name: str,
    work: Path,
    factors_dtype: Any,
    renders: Path | None = None,
    wait: float = 0.0,
) -> dict[str, Any]:
    """The row of one table (module docstring); the default and lossless renders and the
    default encode's facts come from a defaults run's ``renders`` folder where it has them."""
    from wavetex.encoder.encoding import EncodeOptions, encode_dataset
    from wavetex.encoder.transform import default_scale

    started = time.perf_counter()
    paths: dict[str, Path] = {}
    images: dict[str, NDArray[np.uint8]] = {}
    facts = _reused(renders, name, wait)
    if facts is None:
        default = encode_dataset(ds, EncodeOptions())
        lossless = encode_dataset(ds, EncodeOptions(lossless=True))
        m = default.manifest
        facts = {**m.stats, "transform": getattr(m, "transform", None)}
        for key, encoded in (("default", default), ("lossless", lossless)):
            paths[key] = work / f"{key}.wct"
            encoded.write(str(paths[key]))
        del default, lossless
    else:
        images = {
            k: read_png(p) for k, p in zip(("default", "lossless"), facts["pngs"], strict=True)
        }
    transform = facts.get("transform") or {"type": "none"}
    scale = float(transform["scale"]) if transform["type"] == "asinh" else default_scale(ds.data)
    budget = int(facts["gpu_bytes"])

    t = time.perf_counter()
    factors = baselines.svd_factors(ds.data, scale)
    per_rank = baselines.svd_rank_bytes(factors, factors_dtype)
    full_rank = min(factors[0][0].shape[1], factors[0][1].shape[1])
    rank = max(1, min(budget // per_rank, full_rank))
    rec = baselines.svd_reconstruct(factors, rank, ds.data.shape[:-1], scale, factors_dtype)
    rec = np.maximum(rec, 0.0).astype(np.float32)
    svd_seconds = time.perf_counter() - t
    paths["svd"] = work / "svd.wct"
    encode_dataset(dataclasses.replace(ds, data=rec), EncodeOptions(lossless=True)).write(
        str(paths["svd"])
    )
    images.update({k: render(p, work / f"{k}.png", "brdf")[0] for k, p in paths.items()})
    ref = images["lossless"]
    mask = sphere_mask(ref.shape[1], ref.shape[0])
    log_domain = facts.get("metric") == "psnr-log-domain"
    row: dict[str, Any] = {
        "material": name,
        "shape": list(ds.data.shape[:-1]),
        "scale": scale,
        "transform": transform,
        "default_ratio": facts.get("ratio"),
        "default_psnr": facts.get("psnr"),
        "metric": facts.get("metric"),
        "gpu_bytes": budget,
        "svd_rank": int(rank),
        "svd_full_rank": int(full_rank),
        "svd_bytes": int(rank * per_rank),
        "svd_factors": np.dtype(factors_dtype).name,
        "svd_seconds": svd_seconds,
        "renders_reused": bool(renders and not paths.keys() - {"svd"}),
        "outside_equal": bool(
            all((images[k][~mask] == ref[~mask]).all() for k in ("default", "svd"))
        ),
    }
    for key, image, table_psnr in (
        ("wavetex", images["default"], facts.get("psnr") if log_domain else None),
        ("svd", images["svd"], coded_psnr(rec, ds.data, scale)),
    ):
        row[key] = {**compare(image, ref), "psnr": psnr(image, ref, mask), "table_psnr": table_psnr}
    for p in paths.values():
        p.unlink(missing_ok=True)
    row["seconds"] = time.perf_counter() - started
    return row


def winner(row: dict[str, Any], margin: float = 0.5) -> str:
    """``wavetex``, ``SVD`` or ``tie`` by the image-space PSNR (within ``margin`` dB: tie)."""
    w, s = row["wavetex"]["psnr"], row["svd"]["psnr"]
    if math.isinf(w) and math.isinf(s) or abs(w - s) <= margin:
        return "tie"
    return "wavetex" if w > s else "SVD"


def _db(v: float | None) -> str:
    if v is None:
        return "-"
    return "exact" if math.isinf(v) else f"{v:.1f}"


def markdown(record: dict[str, Any]) -> str:
    meta, rows = record["meta"], record["rows"]
    quick = meta["mode"] == "quick"
    ok = [r for r in rows if "error" not in r]
    wins = {k: [r for r in ok if winner(r) == k] for k in ("wavetex", "SVD", "tie")}
    lines = [
        "# BRDFs: the default encode and a log-domain SVD at equal bytes, as rendered"
        + (" (quick)" if quick else ""),
        "",
        f"Machine: {meta['machine']}; GL: {meta.get('gl_renderer')}. "
        f"Commit: {meta['commit']}. Date: {meta['date']} UTC. "
        f"Total time: {meta['wall_seconds']:.0f} s ({len(rows)} tables"
        f"{'' if meta.get('complete', True) else ' so far: the run is not complete'}"
        f"{', resumed' if meta.get('resumed') else ''}). Regenerate: "
        f"`.venv/bin/python -m wavetex.bench.brdf{' --quick' if quick else ''}`."
        + (
            f" Default and lossless renders: {meta['renders_from']}."
            if meta.get("renders_from")
            else ""
        ),
        "",
        "Each table is encoded with no options (wavetex) and as a rank-k SVD per channel of "
        "its log-domain table asinh(x / s) (s = the default encode's scale; rows = the first "
        f"two table axes; factors in {meta['factors']}; k the largest rank whose factors fit "
        "the default's GPU bytes), and both are rendered by `wavetex render --scene brdf` "
        "(640x480) against the render of the lossless table. Image PSNR: 8-bit sRGB RGB over "
        "the sphere's pixels (the tone-mapped picture); SSIM: luma of the frame; FLIP: mean "
        "error; table PSNR: the log domain, peak = its range. Method: docs/accuracy.md.",
        "",
        f"Image PSNR wins (margin 0.5 dB): wavetex {len(wins['wavetex'])}, SVD "
        f"{len(wins['SVD'])}, tie {len(wins['tie'])} of {len(ok)}.",
        "",
        *record.get("findings", []),
        "",
        "| material | ratio | GPU bytes | SVD rank | wavetex PSNR | SVD PSNR | wavetex SSIM "
        "| SVD SSIM | wavetex FLIP | SVD FLIP | table PSNR wavetex / SVD | wins |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['material']} | FAILED: {r['error']} |||||||||||")
            continue
        w, s = r["wavetex"], r["svd"]
        lines.append(
            f"| {r['material']} | {r['default_ratio']:.1f} | {r['gpu_bytes']} "
            f"| {r['svd_rank']}/{r['svd_full_rank']} | {_db(w['psnr'])} | {_db(s['psnr'])} "
            f"| {w['ssim']:.4f} | {s['ssim']:.4f} | {w['flip']:.4f} | {s['flip']:.4f} "
            f"| {_db(w['table_psnr'])} / {_db(s['table_psnr'])} | {winner(r)} |"
        )
    return "\n".join(lines) + "\n"


def findings(rows: Sequence[dict[str, Any]]) -> list[str]:
    """One paragraph: where each method wins, by how much, on which materials."""
    ok = [r for r in rows if "error" not in r]
    if not ok:
        return []
    d = np.array([r["wavetex"]["psnr"] - r["svd"]["psnr"] for r in ok if winner(r) != "tie"])
    by = sorted(ok, key=lambda r: r["wavetex"]["psnr"] - r["svd"]["psnr"])
    svd_best = [f"{r['material']} ({r['svd']['psnr'] - r['wavetex']['psnr']:+.1f} dB)"
                for r in by[:5] if winner(r) == "SVD"]  # fmt: skip
    wt_best = [f"{r['material']} ({r['wavetex']['psnr'] - r['svd']['psnr']:+.1f} dB)"
               for r in by[::-1][:5] if winner(r) == "wavetex"]  # fmt: skip
    ssim_w = min(r["wavetex"]["ssim"] for r in ok)
    ssim_s = min(r["svd"]["ssim"] for r in ok)
    text = (
        f"Findings: wavetex's image PSNR minus SVD's ranges from {d.min():+.1f} to "
        f"{d.max():+.1f} dB (median {np.median(d):+.1f}) where they differ; min SSIM "
        f"against lossless: wavetex {ssim_w:.4f}, SVD {ssim_s:.4f}. "
        if d.size
        else f"Findings: min SSIM wavetex {ssim_w:.4f}, SVD {ssim_s:.4f}. "
    )
    if wt_best:
        text += f"wavetex leads most on {', '.join(wt_best)}. "
    if svd_best:
        text += f"SVD leads most on {', '.join(svd_best)}."
    return [text.strip(), *by_ratio(ok)]


RATIO_BANDS = ((0.0, 12.0), (12.0, 25.0), (25.0, math.inf))  # of the default encode


def by_ratio(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Where each wins, by the default encode's ratio (how much the default keeps: a
    glossy table keeps many bytes, a smooth diffuse one few), and in the table itself."""
    lines = []
    for lo, hi in RATIO_BANDS:
        band = [r for r in rows if lo <= (r["default_ratio"] or 0) < hi]
        if not band:
            continue
        d = np.array([r["wavetex"]["psnr"] - r["svd"]["psnr"] for r in band])
        ranks = [r["svd_rank"] for r in band]
        wins = [winner(r) for r in band]
        name = f"ratio {lo:g}-{hi:g}" if math.isfinite(hi) else f"ratio >= {lo:g}"
        lines.append(
            f"- Default {name}: {len(band)} tables, SVD rank {min(ranks)}-{max(ranks)}; image "
            f"PSNR wavetex - SVD median {np.median(d):+.1f} dB; wins wavetex "
            f"{wins.count('wavetex')}, SVD {wins.count('SVD')}, tie {wins.count('tie')}."
        )
    tw = [r["wavetex"]["table_psnr"] for r in rows if r["wavetex"]["table_psnr"] is not None]
    ts = [r["svd"]["table_psnr"] for r in rows]
    ahead = sum(
        1
        for r in rows
        if r["wavetex"]["table_psnr"] is not None
        and r["svd"]["table_psnr"] > r["wavetex"]["table_psnr"]
    )
    if tw:
        lines.append(
            f"- In the table's log domain (every direction, not only those the scene shows): "
            f"wavetex {min(tw):.1f}-{max(tw):.1f} dB, SVD {min(ts):.1f}-{max(ts):.1f} dB; "
            f"SVD ahead on {ahead} of {len(rows)}."
        )
    return ["", *lines] if lines else []


def main(argv: Sequence[str] | None = None) -> int:
    from wavetex.encoder.readers import read_dataset

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="the analytic Ward table at 16^4 only")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    p.add_argument("--out", type=Path, default=harness.RESULTS, help="where the tables go")
    p.add_argument("--materials", type=int, help="the first N MERL materials only")
    p.add_argument("--factors", choices=sorted(FACTORS), default="float16")
    p.add_argument("--renders", type=Path, metavar="DIR", help="a defaults run's "
                   "--keep-renders folder: its BRDF renders and rows are reused")  # fmt: skip
    p.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                   help="wait for each material's renders (a defaults run writes)")  # fmt: skip
    p.add_argument("--resume", action="store_true", help="keep the rows of OUT/brdf.json")
    args = p.parse_args(argv)
    data = args.data if present(args.data) else None
    sources = [("analytic:ward:16", "analytic:ward:16")] if args.quick else []
    if not args.quick:
        for z in sorted((data / "brdf").glob("*.zip")) if data else []:
            sources += [(f"merl/{m}", f"{z}#{m}") for m in materials(z)[: args.materials]]
        sources.append(("analytic:ward", "analytic:ward"))
    commit = probe.commit()  # the code the run imports, at its start
    renderer = probe.egl_renderer()
    started = time.perf_counter()
    out_name = "brdf_quick" if args.quick else "brdf"
    done: dict[str, dict[str, Any]] = {}
    previous = args.out / f"{out_name}.json"
    if args.resume and previous.exists():
        done = {
            r["material"]: r for r in json.loads(previous.read_text())["rows"] if "error" not in r
        }
    rows: list[dict[str, Any]] = []

    def write(complete: bool) -> None:
        record: dict[str, Any] = {
            "meta": harness.rendered_meta(
                args.quick,
                data,
                commit,
                renderer,
                started,
                factors=args.factors,
                tables=len(sources),
                complete=complete,
                resumed=len(done),
                renders_from=str(args.renders) if args.renders else None,
            ),
            "rows": rows,
            "findings": findings(rows),
        }
        harness.write_results(args.out, out_name, record, markdown(record))

    with tempfile.TemporaryDirectory(prefix="wavetex-brdf-") as tmp:
        for i, (name, source) in enumerate(sources):
            if name in done:
                rows.append(done[name])
                continue
            harness.log(f"brdf: [{i + 1}/{len(sources)}] {name}")
            try:
                ds = read_dataset(source)
                dtype = FACTORS[args.factors]
                row = measure(ds, name, Path(tmp), dtype, args.renders, args.wait)
            except Exception as exc:  # one table's failure is a row of the table
                harness.log(f"  FAILED: {type(exc).__name__}: {exc}")
                rows.append({"material": name, "error": f"{type(exc).__name__}: {exc}"})
                continue
            w, s = row["wavetex"], row["svd"]
            harness.log(
                f"  ratio {row['default_ratio']:.1f}, rank {row['svd_rank']}: PSNR "
                f"{_db(w['psnr'])} / {_db(s['psnr'])} dB, SSIM {w['ssim']:.4f} / {s['ssim']:.4f}"
                f" ({row['seconds']:.1f} s)"
            )
            rows.append(row)
            write(complete=False)  # a table so far, should the run be cut short
    write(complete=True)
    harness.log(f"wrote {args.out / out_name}.json and .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
