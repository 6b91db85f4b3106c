"""Encoder benchmark: wavetex against GPU block compression, downsampling, ZFP and pywavelets.

    .venv/bin/python -m wavetex.bench.encode [--quick] [--data DIR] [--out DIR] [--no-large]

Measured side by side in one run, on the same pixels, with one error function for every
method (the library's, :mod:`wavetex.encoder.metrics`, as for an image: PSNR = 20
log10(peak / rms); peak = the type maximum for 8/16-bit data spanning its type, max - min
otherwise, in data units; the error of each method is computed here from its decoded
array):

- Quality vs baselines, per dataset and setting: GPU bytes, bits per texel, ratio (source
  bytes / GPU bytes), PSNR, max error, encode seconds (one run) and peak memory (RSS added
  during the encode). Photos (../shared/data/aerial) and a synthetic image: wavetex
  (``target_ratio`` 3, 6, 12, 18, quant u8) against BC7 (8 bits/texel) and BC1 (4 bits/texel)
  (etcpak encodes, texture2ddecoder decodes) and against bilinear downsampling to the same
  bytes and back up. Volumes (../shared/data/volume) and a synthetic volume: wavetex at
  ratio 23 against ZFP fixed-rate (zfpy, its random-access mode, rate lowered until its
  bytes fit wavetex's) and trilinear downsampling at the same bytes.
- Speed: wavetex encode against ``pywt.wavedecn(x, "haar")`` + hard thresholding to the
  same count of kept coefficients, each case in a subprocess (peak RSS of that process,
  VmHWM reset after the input is made) against the float32 size of the input. The
  16384^2 cases (smooth noise; a photo mirror-tiled) need ~10+ GB and minutes: full mode
  only, ``--no-large`` skips them; they run once, the others give the median of 3 runs.
- Decoder: whole-image ``decode`` against ``pywt.waverecn`` (median of 3), and random-access
  ``sample`` throughput (nearest and linear) on a 14-level 2D RGB tree (a photo beside its
  mirror image, 3456x9216; in quick mode a 512^2 crop, fewer levels).

Downsampling baseline (:mod:`wavetex.bench.baselines`, own numpy code, not OpenImageIO):
box/area filter with exact fractional overlaps to the largest size whose texels (source
dtype) fit the wavetex bytes, rounded to the source dtype as a texture would store it, then
linear interpolation back up with texel-centre alignment and edge clamping (GL_LINEAR).
Texel bytes count 3 per RGB texel (no padding to RGBA), which favours the baseline.

``--quick`` uses crops (a 512^2 photo, 64^3 volumes) and small synthetic data, writes to a
temporary folder unless ``--out``, and finishes in seconds; the targets that name a size are
then reported as n/a. Without the shared data the script runs the synthetic cases only.
Writes OUT/encode.json and OUT/encode.md (default OUT: benchmarks/results).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.bench import probe
from wavetex.bench.baselines import (
    bc_decode,
    bc_encode,
    downsample,
    pywt_reconstruct,
    pywt_threshold,
    resize,
    zfp_decode,
    zfp_encode,
    zfp_rate,
)
from wavetex.bench.datasets import DEFAULT_DATA, fit, smooth_noise
from wavetex.bench.harness import (
    RESULTS,
    STARTED,
    errors,
    log,
    measure,
    proc_status,
    write_results,
)
from wavetex.encoder.decoder import TreeReader, decode, sample
from wavetex.encoder.encoding import Encoded, EncodeOptions, encode
from wavetex.encoder.readers import read_dataset
from wavetex.encoder.vocabulary import Filter, Kind, Quant

REPEATS = 3
MIB = 1 << 20
PHOTO_RATIOS = (3.0, 6.0, 12.0, 18.0)
VOLUME_RATIO = 23.0


def datasets(data: Path | None, quick: bool) -> tuple[list, list]:
    """(images, volumes), each a list of (name, array (*shape, C), synthetic)."""
    images = [
        ("synthetic smooth noise", smooth_noise((256, 256) if quick else (2048, 2048), 3), True)
    ]
    volumes = [
        (
            "synthetic smooth noise 3D",
            smooth_noise((32,) * 3 if quick else (128,) * 3, 1, seed=1),
            True,
        )
    ]
    if data is None:
        return images, volumes
    photos = sorted((data / "aerial").glob("*.JPG"))[: 1 if quick else None]
    for path in photos:
        a = read_dataset(str(path)).data
        a = fit(a, (512, 512)) if quick else a[: a.shape[0] // 4 * 4, : a.shape[1] // 4 * 4]
        images.append((f"aerial/{path.name}" + (" (512^2 crop)" if quick else ""), a, False))
    for path in sorted((data / "volume").glob("*")):
        a = read_dataset(str(path)).data
        volumes.append(
            (
                f"volume/{path.name}" + (" (64^3 crop)" if quick else ""),
                fit(a, (64,) * 3) if quick else a,
                False,
            )
        )
    return images, volumes


# --- methods ----------------------------------------------------------------------------------


def kept_values(enc: Encoded) -> int:
    """Coefficient values the tree stores (node coefficients per texture + base values)."""
    m = enc.manifest
    nodes = sum(m.nodes_through(t.levels) * t.components for t in m.coeff_textures)
    return int(nodes + enc.blobs["base"].size)


# --- sections ---------------------------------------------------------------------------------


def _row(
    name: str,
    a: NDArray,
    method: str,
    setting: str,
    ratio_for: float,
    nbytes: int,
    rec: NDArray,
    seconds: float,
    mem: dict,
    synthetic: bool,
    *,
    kind: Kind = "image",
    **extra: Any,
) -> dict:
    """One result row, its errors in the metric wavetex reports for ``kind``."""
    texels = math.prod(a.shape[:-1])
    return {
        "dataset": name,
        "synthetic": synthetic,
        "shape": list(a.shape[:-1]),
        "channels": a.shape[-1],
        "dtype": a.dtype.name,
        "method": method,
        "setting": setting,
        "target_ratio": ratio_for,
        "gpu_bytes": nbytes,
        "bits_per_texel": 8 * nbytes / texels,
        "ratio": a.nbytes / nbytes,
        **errors(a, rec, kind=kind),
        "encode_seconds": seconds,
        "peak_extra_mib": None if mem["extra"] is None else mem["extra"] / MIB,
        **extra,
    }


def _wavetex_row(
    name: str, a: NDArray, ratio: float, quant: Quant, synthetic: bool, kind: Kind = "image"
) -> dict:
    options = EncodeOptions(target_ratio=ratio, quant=quant)
    enc, sec, mem = measure(lambda: encode(a, options, kind=kind))
    s = enc.manifest.stats
    row = _row(
        name,
        a,
        "wavetex",
        f"ratio {ratio:g}, {quant}",
        ratio,
        s["gpu_bytes"],
        decode(enc.container()),
        sec,
        mem,
        synthetic,
        kind=kind,
        levels=enc.manifest.levels,
        base_levels=enc.manifest.base_levels,
    )
    row["psnr_agrees_with_stats"] = (
        s["psnr"] == row["psnr"]
        if s["psnr"] is None or row["psnr"] is None
        else abs(s["psnr"] - row["psnr"]) < 1e-6
    )
    return row


def _image_rows(name: str, a: NDArray, syn: bool) -> list[dict]:
    rows = []
    for ratio in PHOTO_RATIOS:
        wt = _wavetex_row(name, a, ratio, "u8", syn)
        small, sec, mem = measure(functools.partial(downsample, a, wt["gpu_bytes"]))
        rec = resize(small, a.shape[:-1], "linear")
        setting = f"area down to {small.shape[0]}x{small.shape[1]}, linear up"
        rows += [wt, _row(name, a, "bilinear", setting, ratio, small.nbytes, rec, sec, mem, syn)]
    for fmt, ratio in (("bc7", 3.0), ("bc1", 6.0)):
        blocks, sec, mem = measure(functools.partial(bc_encode, a, fmt))
        bc = bc_decode(blocks, fmt, *a.shape[:2])
        rows.append(
            _row(name, a, fmt.upper(), "etcpak default", ratio, len(blocks), bc, sec, mem, syn)
        )
    return rows


def _volume_rows(name: str, a: NDArray, syn: bool) -> list[dict]:
    """wavetex at ratio 23 (u8, f16), ZFP and trilinear at the bytes of the u8 result."""
    wt = _wavetex_row(name, a, VOLUME_RATIO, "u8", syn, "volume")
    rows = [wt, _wavetex_row(name, a, VOLUME_RATIO, "f16", syn, "volume")]
    budget = wt["gpu_bytes"]
    x = a[..., 0].astype(np.float32)
    nominal = 8 * a.dtype.itemsize / VOLUME_RATIO  # bits per voxel of the source dtype
    rate = zfp_rate(x, nominal, budget)
    (z,), sec, mem = measure(lambda: zfp_encode(x[..., None], rate=rate))
    rec = zfp_decode([z])
    setting = f"fixed rate {rate:.4f} bits/voxel (nominal {nominal:.4f})"
    rows.append(
        _row(name, a, "ZFP", setting, VOLUME_RATIO, len(z), rec, sec, mem, syn, kind="volume")
    )
    small, sec, mem = measure(lambda: downsample(a, budget))
    rec = resize(small, a.shape[:-1], "linear")
    setting = "area down to " + "x".join(map(str, small.shape[:-1])) + ", linear up"
    rows.append(
        _row(name, a, "trilinear", setting, VOLUME_RATIO, small.nbytes, rec, sec, mem, syn,
             kind="volume")
    )  # fmt: skip
    return rows


def quality(images: list, volumes: list) -> list[dict]:
    rows = []
    for name, a, syn in images:
        log(f"quality: {name} {a.shape}")
        rows += _image_rows(name, a, syn)
    for name, a, syn in volumes:
        log(f"quality: {name} {a.shape} {a.dtype}")
        rows += _volume_rows(name, a, syn)
    return rows


def make_input(spec: dict) -> NDArray:
    shape = tuple(spec["shape"])
    if spec["source"] == "photo":
        return fit(read_dataset(spec["path"]).data, shape)
    return smooth_noise(shape, spec["channels"])


def child(spec: dict) -> dict:
    """One speed case, in its own process: wavetex encode, then pywt + thresholding."""
    if spec.get("mem_cap"):
        resource.setrlimit(resource.RLIMIT_AS, (spec["mem_cap"], spec["mem_cap"]))
    t = time.perf_counter()
    a = make_input(spec)
    out: dict[str, Any] = {
        "input_seconds": time.perf_counter() - t,
        "shape": list(a.shape[:-1]),
        "channels": a.shape[-1],
        "dtype": a.dtype.name,
        "float32_bytes": a.size * 4,
    }
    opts = EncodeOptions(target_ratio=spec["ratio"], quant="u8")
    keep, levels = a.size // int(spec["ratio"]), None
    try:
        enc, sec, mem = measure(lambda: encode(a, opts), spec["repeats"])
        s = enc.manifest.stats
        keep, levels = kept_values(enc), enc.manifest.levels
        out["wavetex"] = {
            "seconds": sec,
            **mem,
            "ratio": s["ratio"],
            "psnr": s["psnr"],
            "levels": levels,
            "base_levels": enc.manifest.base_levels,
            "kept_values": keep,
        }
        del enc
    except MemoryError:
        out["wavetex"] = {
            "error": f"MemoryError at the address-space cap of {spec['mem_cap'] / 2**30:.1f} GiB",
            "peak": proc_status().get("VmHWM"),
        }
    levels = levels or max(math.ceil(math.log2(n)) for n in a.shape[:-1])
    try:
        (_, level), sec, mem = measure(lambda: pywt_threshold(a, levels, keep), spec["repeats"])
        out["pywt"] = {"seconds": sec, **mem, "levels": level, "kept_values": keep}
    except MemoryError:
        out["pywt"] = {
            "error": f"MemoryError at the address-space cap of {spec['mem_cap'] / 2**30:.1f} GiB",
            "peak": proc_status().get("VmHWM"),
        }
    return out


def _mem_available() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            return next(int(ln.split()[1]) * 1024 for ln in f if ln.startswith("MemAvailable"))
    except (OSError, StopIteration):
        return None


def _speed_cases(
    data: Path | None, quick: bool, large: bool
) -> list[tuple[str, dict[str, Any], int]]:
    """(name, input spec, runs) of each speed case."""
    photo = sorted((data / "aerial").glob("*.JPG"))[0] if data else None
    n = 512 if quick else 4096
    cases: list[tuple[str, dict[str, Any], int]] = [
        ("smooth noise 2D RGB", {"source": "smooth", "shape": [n, n], "channels": 3}, 3)
    ]
    if photo:
        shape = [512, 512] if quick else [3456, 4608]
        cases.append(
            (f"photo {photo.name}", {"source": "photo", "path": str(photo), "shape": shape}, 3)
        )
    v = 64 if quick else 512
    cases.append(
        (
            "smooth noise 3D uint8",
            {"source": "smooth", "shape": [v] * 3, "channels": 1},
            3 if quick else 1,
        )
    )
    if large and not quick:
        big = [16384, 16384]
        cases.append(("smooth noise 2D RGB", {"source": "smooth", "shape": big, "channels": 3}, 1))
        if photo:
            cases.append(
                (
                    f"photo {photo.name} mirror-tiled",
                    {"source": "photo", "path": str(photo), "shape": big},
                    1,
                )
            )
    return cases


def speed(data: Path | None, quick: bool, large: bool) -> list[dict]:
    """Each case of :func:`_speed_cases` in its own process (:func:`child`): two rows each."""
    cases = _speed_cases(data, quick, large)
    rows = []
    for name, spec, repeats in cases:
        cap = _mem_available()
        cap = cap and int(cap * 0.85)
        if cap and spec["shape"] == [16384, 16384]:  # 5x float32 + 1 GiB: fails 3x anyway
            cap = min(cap, 5 * math.prod(spec["shape"]) * 3 * 4 + (1 << 30))
        spec = {
            **spec,
            "ratio": 6.0,
            "repeats": repeats,
            "mem_cap": cap,
        }
        log(f"speed: {name} {spec['shape']} (subprocess, {repeats} run(s))")
        try:
            r = subprocess.run(
                [sys.executable, "-m", "wavetex.bench.encode", "--child", json.dumps(spec)],
                capture_output=True,
                text=True,
                timeout=120 if quick else 1500,
            )
            res: dict[str, Any] = (
                json.loads(r.stdout.strip().splitlines()[-1])
                if r.returncode == 0
                else {"error": f"exit {r.returncode}: {r.stderr.strip()[-500:]}"}
            )
        except subprocess.TimeoutExpired:
            res = {"error": "timed out"}
        f32 = res.get("float32_bytes", math.prod(spec["shape"]) * spec.get("channels", 3) * 4)
        for method in ("wavetex", "pywt"):
            m = res.get(method, {"error": res.get("error", "not run")})
            rows.append(
                {
                    "case": name,
                    "shape": spec["shape"],
                    "runs": repeats,
                    "method": "wavetex ratio 6 u8"
                    if method == "wavetex"
                    else "pywt haar + threshold",
                    "float32_mib": f32 / MIB,
                    "seconds": m.get("seconds"),
                    "error": m.get("error"),
                    "peak_mib": m["peak"] / MIB if m.get("peak") else None,
                    "peak_over_float32": m["peak"] / f32 if m.get("peak") else None,
                    "extra_mib": m["extra"] / MIB if m.get("extra") else None,
                    "levels": m.get("levels"),
                    "base_levels": m.get("base_levels"),
                    "ratio": m.get("ratio"),
                    "psnr": m.get("psnr"),
                    "kept_values": m.get("kept_values"),
                }
            )
        log(f"  {rows[-2]['seconds']} s, pywt {rows[-1]['seconds']} s {res.get('error', '')}")
    return rows


def decoder(data: Path | None, quick: bool) -> list[dict]:
    """Whole decode vs pywt.waverecn, and sample() throughput, on one 2D RGB tree."""
    photo = sorted((data / "aerial").glob("*.JPG"))[0] if data else None
    if quick:
        a = fit(read_dataset(str(photo)).data, (512, 512)) if photo else smooth_noise((512,) * 2, 3)
        name, points = ("photo 512^2 crop" if photo else "smooth noise 512^2"), 250_000
    elif photo:
        p = read_dataset(str(photo)).data
        a, name, points = (
            np.ascontiguousarray(np.concatenate([p, p[:, ::-1]], 1)),
            f"{photo.name} beside its mirror image",
            10_000_000,
        )
    else:
        a, name, points = smooth_noise((3456, 9216), 3), "smooth noise", 10_000_000
    log(f"decoder: {name} {a.shape}")
    enc = encode(a, EncodeOptions(target_ratio=6.0, quant="u8"))
    m = enc.manifest
    c = enc.container()
    info = {
        "case": name,
        "shape": list(a.shape[:-1]),
        "levels": m.levels,
        "base_levels": m.base_levels,
        "runs": REPEATS,
    }
    rec, dec_s, _ = measure(lambda: decode(c), REPEATS)
    coeffs, level = pywt_threshold(a, m.levels, kept_values(enc))
    prec, rec_s, _ = measure(lambda: pywt_reconstruct(coeffs, a.shape), REPEATS)
    rows = [
        {**info, "op": "wavetex decode()", "seconds": dec_s, "psnr": errors(a, rec, 255.0)["psnr"]},
        {
            **info,
            "op": f"pywt.waverecn (haar, {level} levels, same kept count)",
            "seconds": rec_s,
            "psnr": errors(a, prec, 255.0)["psnr"],
        },
    ]
    reader = TreeReader(c)
    _ = reader.coeffs, reader.pointer, reader.base  # dequantized once, as a shader's upload
    rng = np.random.default_rng(7)
    check = rng.integers(0, a.shape[:2], size=(1000, 2))
    got = sample(reader, (check + 0.5) / a.shape[:2])
    rows[0]["sample_matches_decode"] = bool(np.allclose(got, rec[tuple(check.T)], atol=1e-3))
    views: tuple[tuple[Filter, int], ...] = (("nearest", points), ("linear", points // 4))
    for filt, count in views:
        pts = rng.random((count, 2))
        _, sec, _ = measure(functools.partial(sample, reader, pts, filter=filt), REPEATS)
        rows.append(
            {
                **info,
                "op": f"sample() {filt}, {count} random points",
                "seconds": sec,
                "points": count,
                "samples_per_s": count / sec,
            }
        )
    return rows


# --- targets and report -----------------------------------------------------------------------


def _gaps(rows: list, ratio: float, other: str, quant: str = "u8") -> list[tuple[str, float]]:
    """(dataset, wavetex PSNR - other PSNR) over real datasets at ``ratio``."""
    by = {
        (r["dataset"], r["method"], r["target_ratio"], r["setting"].split(", ")[-1]): r
        for r in rows
    }
    out = []
    for (ds, method, rt, q), r in by.items():
        if method == "wavetex" and rt == ratio and q == quant and not r["synthetic"]:
            o = next(v for k, v in by.items() if k[:3] == (ds, other, ratio))
            out.append((ds, (r["psnr"] or math.inf) - (o["psnr"] or math.inf)))
    return out


def targets(res: dict, quick: bool) -> list[dict]:
    """One entry per target: text, measured, margin (in ``unit``), status, and its line."""
    out: list[dict] = []
    _quality_targets(out, res["quality"], quick)
    _speed_targets(out, res["speed"], quick)
    _decoder_targets(out, res["decoder"], quick)
    return out


def _add(out: list[dict], text: str, measured: str, margin: float | None, unit: str,
         na: str | None) -> None:  # fmt: skip
    """Append the target ``text``: met or missed by ``margin``, n/a, or only reported."""
    if na:
        status = f"n/a ({na})"
    elif margin is None:
        status = "reported"
    elif margin == -math.inf:
        status = "MISSED (did not finish)"
    else:
        status = f"{'met' if margin >= 0 else 'MISSED'} by {abs(margin):.3g} {unit}"
    line = f"target: {text} measured: {measured} {status}"
    out.append({"target": text, "measured": measured, "margin": margin, "unit": unit,
                "status": status, "line": line})  # fmt: skip


def _listed(g: list[tuple[str, float]]) -> str:
    return ", ".join(f"{d.split('/')[-1]} {v:+.2f} dB" for d, v in g)


def _quality_targets(out: list[dict], q: list[dict], quick: bool) -> None:
    crop = "quick mode: crops" if quick else None
    if g := _gaps(q, 6.0, "BC1"):
        _add(
            out,
            "PSNR above BC1 at 4 bits/texel (ratio 6) on every photo",
            _listed(g),
            min(v for _, v in g),
            "dB",
            crop,
        )
    for ratio in (12.0, 18.0):
        if g := _gaps(q, ratio, "bilinear"):
            mean, low = statistics.mean(v for _, v in g), min(v for _, v in g)
            _add(
                out,
                f"ratio {ratio:g}: mean >= +3 dB over bilinear at the same bytes, never below",
                f"mean {mean:+.2f} dB, min {low:+.2f} dB ({_listed(g)})",
                min(mean - 3, low),
                "dB",
                crop,
            )
    if g := _gaps(q, VOLUME_RATIO, "ZFP"):
        _add(
            out,
            "every volume at ratio 23: >= +4 dB over ZFP fixed-rate at the same bytes",
            _listed(g),
            min(v for _, v in g) - 4,
            "dB",
            crop,
        )
    if g := _gaps(q, 3.0, "BC7"):
        _add(
            out,
            "gap to BC7 at 8 bits/texel (ratio 3)",
            f"{_listed(g)}; mean {statistics.mean(v for _, v in g):+.2f} dB",
            None,
            "dB",
            crop,
        )


def _speed_targets(out: list[dict], sp: list[dict], quick: bool) -> None:
    quick_na = "quick mode: small sizes" if quick else None
    for r in sp[0::2]:
        size = "x".join(map(str, r["shape"]))
        na = quick_na or (None if r["shape"] in ([16384] * 2, [512] * 3) else "not a target size")
        limit = 30.0 if len(r["shape"]) == 2 else 10.0
        done = r["seconds"] is not None
        _add(
            out,
            f"{r['case']} {size} encodes in <= {limit:g} s",
            f"{r['seconds']:.2f} s" if done else f"failed: {r['error']}",
            limit - r["seconds"] if done else -math.inf,
            "s",
            na,
        )
        if len(r["shape"]) == 2 and r["peak_over_float32"] is not None:
            _add(
                out,
                f"{r['case']} {size} peak RSS <= 3x the float32 input",
                f"{r['peak_over_float32']:.2f}x ({r['peak_mib']:.0f} MiB"
                f"{'' if done else ', at the failure'})",
                3 - r["peak_over_float32"] if done else -math.inf,
                "x",
                na,
            )
    pairs = [
        (a, b)
        for a, b in zip(sp[0::2], sp[1::2], strict=True)
        if a["seconds"] is not None and b["seconds"] is not None
    ]
    if pairs:
        _add(
            out,
            "encode faster than pywt haar + thresholding on the same input, every case",
            ", ".join(
                f"{a['case']} {'x'.join(map(str, a['shape']))}: {a['seconds']:.2f} vs "
                f"{b['seconds']:.2f} s"
                for a, b in pairs
            ),
            100 * min(b["seconds"] / a["seconds"] - 1 for a, b in pairs),
            "% (pywt time / wavetex time - 1)",
            quick_na,
        )


def _decoder_targets(out: list[dict], dec: list[dict], quick: bool) -> None:
    quick_na = "quick mode: small sizes" if quick else None
    _add(
        out,
        "whole-image decode at least as fast as pywt.waverecn",
        f"{dec[0]['seconds']:.3f} vs {dec[1]['seconds']:.3f} s",
        100 * (dec[1]["seconds"] / dec[0]["seconds"] - 1),
        "% (pywt time / wavetex time - 1)",
        quick_na,
    )
    levels = dec[0]["levels"]
    _add(
        out,
        "sample() >= 10M samples/s on a 14-level 2D RGB tree (nearest)",
        f"{dec[2]['samples_per_s'] / 1e6:.2f} M/s on {levels} levels (base "
        f"{dec[0]['base_levels']})",
        dec[2]["samples_per_s"] / 1e6 - 10,
        "M samples/s",
        quick_na or (None if levels == 14 else f"{levels}-level tree"),
    )


def _fmt(v: Any, spec: str = ".2f") -> str:
    if v is None:
        return "-"
    return format(v, spec) if isinstance(v, float) else str(v)


def markdown(res: dict) -> str:
    meta = res["meta"]
    lines = [
        f"# wavetex encoder benchmark ({meta['mode']})",
        "",
        f"Machine: {meta['machine']}. Date: {meta['date']}. Commit: {meta['commit']}. "
        f"Load average at start/end: {meta['load_start']} / {meta['load_end']}.",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in meta["versions"].items()) + ".",
        f"Data: {meta['data']}. Wall time: {meta['wall_seconds']:.0f} s. "
        f"Regenerate: `{meta['command']}`.",
        "",
        *[f"- {n}" for n in meta["notes"]],
        "",
        "## Quality vs baselines",
        "",
        "| dataset | method | setting | GPU bytes | bits/texel | ratio | PSNR dB | max err "
        "| encode s | peak +MiB |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["quality"]:
        lines.append(
            f"| {r['dataset']} {'x'.join(map(str, r['shape']))}x{r['channels']} "
            f"{r['dtype']} | {r['method']} | {r['setting']} | {r['gpu_bytes']} | "
            f"{r['bits_per_texel']:.3f} | {r['ratio']:.2f} | "
            f"{_fmt(r['psnr']) if r['psnr'] is not None else 'exact'} | "
            f"{r['max_abs_error']:.4g} | {r['encode_seconds']:.3f} | "
            f"{_fmt(r['peak_extra_mib'], '.0f')} |"
        )
    lines += [
        "",
        "## Speed (each case in a subprocess; peak = process VmHWM during the runs)",
        "",
        "| case | shape | method | runs | seconds | peak MiB | peak - RSS before, MiB "
        "| peak / float32 input | ratio | PSNR dB | note |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["speed"]:
        lines.append(
            f"| {r['case']} | {'x'.join(map(str, r['shape']))} | {r['method']} | "
            f"{r['runs']} | {_fmt(r['seconds'])} | {_fmt(r['peak_mib'], '.0f')} | "
            f"{_fmt(r['extra_mib'], '.0f')} | {_fmt(r['peak_over_float32'])} | "
            f"{_fmt(r['ratio'])} | {_fmt(r['psnr'])} | {r['error'] or ''} |"
        )
    lines += [
        "",
        "## Decoder",
        "",
        "| tree | levels (base) | operation | seconds | rate |",
        "|---|---|---|---|---|",
    ]
    for r in res["decoder"]:
        rate = (
            f"{r['samples_per_s'] / 1e6:.2f} M samples/s"
            if "samples_per_s" in r
            else (f"PSNR {r['psnr']:.2f} dB" if r.get("psnr") else "")
        )
        lines.append(
            f"| {r['case']} {'x'.join(map(str, r['shape']))} | {r['levels']} "
            f"({r['base_levels']}) | {r['op']} | {r['seconds']:.3f} | {rate} |"
        )
    lines += ["", "## Targets", "", *[f"- {t['line']}" for t in res["targets"]]]
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="crops and small synthetic data")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    p.add_argument("--out", type=Path, help="output folder (default benchmarks/results)")
    p.add_argument("--no-large", action="store_true", help="skip the 16384^2 cases")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return 0
    out = args.out or (Path(tempfile.mkdtemp(prefix="wavetex-bench-")) if args.quick else RESULTS)
    data = args.data if (args.data / "aerial").is_dir() or (args.data / "volume").is_dir() else None
    if data is None:
        log(f"{args.data} not found: synthetic data only")
    commit = probe.commit()
    load_start = probe.load_average()
    images, volumes = datasets(data, args.quick)
    res: dict[str, Any] = {"quality": quality(images, volumes)}
    del images, volumes
    res["speed"] = speed(data, args.quick, not args.no_large)
    res["decoder"] = decoder(data, args.quick)
    flags = " ".join(f for f, on in (("--quick", args.quick), ("--no-large", args.no_large)) if on)
    res["meta"] = {
        "mode": "quick" if args.quick else "full",
        "machine": probe.machine(),
        "versions": probe.versions(),
        "commit": commit,
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "data": str(data) if data else f"{args.data} absent: synthetic data only",
        "data_present": data is not None,
        "repeats": REPEATS,
        "load_start": load_start,
        "load_end": probe.load_average(),
        "wall_seconds": time.perf_counter() - STARTED,
        "command": f".venv/bin/python -m wavetex.bench.encode {flags}".strip(),
        "notes": [
            "PSNR: one function for every method, from its decoded array (float, unrounded for "
            "wavetex and the resampling baselines' upsampled output); peak 255 for uint8, dtype "
            "max for other integers, max - min for floats.",
            "Quality: encode seconds from one run of the encoder call only (wavetex encode(), "
            "etcpak compress, zfpy compress_numpy, the area downsample); peak +MiB = RSS "
            "added at the peak of that call (VmHWM reset before it).",
            f"Speed: median of {REPEATS} runs for the small cases, single runs for 512^3 and "
            "16384^2; each case in a fresh subprocess with an address-space cap of 85% of "
            "the memory available at its start (16384^2: at most 5x the float32 input + 1 GiB, "
            "as a case needing more misses the 3x target anyway); pywt keeps the same count "
            "of coefficient values as the wavetex tree stores (node coefficients + base texels). "
            "Encode times include wavetex's own error measurement (a full decode).",
            f"Decoder: medians of {REPEATS} runs; sample() on a TreeReader whose coefficients "
            "were dequantized beforehand.",
            "BC1/BC7: etcpak (default parameters) encodes RGBA with alpha 255, "
            "texture2ddecoder decodes (BGRA, reordered to RGB).",
        ],
    }
    res["targets"] = targets(res, args.quick)
    text = markdown(res)
    write_results(out, "encode", res, text)
    print(text)
    print(f"wrote {out / 'encode.json'} and {out / 'encode.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
