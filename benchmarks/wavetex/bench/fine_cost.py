"""What format 5's fine levels cost the encoder: seconds at the same bytes, side by side.

    .venv/bin/python -m wavetex.bench.fine_cost --out DIR [--data DIR] [--quick]
        [--repeats N] [--bpt B ...] [--psnr DB ...] [--counts 0,1,auto]

On the centre 2048^2 crops of the aerial photos (:func:`wavetex.bench.datasets.photos`),
each at each bit rate (``target_ratio`` = 24 / bpt, quant u8; default 3.56 and 8) and at
each PSNR target (``target_psnr``; default none): every ``fine_levels`` of ``--counts``
(default 0, the version 4 encoder's choice and bytes bit for bit, 1 and auto), the encodes
interleaved in rounds (``--repeats``, default 5) so that a change in the machine's load
falls on all of them alike; the median seconds of each, the PSNR, GPU bytes and bits per
texel it gave, and its seconds against fine levels 0 (the first count). Writes
DIR/fine_cost.json and DIR/fine_cost.md.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path
from typing import Any

from wavetex.bench import harness
from wavetex.bench.datasets import DEFAULT_DATA, photos, present

COUNTS: tuple[int | str, ...] = (0, 1, "auto")


def run(
    out: Path,
    data: Path,
    quick: bool,
    repeats: int,
    bpts: list[float],
    psnrs: tuple[float, ...] = (),
    counts: tuple[int | str, ...] = COUNTS,
) -> dict[str, Any]:
    from wavetex.encoder.errors import InputError, TargetError

    if not present(data):
        raise InputError(f"no shared data under {data}: fine_cost needs aerial/")
    meta = harness.meta(quick, data, repeats=repeats)
    targets = [(f"{b:g} bpt", {"target_ratio": 24 / b}) for b in bpts]
    targets += [(f"{p:g} dB", {"target_psnr": p}) for p in psnrs]
    rows = []
    for item in photos(data, quick):
        for target, option in targets:
            seconds: dict[int | str, list[float]] = {c: [] for c in counts}
            stats: dict[int | str, dict[str, Any]] = {}
            for _ in range(repeats):
                for count in counts:
                    try:
                        encoded, sec = harness.encode_item(
                            item, quant="u8", fine_levels=count, **option
                        )
                    except TargetError as exc:  # this count cannot reach the target
                        stats[count] = {"refused": str(exc)}
                        continue
                    seconds[count].append(sec)
                    m = encoded.manifest
                    stats[count] = {"psnr": m.stats["psnr"], "bytes": m.stats["gpu_bytes"],
                                    "bits_per_texel": 8 * m.stats["gpu_bytes"] / item.texels,
                                    "chosen": m.fine_levels}  # fmt: skip
            base = statistics.median(seconds[counts[0]]) if seconds[counts[0]] else math.nan
            for count in counts:
                median = statistics.median(seconds[count]) if seconds[count] else math.nan
                rows.append({"dataset": item.name, "target": target, "fine_levels": count,
                             "seconds": median, "runs": seconds[count],
                             "vs_fine0": median / base, **stats[count]})  # fmt: skip
            done = ", ".join(
                f"{r['fine_levels']}: {r['seconds']:.2f} s" for r in rows[-len(counts) :]
            )
            harness.log(f"{item.name} {target}: {done}")
    record = {"meta": meta, "rows": rows}
    harness.write_results(out, "fine_cost", record, markdown(rows, meta))
    return record


def markdown(rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# Encode seconds with fine levels, at the same bytes",
        "",
        f"{meta['machine']}, commit {meta['commit']}, {meta['date']}; median of "
        f"{meta['repeats']} interleaved rounds.",
        "",
        "| photo | target | fine levels | chosen | seconds | vs first | PSNR dB | GPU bytes | bpt"
        " |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "refused" in r:
            lines.append(f"| {r['dataset']} | {r['target']} | {r['fine_levels']} | refused: "
                         f"{r['refused']} | | | | | |")  # fmt: skip
            continue
        lines.append(
            f"| {r['dataset']} | {r['target']} | {r['fine_levels']} | {r['chosen']} | "
            f"{r['seconds']:.2f} | {r['vs_fine0']:.2f} | {r['psnr']:.2f} | {r['bytes']} | "
            f"{r['bits_per_texel']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from wavetex.encoder.errors import WavetexError

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--quick", action="store_true", help="one photo, a 256^2 crop")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--bpt", type=float, action="append", help="bits per texel (3.56 and 8)")
    p.add_argument("--psnr", type=float, action="append", default=[], help="PSNR targets (dB)")
    p.add_argument("--counts", default="0,1,auto", help="fine levels, the first the reference")
    args = p.parse_args(argv)
    counts = tuple(c if c == "auto" else int(c) for c in args.counts.split(","))
    bpts = args.bpt if args.bpt is not None else ([] if args.psnr else [3.56, 8.0])
    try:
        run(args.out, args.data, args.quick, args.repeats, bpts, tuple(args.psnr), counts)
    except WavetexError as exc:
        print(f"wavetex.bench.fine_cost: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
