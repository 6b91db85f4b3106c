"""Scale benchmark: time and peak memory of ``wavetex encode`` against the input's size,
the whole-array encode beside the tiled one on 1 and 2 workers (issue 14).

    .venv/bin/python -m wavetex.bench.scale [--quick] [--huge] [--data DIR] [--out DIR]
        [--work DIR] [--only 2d|3d] [--sizes N,N,...] [--paths whole,t1,t2,p2]

Inputs, synthesized from real pixels where the shared data is there (else smooth noise):

- 2D RGB uint8, 1024^2 to 16384^2 (``--huge`` adds 65536^2; quick: 64^2, 128^2): the first
  aerial photo (../shared/data/aerial) mirror-tiled;
- 3D uint8, 128^3 to 512^3 (``--huge`` adds 2048^3; quick: 16^3, 32^3): volume/brainmask.mgz
  (256^3) mirror-tiled.

Each is written band by band into ``--work`` as a ``.npy`` file (never whole in memory;
reused by later runs; not in the checkout) and read as a memory map. Each case is one
``wavetex encode`` process, end to end (reading, encoding, writing the .wct), with the
default selection (the PSNR target of the kind: image, volume), sampled every
:data:`SAMPLE_SECONDS` with psutil over the process tree (the command and any Dask worker
processes): the peak of the summed RSS, and of the summed anonymous memory (RSS - shared:
without the input's page cache, which the kernel can drop). Paths:

    whole   --tile none                         the whole-array encoder
    t1, t2  --workers 1 / 2                     tiled, a local cluster of threads
    p2      --workers 2 --processes             tiled, two worker processes

Columns: the size, samples, path, seconds, peak RSS and anonymous bytes, the CLI's memory
model for that path (``model``: :func:`wavetex.encoder.cli.tiled_memory`; for whole, its
least ``ENCODE_BYTES_PER_SAMPLE`` bound), ratio and PSNR from the container's stats, and
``same``: whether the container equals the whole-array encode's (the manifest but its
stats, so every blob's sha256; None where the whole encode did not run). A case the CLI
refuses (e.g. the whole-array encode beyond --max-memory) or that fails is a row with its
one line.
Writes OUT/scale.json and OUT/scale.md (default OUT: benchmarks/results) with the machine.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.bench import harness, probe
from wavetex.bench.datasets import DEFAULT_DATA, present, smooth_noise

SIZES_2D = (1024, 2048, 4096, 8192, 16384)
SIZES_3D = (128, 256, 512)
HUGE_2D, HUGE_3D = 65536, 2048
QUICK_2D, QUICK_3D = (64, 128), (16, 32)
PATHS = {  # name -> the flags of wavetex encode
    "whole": ("--tile", "none"),
    "t1": ("--workers", "1"),
    "t2": ("--workers", "2"),
    "p2": ("--workers", "2", "--processes"),
}
SAMPLE_SECONDS = 0.05
BAND_BYTES = 1 << 26  # input synthesis: rows (or slices) written at a time
COLUMNS = (
    "case",
    "samples",
    "path",
    "seconds",
    "peak_rss",
    "peak_anon",
    "model",
    "ratio",
    "psnr",
    "same",
    "error",
)
DEFAULT_WORK = Path(tempfile.gettempdir()) / "wavetex-scale"


def _mirror(n: int, period: int) -> NDArray[np.int64]:
    """Indices 0..n-1 into an axis of ``period``: its centre ``n`` where ``n`` is smaller,
    else the axis mirror-tiled (0..period-1, then back)."""
    if n <= period:
        return np.arange((period - n) // 2, (period - n) // 2 + n, dtype=np.int64)
    j = np.arange(n, dtype=np.int64) % (2 * period)
    return np.where(j < period, j, 2 * period - 1 - j)


def _picture(data: Path | None, dims: int) -> NDArray[np.uint8]:
    """The real pixels an input is tiled from: the first aerial photo (H, W, 3), or the
    brainmask volume (X, Y, Z, 1); smooth noise without the shared data."""
    from wavetex.encoder.readers import read_dataset

    if data is not None and dims == 2:
        path = sorted((data / "aerial").glob("*.JPG"))
        if path:
            return np.asarray(read_dataset(path[0]).data, np.uint8)
    if data is not None and dims == 3 and (data / "volume" / "brainmask.mgz").is_file():
        return np.asarray(read_dataset(data / "volume" / "brainmask.mgz").data, np.uint8)
    return smooth_noise((512,) * dims if dims == 2 else (64,) * 3, 3 if dims == 2 else 1)


def synthesize(path: Path, picture: NDArray[np.uint8], shape: tuple[int, ...]) -> Path:
    """``path`` (.npy, ``(*shape, C)`` uint8): ``picture`` mirror-tiled to ``shape``, written
    a band of the first axis at a time; kept when it is there already."""
    if path.is_file():
        return path
    channels = picture.shape[-1]
    tmp = path.with_suffix(".tmp.npy")
    out = np.lib.format.open_memmap(tmp, "w+", np.uint8, (*shape, channels))
    rest = [_mirror(n, p) for n, p in zip(shape[1:], picture.shape[1:-1], strict=True)]
    row = math.prod(shape[1:]) * channels
    step = max(1, BAND_BYTES // row)
    for start in range(0, shape[0], step):
        first = _mirror(shape[0], picture.shape[0])[start : start + step]
        band = picture[first]
        for axis, index in enumerate(rest, start=1):
            band = np.take(band, index, axis=axis)
        out[start : start + len(first)] = band
    out.flush()
    del out
    os.replace(tmp, path)
    return path


def tree_peak(cmd: Sequence[str], timeout: float) -> dict[str, Any]:
    """Run ``cmd``; its exit status, seconds, stderr's last line and the peaks of the RSS
    and anonymous memory summed over its process tree (psutil, every SAMPLE_SECONDS)."""
    import psutil  # type: ignore[import-untyped]  # the scale extra; no stubs

    started = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peaks = {"rss": 0, "anon": 0}
    done = threading.Event()

    def sample() -> None:
        try:
            root = psutil.Process(proc.pid)
        except psutil.Error:
            return
        while not done.is_set():
            rss = anon = 0
            try:
                family = [root, *root.children(recursive=True)]
            except psutil.Error:
                family = []
            for p in family:
                try:
                    m = p.memory_info()
                except psutil.Error:
                    continue
                rss, anon = rss + m.rss, anon + m.rss - m.shared
            peaks["rss"], peaks["anon"] = max(peaks["rss"], rss), max(peaks["anon"], anon)
            done.wait(SAMPLE_SECONDS)

    watcher = threading.Thread(target=sample, daemon=True)
    watcher.start()
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        err += f"\nwavetex: timed out after {timeout:.0f} s"
    finally:
        done.set()
        watcher.join()
    lines = [ln for ln in err.splitlines() if ln.startswith("wavetex")]
    return {
        "rc": proc.returncode,
        "seconds": time.perf_counter() - started,
        "peak_rss": peaks["rss"],
        "peak_anon": peaks["anon"],
        "stdout": out.strip(),
        "error": lines[-1] if lines else (err.strip().splitlines() or [""])[-1],
    }


def _model(path: str, shape: tuple[int, ...], channels: int) -> int:
    from wavetex.encoder.cli import ENCODE_BYTES_PER_SAMPLE, TiledRun, tiled_memory
    from wavetex.encoder.tiled import default_tile

    if path == "whole":
        return math.prod(shape) * channels * ENCODE_BYTES_PER_SAMPLE
    run = TiledRun(
        tile=default_tile(len(shape), channels),
        workers=int(PATHS[path][1]),
        processes="--processes" in PATHS[path],
        scheduler=None,
    )
    return tiled_memory(shape, channels, run)


def _manifest(path: Path) -> dict[str, Any]:
    from wavetex.encoder.container import Container

    return Container.open(path).manifest.to_json()


def run_case(source: Path, shape: tuple[int, ...], channels: int, kind: str, path: str,
             work: Path, timeout: float) -> dict[str, Any]:  # fmt: skip
    """One ``wavetex encode`` of ``source`` along ``path`` (:data:`PATHS`): a row."""
    out = work / f"{source.stem}-{path}.wct"
    out.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "wavetex.encoder", "encode", str(source), "-o", str(out),
           "--channels-last", "--kind", kind, *PATHS[path]]  # fmt: skip
    result = tree_peak(cmd, timeout)
    row: dict[str, Any] = {
        "case": "x".join(map(str, shape)) + (" RGB" if channels == 3 else ""),
        "samples": math.prod(shape) * channels,
        "path": path,
        "seconds": result["seconds"],
        "peak_rss": result["peak_rss"],
        "peak_anon": result["peak_anon"],
        "model": _model(path, shape, channels),
        "ratio": None,
        "psnr": None,
        "same": None,
        "error": None if result["rc"] == 0 else result["error"],
        "command": "wavetex " + " ".join(cmd[3:]),
    }
    if result["rc"] == 0:
        stats = _manifest(out)["stats"]
        row["ratio"], row["psnr"] = stats.get("ratio"), stats.get("psnr")
    harness.log(
        f"{row['case']} {path}: {row['seconds']:.1f} s, peak {row['peak_rss'] / 2**20:.0f} MiB"
        f" (anon {row['peak_anon'] / 2**20:.0f} MiB){'; ' + row['error'] if row['error'] else ''}"
    )
    return row


def _same_as_whole(rows: list[dict[str, Any]], work: Path, stem: str) -> None:
    """Each tiled row's ``same``: its container equals the whole encode's but the stats."""
    whole = work / f"{stem}-whole.wct"
    if not any(r["path"] == "whole" and r["error"] is None for r in rows):
        return
    reference = _manifest(whole)
    reference.pop("stats")
    for r in rows:
        if r["path"] != "whole" and r["error"] is None:
            m = _manifest(work / f"{stem}-{r['path']}.wct")
            m.pop("stats")
            r["same"] = m == reference


def cases(args: argparse.Namespace) -> list[tuple[int, int]]:
    """(dims, size) of every case this run measures."""
    out: list[tuple[int, int]] = []
    for dims, sizes, quick, huge in ((2, SIZES_2D, QUICK_2D, HUGE_2D),
                                     (3, SIZES_3D, QUICK_3D, HUGE_3D)):  # fmt: skip
        if args.only not in (None, f"{dims}d"):
            continue
        chosen = list(quick if args.quick else sizes)
        if args.sizes:
            chosen = [n for n in args.sizes if (n in sizes or n in quick or n == huge)]
        elif args.huge:
            chosen.append(huge)
        out += [(dims, n) for n in chosen]
    return out


def _bytes(n: int | None) -> str:
    return "" if not n else f"{n / 2**20:.0f} MiB"


def table(rows: list[dict[str, Any]]) -> str:
    """The markdown table of ``rows``."""
    head = "| case | samples | path | s | peak RSS | peak anon | model | ratio | PSNR | same |"
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        ratio = "" if r["ratio"] is None else f"{r['ratio']:.2f}"
        psnr = "" if r["psnr"] is None else f"{r['psnr']:.2f}"
        same = "" if r["same"] is None else ("yes" if r["same"] else "NO")
        seconds = f"{r['seconds']:.1f}"
        if r["error"] is not None:  # the CLI's up-front refusal, or a failure
            how = "refused" if "over the bound" in r["error"] else "failed"
            seconds = f"{how}: {r['error']}"
        lines.append(
            f"| {r['case']} | {r['samples']} | {r['path']} | {seconds} | "
            f"{_bytes(r['peak_rss'])} | {_bytes(r['peak_anon'])} | {_bytes(r['model'])} | "
            f"{ratio} | {psnr} | {same} |"
        )
    return "\n".join(lines) + "\n"


def speedups(rows: list[dict[str, Any]]) -> list[str]:
    """One line per case: seconds of t1 / t2 (and whole / t2) where both ran."""
    out = []
    for case in dict.fromkeys(r["case"] for r in rows):
        got = {r["path"]: r["seconds"] for r in rows if r["case"] == case and not r["error"]}
        if "t1" in got and "t2" in got:
            line = f"{case}: 1 -> 2 threads {got['t1'] / got['t2']:.2f}x"
            if "p2" in got:
                line += f", 1 thread -> 2 processes {got['t1'] / got['p2']:.2f}x"
            if "whole" in got:
                line += f", whole / t2 {got['whole'] / got['t2']:.2f}x"
            out.append(line)
    return out


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="wavetex encode: time and memory against size")
    p.add_argument("--quick", action="store_true", help="tiny sizes, for CI")
    p.add_argument("--huge", action="store_true", help="add 65536^2 RGB and 2048^3")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    p.add_argument("--out", type=Path, default=harness.RESULTS, help="where the JSON goes")
    p.add_argument("--work", type=Path, default=DEFAULT_WORK, help="inputs and containers")
    p.add_argument("--only", choices=("2d", "3d"), help="one of the two series")
    p.add_argument("--sizes", type=lambda t: [int(v) for v in t.split(",")],
                   help="these sizes of the series only (e.g. 16384)")  # fmt: skip
    p.add_argument("--paths", type=lambda t: t.split(","), default=list(PATHS),
                   help=f"of {','.join(PATHS)}")  # fmt: skip
    p.add_argument("--timeout", type=float, default=1800, help="seconds per case")
    args = p.parse_args(argv)
    unknown = set(args.paths) - set(PATHS)
    if unknown:
        p.error(f"unknown paths {sorted(unknown)}: use {', '.join(PATHS)}")
    args.data = args.data if present(args.data) else None
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    pictures: dict[int, NDArray[np.uint8]] = {}
    started = probe.load_average()
    for dims, size in cases(args):
        if dims not in pictures:
            pictures[dims] = _picture(args.data, dims)
        picture = pictures[dims]
        shape, channels = (size,) * dims, int(picture.shape[-1])
        stem = f"scale-{dims}d-{size}"
        source = synthesize(args.work / f"{stem}.npy", picture, shape)
        kind = "image" if dims == 2 else "volume"
        case_rows = [
            run_case(source, shape, channels, kind, path, args.work, args.timeout)
            for path in args.paths
        ]
        _same_as_whole(case_rows, args.work, stem)
        rows += case_rows
        for path in args.paths:
            (args.work / f"{stem}-{path}.wct").unlink(missing_ok=True)
    record: dict[str, Any] = {
        "meta": {
            "mode": "quick" if args.quick else "full",
            "machine": probe.machine(),
            "versions": probe.versions((*probe.PACKAGES, "dask", "distributed", "psutil")),
            "commit": probe.commit(),
            "date": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
            "data": str(args.data) if args.data else "absent: smooth noise",
            "load_start": started,
            "load_end": probe.load_average(),
            "sample_seconds": SAMPLE_SECONDS,
        },
        "columns": list(COLUMNS),
        "rows": rows,
        "speedups": speedups(rows),
    }
    meta = record["meta"]
    text = (
        f"# Scale: wavetex encode against input size\n\n{meta['machine']}; load "
        f"{meta['load_start']} .. {meta['load_end']}; commit {meta['commit']}; "
        f"data: {meta['data']}\n\n" + table(rows) + "\n" + "\n".join(record["speedups"]) + "\n"
    )
    harness.write_results(args.out, "scale", record, text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
