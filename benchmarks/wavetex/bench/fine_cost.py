"""What format 5's fine levels cost the encoder: seconds at the same bytes, side by side.

    .venv/bin/python -m wavetex.bench.fine_cost --out DIR [--data DIR] [--quick]
        [--repeats N] [--bpt B ...]

On the centre 2048^2 crops of the aerial photos (:func:`wavetex.bench.datasets.photos`),
each at each bit rate (``target_ratio`` = 24 / bpt, quant u8): ``fine_levels`` 0 (the
version 4 encoder's choice and bytes, bit for bit), 1 and auto, the encodes interleaved in
rounds (``--repeats``, default 5) so that a change in the machine's load falls on all of
them alike; the median seconds of each, the PSNR and GPU bytes it gave, and the ratio of
each to fine levels 0. Writes DIR/fine_cost.json and DIR/fine_cost.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import Any

from wavetex.bench import harness
from wavetex.bench.datasets import DEFAULT_DATA, photos, present

COUNTS: tuple[int | str, ...] = (0, 1, "auto")


def run(out: Path, data: Path, quick: bool, repeats: int, bpts: list[float]) -> dict[str, Any]:
    from wavetex.encoder.errors import InputError

    if not present(data):
        raise InputError(f"no shared data under {data}: fine_cost needs aerial/")
    meta = harness.meta(quick, data, repeats=repeats)
    rows = []
    for item in photos(data, quick):
        for bpt in bpts:
            seconds: dict[int | str, list[float]] = {c: [] for c in COUNTS}
            stats: dict[int | str, dict[str, Any]] = {}
            for _ in range(repeats):
                for count in COUNTS:
                    encoded, sec = harness.encode_item(
                        item, target_ratio=24 / bpt, quant="u8", fine_levels=count
                    )
                    seconds[count].append(sec)
                    m = encoded.manifest
                    stats[count] = {"psnr": m.stats["psnr"], "bytes": m.stats["gpu_bytes"],
                                    "chosen": m.fine_levels}  # fmt: skip
            base = statistics.median(seconds[0])
            for count in COUNTS:
                median = statistics.median(seconds[count])
                rows.append({"dataset": item.name, "bpt": bpt, "fine_levels": count,
                             "seconds": median, "runs": seconds[count],
                             "vs_fine0": median / base, **stats[count]})  # fmt: skip
            done = ", ".join(f"{r['fine_levels']}: {r['seconds']:.2f} s" for r in rows[-3:])
            harness.log(f"{item.name} {bpt} bpt: {done}")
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
        "| photo | bpt | fine levels | chosen | seconds | vs fine 0 | PSNR dB | GPU bytes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['dataset']} | {r['bpt']:g} | {r['fine_levels']} | {r['chosen']} | "
            f"{r['seconds']:.2f} | {r['vs_fine0']:.2f} | {r['psnr']:.2f} | {r['bytes']} |"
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
    args = p.parse_args(argv)
    try:
        run(args.out, args.data, args.quick, args.repeats, args.bpt or [3.56, 8.0])
    except WavetexError as exc:
        print(f"wavetex.bench.fine_cost: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
