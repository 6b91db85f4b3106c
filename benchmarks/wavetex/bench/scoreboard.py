"""The scoreboard of issue 17's targets: wavetex against its anchors, side by side in one run.

    .venv/bin/python -m wavetex.bench.scoreboard --out DIR [--data DIR] [--quick]
        [--photos N] [--volumes N] [--astc-3d-quality Q] [--label TEXT]
        [--option KEY=VALUE ...] [--store FILE] [--plot PNG [--compare RUN.json ...]]

Datasets: the aerial photos of ../shared/data/aerial, each a centre 2048^2 crop (8-bit
RGB, :func:`wavetex.bench.datasets.photos`: the 8-bit 2D images of the data), and the
volumes of ../shared/data/volume (:func:`wavetex.bench.datasets.volumes`); ``--quick``
takes the datasets' quick crops (256^2, 32^3) for a check of the run itself.

Targets, each one row per dataset (wavetex ``--quant u8``, ``target_ratio`` = source bits
per texel / the target's bits, bits per texel = 8 * ``stats["gpu_bytes"]`` / texels):

====================  ====================================  ==========================
target                 against                               met when
====================  ====================================  ==========================
3.56 bpt               ASTC 6x6 (128/36 bits)                 diff >= 0; average >= +1 dB
4.27 bpt               ASTC 6x5 (128/30 bits)                 diff >= 0
8 bpt                  BC7 (etcpak) and ASTC 4x4              diff >= 0
ratio 12, ratio 18     bilinear downsampling, equal bytes     diff >= +6 dB
ratio 6                JPEG 2000 (9/7), equal bytes           diff >= -6 dB
volume 2.0/1.024/0.593 ASTC 4x4x4 / 5x5x5 / 6x6x6             diff > 0
volume, same bits      ZFP fixed rate                         diff >= +6 dB
====================  ====================================  ==========================

wavetex gets the ASTC block's exact bits (3.5556, not 3.56: 0.12% more bytes would be
wavetex's gift), BC7 / ASTC 4x4 8 bits. Downsampling and JPEG 2000 get the bytes wavetex
used; ZFP the target bits per value. PSNR is in the data's own terms
(:func:`wavetex.bench.harness.errors`, as :mod:`wavetex.bench.rd`): the type's maximum
for photos, the valid range for volumes. ASTC runs through Debian's astcenc 4.2
(``-thorough`` for 2D; 3D at ``--astc-3d-quality``, default thorough), LDR linear; volumes
(and any non-8-bit data) scaled to 8 bits first, as the BC4 baseline does. Encode seconds
are wavetex's (the target search, whole array) on whatever machine ran it.

Writes DIR/scoreboard.json (every row, the summary, the machine) and DIR/scoreboard.md;
``--plot PNG`` draws PSNR against bits per texel per dataset (:func:`plot`): this run's
wavetex points, those of each ``--compare`` run (an earlier scoreboard.json, its label in
the legend), and the anchors.
:func:`run` does it all from Python, for a rerun after the encoder changes.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.bench import baselines, harness
from wavetex.bench.datasets import DEFAULT_DATA, Item, photos, present, volumes

VOLUME_BLOCKS = baselines.ASTC_3D


@dataclass(frozen=True)
class Target:
    """One line of the issue's targets: wavetex at ``bits`` (photos: or ``ratio``) against
    ``against``; met when wavetex - baseline >= ``margin`` dB (``strict``: > margin);
    ``average``: the per-target average must reach it too."""

    name: str
    kind: str  # "photo" or "volume"
    against: str
    margin: float
    bits: float | None = None
    ratio: float | None = None
    strict: bool = False
    average: float | None = None

    def met(self, diff: float) -> bool:
        return diff > self.margin if self.strict else diff >= self.margin


TARGETS: tuple[Target, ...] = (
    Target("3.56 bpt", "photo", "ASTC 6x6", 0.0, bits=baselines.astc_bits("6x6"), average=1.0),
    Target("4.27 bpt", "photo", "ASTC 6x5", 0.0, bits=baselines.astc_bits("6x5")),
    Target("8 bpt", "photo", "BC7", 0.0, bits=8.0),
    Target("8 bpt", "photo", "ASTC 4x4", 0.0, bits=baselines.astc_bits("4x4")),
    Target("ratio 12", "photo", "bilinear", 6.0, ratio=12.0),
    Target("ratio 18", "photo", "bilinear", 6.0, ratio=18.0),
    Target("ratio 6", "photo", "JPEG 2000", -6.0, ratio=6.0),
    *(
        Target(
            f"{baselines.astc_bits(b):.4g} bpt",
            "volume",
            f"ASTC {b}",
            0.0,
            bits=baselines.astc_bits(b),
            strict=True,
        )
        for b in VOLUME_BLOCKS
    ),  # fmt: skip
    *(
        Target(
            f"{baselines.astc_bits(b):.4g} bpt",
            "volume",
            "ZFP fixed-rate",
            6.0,
            bits=baselines.astc_bits(b),
        )
        for b in VOLUME_BLOCKS
    ),  # fmt: skip
)


def psnr(item: Item, rec: NDArray) -> float:
    """PSNR of ``rec`` against ``item`` in the data's own terms (as rd.py measures)."""
    e = harness.errors(item.data, rec, kind=item.meta.get("kind", "array"))
    return math.inf if e["psnr"] is None else float(e["psnr"])


def wavetex_point(item: Item, ratio: float, **options: Any) -> dict[str, Any]:
    """wavetex at ``target_ratio`` ``ratio``, u8 (and ``options``, more EncodeOptions):
    bytes, bits per texel, PSNR, seconds."""
    from wavetex.encoder.decoder import decode

    encoded, sec = harness.encode_item(item, target_ratio=ratio, **{"quant": "u8", **options})
    gpu = int(encoded.manifest.stats["gpu_bytes"])
    rec = decode(encoded.container())
    return {
        "bytes": gpu,
        "bits_per_texel": 8 * gpu / item.texels,
        "psnr": psnr(item, rec),
        "encode_seconds": sec,
        "target_ratio": ratio,
    }


FIXED = ("ASTC", "BC7")  # anchors that do not depend on wavetex's bytes: kept in the store


@functools.cache
def astcenc_version() -> str:
    done = subprocess.run([baselines.astcenc(), "-version"], capture_output=True, text=True)
    return (done.stdout.strip().splitlines() or ["astcenc"])[0]


def data_key(item: Item) -> str:
    """``item``'s name, shape, dtype and a hash of its values (a store's key part)."""
    digest = hashlib.sha1(np.ascontiguousarray(item.data).tobytes()).hexdigest()[:16]
    return f"{item.name}|{'x'.join(map(str, item.data.shape))}|{item.data.dtype}|{digest}"


class Baselines:
    """The anchors of one dataset, each measured once (several targets share one); those
    that do not depend on wavetex (ASTC, BC7) are also kept in ``store`` (the file of
    ``--store``), keyed by the data's hash, the anchor, astcenc's version and preset, so
    that a rerun after an encoder change measures only wavetex and the equal-byte anchors."""

    def __init__(
        self, item: Item, astc_3d_quality: str, store: dict[str, Any] | None = None
    ) -> None:
        self.item = item
        self.q3 = astc_3d_quality
        self.cache: dict[tuple[str, float], dict[str, Any]] = {}
        self.store = {} if store is None else store

    def store_key(self, target: Target) -> str | None:
        if not target.against.startswith(FIXED):
            return None
        tool = (
            "etcpak" if target.against == "BC7" else f"{astcenc_version()} -{self.quality(target)}"
        )
        return f"{data_key(self.item)}|{target.against}|{tool}"

    def quality(self, target: Target) -> str:
        block = target.against.split()[-1]
        return "thorough" if len(baselines.astc_block(block)) == 2 else self.q3

    def get(self, target: Target, wt: dict[str, Any]) -> dict[str, Any]:
        key = (target.against, target.bits or wt["bytes"])
        if key not in self.cache:
            skey = self.store_key(target)
            if skey is not None and skey in self.store:
                self.cache[key] = dict(self.store[skey], stored=True)
                return self.cache[key]
            t = time.perf_counter()
            point = self.measure(target, wt)
            point.setdefault("seconds", time.perf_counter() - t)
            self.cache[key] = point
            if skey is not None:
                self.store[skey] = point
        return self.cache[key]

    def measure(self, target: Target, wt: dict[str, Any]) -> dict[str, Any]:
        a, item = self.item.data, self.item
        name = target.against
        rec: NDArray
        if name.startswith("ASTC"):
            block = name.split()[1]
            quality = self.quality(target)
            astc, rec = baselines.astc_scaled(a, block, quality)
            out = point(item, astc.nbytes, rec, f"astcenc -{quality}", astc.seconds)
            # fixed rate: 128 bits a block; the blocks over the edge are padding
            out["padded_bits_per_texel"] = out["bits_per_texel"]
            out["bits_per_texel"] = baselines.astc_bits(block)
            return out
        if name == "BC7":
            blocks = baselines.bc_encode(a, "bc7")
            rec = baselines.bc_decode(blocks, "bc7", *a.shape[:2])
            return point(item, len(blocks), rec, "etcpak default")
        if name == "bilinear":
            small = baselines.downsample(a, wt["bytes"])
            rec = baselines.resize(small, a.shape[:-1], "linear")
            shape = "x".join(map(str, small.shape[:-1]))
            return point(item, small.nbytes, rec, f"area down to {shape}, linear up")
        if name == "JPEG 2000":
            pixels, depth, offset = baselines.jpeg2000_pixels(a)
            cratio = a.nbytes / wt["bytes"]
            with tempfile.TemporaryDirectory(prefix="wavetex-scoreboard-") as tmp:
                path = Path(tmp) / "x.jp2"
                nbytes = baselines.jpeg2000_encode(pixels, path, cratio)
                rec = baselines.jpeg2000_decode(path).astype(np.float64) + offset
            return point(item, nbytes, rec.reshape(a.shape), f"9/7, cratio {cratio:.4g}")
        if name == "ZFP fixed-rate":
            assert target.bits is not None
            rate = target.bits / a.shape[-1]
            streams = baselines.zfp_encode(a, rate=rate)
            rec = baselines.zfp_decode(streams)
            return point(item, sum(map(len, streams)), rec, f"rate {rate:.4g} bits/value")
        raise ValueError(f"no baseline {name}")


def point(item: Item, nbytes: int, rec: NDArray, setting: str, sec: float | None = None) -> dict:
    out = {
        "bytes": int(nbytes),
        "bits_per_texel": 8 * nbytes / item.texels,
        "psnr": psnr(item, rec),
        "setting": setting,
    }
    if sec is not None:
        out["seconds"] = sec
    return out


def ratio_for(item: Item, target: Target) -> float:
    if target.ratio is not None:
        return target.ratio
    assert target.bits is not None
    return item.source_bits_per_texel / target.bits


def rows_for(
    item: Item, astc_3d_quality: str, store: dict[str, Any] | None = None, **options: Any
) -> list[dict[str, Any]]:
    """Every target of ``item``'s kind: wavetex (once per distinct ratio) beside its anchor."""
    ours: dict[float, dict[str, Any]] = {}
    anchors = Baselines(item, astc_3d_quality, store)
    rows = []
    for target in (t for t in TARGETS if t.kind == item.kind):
        ratio = ratio_for(item, target)
        if ratio not in ours:
            harness.log(f"  wavetex {item.name} {target.name} (ratio {ratio:.4g})")
            ours[ratio] = wavetex_point(item, ratio, **options)
        wt = ours[ratio]
        harness.log(f"  {target.against} {item.name} {target.name}")
        base = anchors.get(target, wt)
        diff = wt["psnr"] - base["psnr"]
        rows.append(
            {
                "dataset": item.name,
                "kind": item.kind,
                "target": target.name,
                "against": target.against,
                "wavetex": wt,
                "baseline": base,
                "diff_db": diff,
                "margin_db": target.margin,
                "met": target.met(diff),
            }
        )
        harness.log(
            f"    wavetex {wt['psnr']:.2f} dB at {wt['bits_per_texel']:.4g} bpt, "
            f"{target.against} {base['psnr']:.2f} at {base['bits_per_texel']:.4g}: "
            f"{diff:+.2f} ({'met' if rows[-1]['met'] else 'missed'})"
        )
    return rows


def summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (kind, target, against): the average difference, how many rows met it, and
    whether the target (every row, and the average where the target asks one) is met."""
    out = []
    for target in TARGETS:
        mine = [r for r in rows if (r["kind"], r["target"], r["against"]) ==
                (target.kind, target.name, target.against)]  # fmt: skip
        if not mine:
            continue
        avg = float(np.mean([r["diff_db"] for r in mine]))
        met = all(r["met"] for r in mine) and (target.average is None or avg >= target.average)
        out.append(
            {
                "kind": target.kind,
                "target": target.name,
                "against": target.against,
                "rule": rule(target),
                "rows": len(mine),
                "rows_met": sum(r["met"] for r in mine),
                "average_wavetex_db": float(np.mean([r["wavetex"]["psnr"] for r in mine])),
                "average_baseline_db": float(np.mean([r["baseline"]["psnr"] for r in mine])),
                "average_diff_db": avg,
                "met": met,
            }
        )
    return out


def rule(target: Target) -> str:
    text = f"diff {'>' if target.strict else '>='} {target.margin:+g} dB"
    return text + (f", average >= {target.average:+g} dB" if target.average is not None else "")


def markdown(rows: list[dict[str, Any]], summ: list[dict[str, Any]], meta: dict) -> str:
    lines = [
        "# Scoreboard: issue 17's targets"
        + (f" ({meta['label']})" if meta.get("label") else "")
        + (" (partial: the run goes on or was stopped)" if meta.get("partial") else ""),
        "",
        f"Commit {meta['commit']} (at the end {meta['commit_end']}), {meta['date']} UTC, "
        f"{meta['machine']}, load {meta['load_start']} at start, "
        f"{meta['load_end']} at end, {meta['wall_seconds']:.0f} s; wavetex "
        f"EncodeOptions {meta.get('encode_options', {})} beside the target ratio. "
        "PSNR in dB, the data's own terms; bpt = bits per texel in GPU memory (baselines: "
        "their stored bytes; ASTC 128 bits per block, the padding over the edges left out).",
        "",
        "| dataset | target | wavetex dB (bpt) | against | baseline dB (bpt) | diff | rule "
        "| | encode s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        w, b = r["wavetex"], r["baseline"]
        t = next(t for t in TARGETS if (t.kind, t.name, t.against) ==
                 (r["kind"], r["target"], r["against"]))  # fmt: skip
        lines.append(
            f"| {r['dataset']} | {r['target']} | {w['psnr']:.2f} ({w['bits_per_texel']:.4g}) "
            f"| {r['against']} | {b['psnr']:.2f} ({b['bits_per_texel']:.4g}) "
            f"| {r['diff_db']:+.2f} | {rule(t)} | {'pass' if r['met'] else 'miss'} "
            f"| {w['encode_seconds']:.1f} |"
        )
    lines += [
        "",
        "| kind | target | against | wavetex avg | baseline avg | avg diff | rows met | rule "
        "| target |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summ:
        lines.append(
            f"| {s['kind']} | {s['target']} | {s['against']} | {s['average_wavetex_db']:.2f} "
            f"| {s['average_baseline_db']:.2f} | {s['average_diff_db']:+.2f} "
            f"| {s['rows_met']}/{s['rows']} | {s['rule']} | {'met' if s['met'] else 'missed'} |"
        )
    return "\n".join(lines) + "\n"


def run(
    out: Path,
    data: Path | None = DEFAULT_DATA,
    quick: bool = False,
    n_photos: int | None = None,
    n_volumes: int | None = None,
    astc_3d_quality: str = "thorough",
    label: str = "",
    options: dict[str, Any] | None = None,
    store: Path | None = None,
) -> dict[str, Any]:
    """Measure every target on the shared data under ``data`` and write
    ``out/scoreboard.{json,md}``; the record (rows, summary, meta)."""
    from wavetex.encoder.errors import InputError

    if data is None or not present(data):
        raise InputError(f"no shared data under {data}: the scoreboard needs aerial/ or volume/")
    baselines.astcenc()  # a missing astcenc fails now, not after the first encode
    started = time.perf_counter()
    options = options or {}
    meta = harness.meta(quick, data, astc_3d_quality=astc_3d_quality, label=label,
                        encode_options={"quant": "u8", **options})  # fmt: skip
    items = photos(data, quick)[:n_photos] + volumes(data, quick)[:n_volumes]
    rows: list[dict[str, Any]] = []
    stored: dict[str, Any] = json.loads(store.read_text()) if store and store.exists() else {}
    done: list[Item] = []
    record: dict[str, Any] = {}
    for item in items:
        harness.log(f"scoreboard: {item.name} {item.data.shape} {item.data.dtype}")
        rows += rows_for(item, astc_3d_quality, stored, **options)
        if store is not None:
            store.parent.mkdir(parents=True, exist_ok=True)
            store.write_text(json.dumps(stored, indent=1) + "\n")
        done.append(item)
        # written after every dataset, so that a stopped run keeps what it measured
        meta.update(
            partial=len(done) < len(items),
            commit_end=harness.probe.commit(),
            wall_seconds=time.perf_counter() - started,
            load_end=harness.probe.load_average(),
            date=time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        )
        summ = summary(rows)
        record = {"meta": meta, "datasets": [describe(i) for i in done], "rows": rows,
                  "summary": summ}  # fmt: skip
        harness.write_results(out, "scoreboard", record, markdown(rows, summ, meta))
    harness.log(f"wrote {out / 'scoreboard'}.json and .md")
    return record


ANCHOR_STYLE = {  # family of the "against" column: matplotlib format
    "ASTC": "o-",
    "BC7": "^",
    "bilinear": "s-",
    "trilinear": "s-",
    "JPEG 2000": "P-",
    "ZFP fixed-rate": "D-",
}


def plot(runs: list[tuple[str, dict[str, Any]]], path: Path) -> list[str]:
    """PSNR against bits per texel, one panel per dataset of the first run: the wavetex
    points of every run (label, record) as a line each, and the first run's anchors; the
    legend's labels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [d["dataset"] for d in runs[0][1]["datasets"]]
    cols = min(4, len(names))
    rows_n = -(-len(names) // cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.2 * cols, 3.6 * rows_n), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        for label, record in runs:
            rows = [r for r in record["rows"] if r["dataset"] == name]
            points = sorted({(r["wavetex"]["bits_per_texel"], r["wavetex"]["psnr"]) for r in rows})
            ax.plot(*zip(*points, strict=True), "-", lw=2, label=f"wavetex {label}")
        anchors: dict[str, set[tuple[float, float]]] = {}
        for r in runs[0][1]["rows"]:
            if r["dataset"] == name:
                family = "ASTC" if r["against"].startswith("ASTC") else r["against"]
                b = r["baseline"]
                anchors.setdefault(family, set()).add((b["bits_per_texel"], b["psnr"]))
        for family, pts in anchors.items():
            style = ANCHOR_STYLE.get(family, "x-")
            ax.plot(*zip(*sorted(pts), strict=True), style, ms=5, lw=1, label=family)
        ax.set_xscale("log", base=2)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("bits per texel (GPU memory)")
        ax.set_ylabel("PSNR (dB)")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(names) :]:
        ax.axis("off")
    legend: dict[str, Any] = {}  # every panel's series once (volumes have ZFP, photos BC7)
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    fig.legend(legend.values(), legend.keys(), loc="upper center", ncol=len(legend), fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return list(legend)


def describe(item: Item) -> dict[str, Any]:
    return {"dataset": item.name, "kind": item.kind, "shape": list(item.data.shape[:-1]),
            "channels": item.data.shape[-1], "dtype": item.data.dtype.name,
            "note": item.note}  # fmt: skip


def _option(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep:
        raise SystemExit(f"--option {text}: KEY=VALUE")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def main(argv: list[str] | None = None) -> int:
    from wavetex.encoder.errors import WavetexError

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="where scoreboard.json/.md go")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    p.add_argument("--quick", action="store_true", help="the quick crops (256^2, 32^3)")
    p.add_argument("--photos", type=int, help="only the first N photos")
    p.add_argument("--volumes", type=int, help="only the first N volumes")
    p.add_argument(
        "--astc-3d-quality", default="thorough", choices=("fast", "medium", "thorough"),
        help="astcenc's preset for the 3D blocks (2D is always -thorough)",
    )  # fmt: skip
    p.add_argument("--label", default="", help="what the run measured, in the title")
    p.add_argument(
        "--store", type=Path,
        help="JSON file of the anchors that do not depend on wavetex (ASTC, BC7): read, "
        "and written after each dataset, so that a rerun skips them",
    )  # fmt: skip
    p.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE",
        help="more EncodeOptions for wavetex (e.g. fine_levels=auto); VALUE as JSON, else text",
    )  # fmt: skip
    p.add_argument("--plot", type=Path, help="PNG of PSNR against bits per texel (plot)")
    p.add_argument(
        "--compare", type=Path, action="append", default=[], metavar="RUN.json",
        help="an earlier scoreboard.json whose wavetex points the plot shows too",
    )  # fmt: skip
    args = p.parse_args(argv)
    try:
        record = run(args.out, args.data, args.quick, args.photos, args.volumes,
                     args.astc_3d_quality, args.label, dict(map(_option, args.option)),
                     args.store)  # fmt: skip
        if args.plot:
            runs = [(args.label or "this run", record)]
            for f in args.compare:
                earlier = json.loads(f.read_text())
                runs.append((earlier["meta"].get("label") or f.stem, earlier))
            plot(runs, args.plot)
    except WavetexError as exc:
        print(f"wavetex.bench.scoreboard: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
