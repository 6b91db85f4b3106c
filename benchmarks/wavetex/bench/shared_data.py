"""Run ``wavetex encode``, ``info --json`` and ``decode`` on every dataset in ../shared/data.

    .venv/bin/python -m wavetex.bench.shared_data [--data DIR] [--out DIR] [--materials N]
        [-- ENCODE OPTIONS...]

Each dataset goes through the real command in a subprocess, as a user runs it. Writes
``benchmarks/results/shared_data.json`` and ``.md`` (ratio, PSNR, max error, encode and
decode seconds per dataset) with the machine named.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path, PurePosixPath

from wavetex.bench import probe
from wavetex.bench.datasets import DEFAULT_DATA
from wavetex.bench.harness import RESULTS, write_results


def shared_datasets(data: Path, materials: int) -> list[tuple[str, str, str]]:
    """(label, input argument, decode suffix) for every dataset in ``data``."""
    out = []
    for folder, suffix in [
        ("aerial", ".png"),
        ("hdr", ".exr"),
        ("dem", ".npy"),
        ("volume", ".npy"),
    ]:
        for path in sorted((data / folder).glob("*")):
            out.append((f"{folder}/{path.name}", str(path), suffix))
    for path in sorted((data / "brdf").glob("*.zip")):
        with zipfile.ZipFile(path) as z:
            names = sorted({PurePosixPath(n).stem for n in z.namelist() if n.endswith(".h5")})
        for name in names[:materials]:
            out.append((f"brdf/{path.name}#{name}", f"{path}#{name}", ".npy"))
    return out


def run(args: list[str]) -> tuple[subprocess.CompletedProcess[str], float]:
    started = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "wavetex.encoder", *args], capture_output=True, text=True
    )
    return r, time.perf_counter() - started


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument("--materials", type=int, default=1000, help="BRDF materials to run")
    p.add_argument("--name", default="shared_data")
    p.add_argument("encode_options", nargs="*", help="extra options for wavetex encode")
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, source, suffix in shared_datasets(args.data, args.materials):
            wct = os.path.join(tmp, "x.wct")
            enc, enc_s = run(["encode", source, "-o", wct, *args.encode_options])
            if enc.returncode:
                rows.append({"dataset": label, "error": enc.stderr.strip()})
                print(f"{label}: FAILED {enc.stderr.strip()}", flush=True)
                continue
            info, _ = run(["info", wct, "--json"])
            record = json.loads(info.stdout)
            dec, dec_s = run(["decode", wct, "-o", os.path.join(tmp, "x" + suffix)])
            record.update(
                dataset=label,
                encode_wall_s=enc_s,
                decode_wall_s=dec_s,
                decode_ok=dec.returncode == 0,
                decode_error=dec.stderr.strip(),
            )
            rows.append(record)
            print(
                f"{label}: ratio {record['ratio']:.2f} psnr {record['psnr']} "
                f"{record['encode_seconds']:.2f} s",
                flush=True,
            )
    machine = probe.machine()
    result = {
        "machine": machine,
        "date": time.strftime("%Y-%m-%d"),
        "encode_options": args.encode_options or ["(defaults)"],
        "rows": rows,
    }
    lines = [
        f"# wavetex on ../shared/data: `wavetex encode {' '.join(args.encode_options)}`",
        "",
        f"Machine: {machine}. Date: {result['date']}. Regenerate: "
        f"`.venv/bin/python -m wavetex.bench.shared_data {' '.join(args.encode_options)}`.",
        "",
        "| dataset | shape x C | dtype | base | ratio | bits/texel | PSNR dB | max abs err "
        "| encode s | decode s (wall) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['dataset']} | FAILED: {r['error']} |||||||||")
            continue
        psnr = "exact" if r["psnr"] is None else f"{r['psnr']:.2f}"
        lines.append(
            f"| {r['dataset']} | {'x'.join(map(str, r['shape']))} x{r['channels']} | {r['dtype']} "
            f"| {r['base_levels']}/{r['levels']} | {r['ratio']:.2f} | {r['bits_per_texel']:.3f} "
            f"| {psnr} | {r['max_abs_error']:.4g} | {r['encode_seconds']:.2f} "
            f"| {r['decode_wall_s']:.2f}{'' if r['decode_ok'] else ' FAILED'} |"
        )
    write_results(args.out, args.name, result, "\n".join(lines) + "\n")
    failed = [r["dataset"] for r in rows if "error" in r or not r.get("decode_ok")]
    print(f"{len(rows)} datasets, {len(failed)} failed {failed}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
