"""Rate-distortion: PSNR against bits per texel, wavetex against what a user would pick instead.

    .venv/bin/python -m wavetex.bench.rd --out DIR [--quick] [--data DIR] [--work DIR]

Every dataset of :func:`wavetex.bench.datasets.datasets` (each kind of ../shared/data), one
error function for every method (the library's, :mod:`wavetex.encoder.metrics`: PSNR = 20
log10(peak / rms), peak = the type maximum for photos, the valid range otherwise, in the
asinh domain of the encoder's default transform for BRDFs and float images), bits per
texel = 8 * stored bytes / spatial texels (all channels together); the
baselines are :mod:`wavetex.bench.baselines`:

- wavetex, at the bits per texel ``BPT[kind]`` (``target_ratio`` = source bits / target)
  in the encoder's default quantization (u8 for integer sources, f16 for float ones) on
  every dataset; on the first dataset of each kind every quantization (f32, f16, u8) with
  both selection strategies: ``target_ratio`` and ``threshold`` (the thresholds that the
  default-quantization ratio encodes chose, so the two sweeps span the same range);
- photos: BC1 (4 bpt) and BC7 (8 bpt) (etcpak encodes, texture2ddecoder decodes);
  JPEG 2000 (glymur on OpenJPEG, 9/7 wavelet, ``cratios`` at the same bits per texel);
- ASTC (Debian's astcenc 4.2, LDR linear, ``-thorough``; :func:`baselines.astc_encode`),
  ``ASTC_BLOCKS[kind]``: photos the 2D blocks 4x4 to 8x8 (8.00 to 2.00 bpt); the DEM the
  same and 10x10, 12x12 (1.28, 0.89 bpt), its elevation range scaled to 8 bits as for
  BC4; volumes the 3D blocks 4x4x4, 5x5x5, 6x6x6 (2.00, 1.02, 0.59 bpt), the value range
  scaled to 8 bits (uint8 as it is); bits per texel 128 / block texels (fixed rate; the
  padding blocks over the edges are in ``padded_bits_per_texel``). HDR and BRDFs get none:
  ASTC's HDR profile is optional in GPUs (and BRDFs are 4D), and an 8-bit LDR encode of
  float data would measure the 8-bit step, not ASTC;
- DEM: BC4 (the elevation range scaled to 8 bits), JPEG 2000 (16-bit, offset by the
  minimum); volumes: BC4 per slice (8 bits);
- HDR, DEM, volumes, BRDFs: ZFP (zfpy, each channel) fixed rate at the same bits per
  texel, and fixed accuracy at tolerances ``(max - min) * 2**-k``;
- BRDFs: a separable rank-k SVD per channel (rows: the first two table axes, columns the
  rest; factors stored as float16), k the largest whose bytes fit each wavetex point;
- every kind: box-filtered downsampling to the largest grid whose texels fit each wavetex
  point's bytes, then linear interpolation back up (``downsample`` and ``resize``;
  texels in the source dtype, float sources as float16, as a GPU would hold them), the
  paper's baseline.

``random_access`` marks what a shader can sample per texel (wavetex, BC, ASTC, downsampling, SVD;
ZFP fixed-rate per 4^d block); JPEG 2000 and ZFP fixed-accuracy are wire formats only.
Writes OUT/rd.json.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.bench import baselines, harness
from wavetex.bench.datasets import Item, datasets
from wavetex.encoder.metrics import peak_value
from wavetex.encoder.transform import default_scale

BPT = {  # bits per texel targets
    "photo": (8.0, 4.0, 2.0, 1.0, 0.5),
    "hdr": (8.0, 4.0, 2.0, 1.0, 0.5),
    "brdf": (8.0, 4.0, 2.0, 1.0, 0.5),
    "dem": (4.0, 2.0, 1.0, 0.5, 0.25),
    "volume": (4.0, 2.0, 1.0, 0.5, 0.25),
}
ASTC_BLOCKS = {  # the ASTC block sizes of each kind that gets ASTC (module docstring)
    "photo": baselines.ASTC_2D,
    "dem": (*baselines.ASTC_2D, "10x10", "12x12"),
    "volume": baselines.ASTC_3D,
}
ASTC_QUALITY = "thorough"  # astcenc's preset (issue 17's figures are -thorough)
QUANTS = ("u8", "f16", "f32")
TOLERANCE_EXPONENTS = (1, 2, 3, 4, 5, 7)  # ZFP fixed accuracy: tolerance = range * 2**-k


def value_transform(item: Item) -> dict[str, Any] | None:
    """The value transform wavetex's encoder picks for ``item`` by default (asinh for BRDFs
    and float images), so that every method is measured in the metric wavetex reports."""
    kind = item.meta.get("kind", "array")
    if kind == "brdf" or (kind == "image" and item.data.dtype.kind == "f"):
        return {"type": "asinh", "scale": default_scale(item.data)}
    return None


def default_quant(a: NDArray) -> str:
    return "u8" if np.issubdtype(a.dtype, np.integer) else "f16"


def _row(item: Item, method: str, setting: str, nbytes: int, rec: NDArray, sec: float,
         random_access: bool, **extra: Any) -> dict[str, Any]:  # fmt: skip
    a = item.data
    return {
        "dataset": item.name,
        "kind": item.kind,
        "method": method,
        "setting": setting,
        "bytes": int(nbytes),
        "bits_per_texel": 8 * nbytes / item.texels,
        "ratio": a.nbytes / nbytes,
        **harness.errors(
            a, rec, kind=item.meta.get("kind", "array"), transform=value_transform(item)
        ),
        "encode_seconds": sec,
        "random_access": random_access,
        **extra,
    }


def wavetex_row(item: Item, quant: str, strategy: str, value: float) -> dict[str, Any] | None:
    from wavetex.encoder.decoder import decode
    from wavetex.encoder.errors import TargetError

    key = "target_ratio" if strategy == "ratio" else "threshold"
    try:
        encoded, sec = harness.encode_item(item, quant=quant, **{key: value})
    except TargetError as exc:
        harness.log(f"  wavetex {quant} {strategy} {value:g}: {exc}")
        return None
    m = encoded.manifest
    rec = decode(encoded.container())
    setting = f"{quant}, {'ratio' if strategy == 'ratio' else 'threshold'} {value:.4g}"
    return _row(
        item, "wavetex", setting, m.stats["gpu_bytes"], rec, sec, True,
        quant=quant, strategy=strategy, target=value, levels=m.levels,
        base_levels=m.base_levels, threshold=m.selection.get("threshold"),
        stats_psnr=m.stats.get("psnr"),
    )  # fmt: skip


def wavetex_rows(item: Item, full: bool) -> list[dict[str, Any]]:
    """The default quantization's ratio sweep; with ``full`` every quantization, both
    strategies (thresholds: those the default's ratio sweep chose)."""
    default = default_quant(item.data)
    ratios = [item.source_bits_per_texel / b for b in BPT[item.kind]]
    rows = [r for ratio in ratios if (r := wavetex_row(item, default, "ratio", ratio))]
    if not full:
        return rows
    thresholds = sorted({float(f"{r['threshold']:.3g}") for r in rows if r["threshold"]})
    for quant in QUANTS:
        if quant != default:
            rows += [r for ratio in ratios if (r := wavetex_row(item, quant, "ratio", ratio))]
        rows += [r for t in thresholds if (r := wavetex_row(item, quant, "threshold", t))]
    return rows


def budgets(rows: list[dict[str, Any]], item: Item) -> list[int]:
    """The bytes of the default quantization's ratio points: what the baselines get."""
    default = default_quant(item.data)
    return [
        r["bytes"]
        for r in rows
        if r["method"] == "wavetex" and r["quant"] == default and r["strategy"] == "ratio"
    ]


def downsample_rows(item: Item, sizes: list[int]) -> list[dict[str, Any]]:
    a = item.data
    stored = a if np.issubdtype(a.dtype, np.integer) else a.astype(np.float16)
    name = {2: "bilinear", 3: "trilinear", 4: "quadrilinear"}[a.ndim - 1]
    rows = []
    for budget in sizes:
        t = time.perf_counter()
        small = baselines.downsample(stored, budget)
        sec = time.perf_counter() - t
        rec = baselines.resize(small, a.shape[:-1], "linear")
        shape = "x".join(map(str, small.shape[:-1]))
        rows.append(
            _row(
                item,
                name,
                f"area down to {shape} ({small.dtype}), linear up",
                small.nbytes,
                rec,
                sec,
                True,
                family="downsample",
            )  # fmt: skip
        )
    return rows


def bc_rows(item: Item) -> list[dict[str, Any]]:
    rows = []
    for fmt in ("bc1", "bc7"):
        t = time.perf_counter()
        blocks = baselines.bc_encode(item.data, fmt)
        sec = time.perf_counter() - t
        rec = baselines.bc_decode(blocks, fmt, *item.data.shape[:2])
        rows.append(_row(item, fmt.upper(), "etcpak default", len(blocks), rec, sec, True))
    return rows


def bc4_rows(item: Item) -> list[dict[str, Any]]:
    """BC4 of the value range scaled to 8 bits; volumes slice by slice along axis 0."""
    a = item.data[..., 0]
    t = time.perf_counter()
    blocks = baselines.bc4_encode(a)
    sec = time.perf_counter() - t
    rec = baselines.bc4_decode(blocks)[..., None]
    setting = "etcpak, range scaled to 8 bits" + (", per slice" if a.ndim == 3 else "")
    return [_row(item, "BC4", setting, blocks.nbytes, rec, sec, True)]


def astc_rows(item: Item) -> list[dict[str, Any]]:
    """ASTC at every block size of ``ASTC_BLOCKS[item.kind]``: 8-bit data as it is, other
    data its range scaled to 8 bits (as BC4)."""
    rows = []
    for block in ASTC_BLOCKS[item.kind]:
        astc, rec = baselines.astc_scaled(item.data, block, ASTC_QUALITY)
        bits = baselines.astc_bits(block)
        scaled = "" if item.data.dtype == np.uint8 else ", range scaled to 8 bits"
        setting = f"astcenc {block} -{ASTC_QUALITY}, LDR linear{scaled}"
        rows.append(
            _row(item, "ASTC", setting, astc.nbytes, rec, astc.seconds, True, block=block,
                 bits_per_texel=bits, padded_bits_per_texel=8 * astc.nbytes / item.texels)
        )  # fmt: skip
    return rows


def j2k_rows(item: Item) -> list[dict[str, Any]]:
    """JPEG 2000 at the kind's bits per texel (``cratios`` over the raw bit depth)."""
    a = item.data
    pixels, depth, offset = baselines.jpeg2000_pixels(a)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for bpt in BPT[item.kind]:
            ratio = depth * a.shape[-1] / bpt
            path = Path(tmp) / f"x{bpt}.jp2"
            t = time.perf_counter()
            nbytes = baselines.jpeg2000_encode(pixels, path, ratio)
            sec = time.perf_counter() - t
            rec = (baselines.jpeg2000_decode(path).astype(np.float64) + offset).reshape(a.shape)
            setting = f"9/7, cratio {ratio:.4g}"
            rows.append(_row(item, "JPEG 2000", setting, nbytes, rec, sec, False))
    return rows


def zfp_rows(item: Item) -> list[dict[str, Any]]:
    a = item.data
    span = float(a.max()) - float(a.min()) or 1.0
    rows = []
    # zfpy aborts the process below about 9 bits per 4^d block (a float's sign and
    # exponent): such rates are left out
    floor = 10 / 4 ** (a.ndim - 1)
    settings = [("rate", bpt / a.shape[-1]) for bpt in BPT[item.kind] if bpt / a.shape[-1] >= floor]
    settings += [("tolerance", span * 2.0**-k) for k in TOLERANCE_EXPONENTS]
    for mode, value in settings:
        t = time.perf_counter()
        streams = baselines.zfp_encode(a, **{mode: value})
        sec = time.perf_counter() - t
        rec = baselines.zfp_decode(streams)
        method = "ZFP fixed-rate" if mode == "rate" else "ZFP fixed-accuracy"
        setting = f"{mode} {value:.4g} {'bits/value' if mode == 'rate' else ''}".strip()
        rows.append(_row(item, method, setting, sum(map(len, streams)), rec, sec, mode == "rate"))
    return rows


def svd_rows(item: Item, sizes: list[int]) -> list[dict[str, Any]]:
    """Rank-k separable approximations at each budget: per channel ``M (rows, cols)`` =
    the table with the first two axes as rows; ``U sqrt(S)`` and ``V sqrt(S)`` in float16."""
    a = item.data
    t = time.perf_counter()
    factors = baselines.svd_factors(a)
    svd_sec = time.perf_counter() - t
    rows_n, cols_n = factors[0][0].shape[0], factors[0][1].shape[0]
    per_rank = (rows_n + cols_n) * 2 * a.shape[-1]
    out = []
    for budget in sizes:
        k = min(max(budget // per_rank, 1), min(rows_n, cols_n))
        rec = baselines.svd_reconstruct(factors, k, a.shape[:-1])
        setting = f"rank {k} ({rows_n}x{cols_n} per channel, float16)"
        out.append(_row(item, "SVD rank-k", setting, k * per_rank, rec, svd_sec, True, rank=int(k)))
    return out


def rows_for(item: Item, full: bool) -> list[dict[str, Any]]:
    rows = wavetex_rows(item, full)
    sizes = budgets(rows, item)
    rows += downsample_rows(item, sizes)
    if item.kind == "photo":
        rows += bc_rows(item) + j2k_rows(item)
    if item.kind in ASTC_BLOCKS:
        rows += astc_rows(item)
    if item.kind in ("dem", "volume"):
        rows += bc4_rows(item)
    if item.kind == "dem":
        rows += j2k_rows(item)
    if item.kind in ("hdr", "dem", "volume", "brdf"):
        rows += zfp_rows(item)
    if item.kind == "brdf":
        rows += svd_rows(item, sizes)
    return rows


def main() -> int:
    args = harness.arguments(__doc__.splitlines()[0])
    items = datasets(args.data, args.quick)
    seen: set[str] = set()
    rows: list[dict[str, Any]] = []
    described = []
    for item in items:
        full = item.kind not in seen  # the first of each kind: the whole grid
        seen.add(item.kind)
        t = time.perf_counter()
        grid = "full grid" if full else "default quant"
        harness.log(f"rd: {item.name} {item.data.shape} {item.data.dtype} ({grid})")
        rows += rows_for(item, full)
        described.append(
            {
                "dataset": item.name,
                "kind": item.kind,
                "shape": list(item.data.shape[:-1]),
                "channels": item.data.shape[-1],
                "dtype": item.data.dtype.name,
                "source_bytes": item.data.nbytes,
                "peak": peak_value(
                    item.meta.get("kind", "array"),
                    item.data.dtype,
                    item.data,
                    transform=value_transform(item),
                ),
                "note": item.note,
                "full_grid": full,
                "seconds": time.perf_counter() - t,
            }
        )
    res = {
        "meta": harness.meta(args.quick, args.data, bpt_targets=BPT),
        "datasets": described,
        "rows": rows,
        "notes": [
            "The full wavetex grid (f32, f16, u8 x target ratio, threshold) runs on the first "
            "dataset of each kind; the others get the default quantization's ratio sweep "
            "(u8 for integer sources, f16 for float ones) and every baseline.",
            "Photos are centre 2048^2 crops and the DEM the centre 2401^2 of the 4801^2 "
            "mosaic, so that the sweep fits the time budget; BRDFs: six neural MERL materials "
            "and the analytic Ward table.",
            "ASTC (astcenc 4.2 -thorough, LDR linear) on the photos (2D blocks 4x4 to 8x8), "
            "the DEM (to 12x12, range scaled to 8 bits) and the volumes (3D blocks 4x4x4 to "
            "6x6x6, range scaled to 8 bits): 128 bits a block, so 128 / block texels bits "
            "per texel; none for HDR (its HDR profile is optional in GPUs) or BRDFs.",
            "No BC6H encoder is installed (etcpak has none), so HDR has no GPU block format "
            "beside wavetex; OpenJPEG writes no float data, so JPEG 2000 runs on the photos "
            "and the DEM only.",
        ],
    }
    harness.finish(args.out, "rd", res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
