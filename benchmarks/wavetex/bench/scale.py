"""Scale benchmark: time and peak memory of ``wavetex encode`` against the input's size
(issue 14), the plot of both, and the 1 -> 2 worker speedup side by side.

    .venv/bin/python -m wavetex.bench.scale [--quick] [--huge] [--sizes N,N,...]
        [--only 2d|3d] [--paths default,whole,t1,t2,p2] [--work DIR] [--out DIR]
        [--name NAME] [--merge A.json,...] [--no-run] [--plot FILE.svg] [--plot-paths P,...]
        [--timeout S] [--input zarr|npy] [--keep-inputs]

Inputs, synthesized from real pixels where the shared data is there (else smooth noise):

- 2D RGB uint8, 1024^2 to 16384^2 (``--huge`` adds 32768^2 and 65536^2, 12 GiB; quick:
  64^2, 128^2): the first aerial photo (../shared/data/aerial, 3456 x 4608 as read) mirror-tiled;
- 3D uint8, 128^3 to 1024^3 (``--huge`` adds 2048^3, 8 GiB; quick: 16^3, 32^3):
  volume/brainmask.mgz (256^3 T1 MRI) mirror-tiled.

Each is written chunk by chunk into ``--work`` (default a temporary folder, never the
checkout) as an uncompressed Zarr v3 array of shape ``(*shape, C)``, chunked like the
default tile (1024^2 x 3, 128^3 x 1), so a tile reads its own chunks; never whole in
memory. The ``--huge`` inputs are kept for later runs (they take minutes to write); the
others are deleted after their case (``--keep-inputs`` keeps them). ``--input npy`` writes
a ``.npy`` file read as a memory map instead.

Each case is one fresh ``wavetex encode`` process, end to end (reading, encoding, writing
the .wct), with the default selection (the PSNR target of the kind: image, volume),
sampled every :data:`SAMPLE_SECONDS` with psutil over the process tree (the command and
any Dask worker processes): the peak of the summed RSS, and of the summed anonymous memory
(RSS - shared). Its stderr is a pseudo-terminal, so the CLI's progress bar runs and a case
stopped at ``--timeout`` says how far it got. Paths:

    default  (no flags)                          --tile auto: whole up to 2^28 samples,
                                                 tiled beyond on a local cluster
    whole    --tile none                         the whole-array encoder
    t1, t2   --workers 1 / 2                     tiled, a local cluster of threads
    p2       --workers 2 --processes             tiled, two worker processes

Columns: the size, samples, path, ``mode`` (what the CLI ran: whole, or its tiled note),
seconds, peak RSS and anonymous bytes, the CLI's memory model for that path (``model``:
:func:`wavetex.encoder.cli.tiled_memory`; for whole, its least ``ENCODE_BYTES_PER_SAMPLE``
bound), ratio and PSNR from the container's stats, ``same`` (the container equals the
whole-array encode's but for the stats, i.e. every blob's sha256; None where the whole
encode did not run), the load averages at the case's start and end, the commit, and
``disk_peak``: the most the free disk of the work folder and the temporary folder fell
during the case (the output and the tiled encoder's spill). A case the CLI refuses or
that fails is a row with its one line; one that runs past ``--timeout``, or leaves less
than ``--min-free`` disk free (the machine may be shared; the spill may take all but
8 GiB), is stopped with its workers, with the peak it had reached and its last progress.

Writes OUT/NAME.json and OUT/NAME.md (default benchmarks/results/scale.*), and with
``--plot`` a figure of seconds and peak RSS against samples (log-log, the 2D and 3D
series per path, the 2 GiB target line). ``--merge`` adds the rows of earlier results
(a row of this run replaces the same case and path); ``--no-run`` runs nothing, so the
table and plot of several runs can be made in one place.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import math
import os
import pty
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.bench import harness, probe
from wavetex.bench.datasets import DEFAULT_DATA, present, smooth_noise

SIZES_2D = (1024, 2048, 4096, 8192, 16384)
SIZES_3D = (128, 256, 512, 1024)
HUGE_2D, HUGE_3D = (32768, 65536), (2048,)
QUICK_2D, QUICK_3D = (64, 128), (16, 32)
PATHS = {  # name -> the flags of wavetex encode
    "default": (),
    "whole": ("--tile", "none"),
    "t1": ("--workers", "1"),
    "t2": ("--workers", "2"),
    "p2": ("--workers", "2", "--processes"),
}
SAMPLE_SECONDS = 0.05
DISK_SECONDS = 1.0  # how often the free disk is looked at
MIN_FREE = 12 << 30  # a case is stopped when its disks have less free (the machine is shared)
BAND_BYTES = 1 << 26  # input synthesis: the most bytes generated and written at a time
TARGET_PEAK = 2 << 30  # issue 14: 65536^2 RGB and 2048^3 u8 within 2 GiB, all processes
COLUMNS = (
    "case",
    "samples",
    "path",
    "mode",
    "seconds",
    "peak_rss",
    "peak_anon",
    "model",
    "ratio",
    "psnr",
    "same",
    "error",
    "load_start",
    "load_end",
    "commit",
    "disk_peak",
)
DEFAULT_WORK = Path(tempfile.gettempdir()) / "wavetex-scale"
TILED_NOTE = re.compile(r"; tiled: (\d+) tiles of (\d+) texels per axis on (.+)$")
PROGRESS = re.compile(r"([^\r\n]*?)\s*[^\s]*\s+(\d+)%\s+(\S+)\s*$")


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


def input_chunks(shape: tuple[int, ...], channels: int) -> tuple[int, ...]:
    """The Zarr chunk of an input ``(*shape, channels)``: the default tile per axis (so a
    tile reads whole chunks), all channels."""
    from wavetex.encoder.tiled import default_tile

    tile = default_tile(len(shape), channels)
    return (*(min(tile, n) for n in shape), channels)


def _blocks(
    shape: tuple[int, ...], chunks: tuple[int, ...], limit: int
) -> Iterator[tuple[slice, ...]]:
    """Chunk-aligned blocks covering ``shape``: a chunk's extent along the first axis, as
    many chunks along the second as fit ``limit`` bytes (uint8), the other axes whole."""
    rest = math.prod(shape[2:])
    across = max(chunks[1], (limit // max(1, chunks[0] * rest)) // chunks[1] * chunks[1])
    for a in range(0, shape[0], chunks[0]):
        for b in range(0, shape[1], across):
            yield (slice(a, min(a + chunks[0], shape[0])), slice(b, min(b + across, shape[1])))


def synthesize(path: Path, picture: NDArray[np.uint8], shape: tuple[int, ...]) -> Path:
    """``path`` (uint8, ``(*shape, C)``): ``picture`` (``(*axes, C)``) mirror-tiled to
    ``shape``, written a block at a time (:data:`BAND_BYTES` at most); a ``.zarr`` path is
    an uncompressed Zarr v3 array chunked by :func:`input_chunks`, else a ``.npy`` file.
    Written under a temporary name and renamed, so a path that is there is whole: kept."""
    if path.exists():
        return path
    channels = int(picture.shape[-1])
    full = (*shape, channels)
    index = [_mirror(n, p) for n, p in zip(shape, picture.shape[:-1], strict=True)]
    tmp = path.with_name(path.name + ".partial")
    if tmp.is_dir():
        shutil.rmtree(tmp)
    tmp.unlink(missing_ok=True)
    if path.suffix == ".zarr":
        import zarr

        chunks = input_chunks(shape, channels)
        out: Any = zarr.create_array(store=str(tmp), shape=full, chunks=chunks, dtype="uint8",
                                     compressors=None, zarr_format=3, fill_value=0)  # fmt: skip
    else:
        chunks = full
        out = np.lib.format.open_memmap(tmp, "w+", np.uint8, full)
    if len(shape) == 1:
        out[:] = picture[index[0]]
    else:
        for block in _blocks(shape, chunks[:-1] if path.suffix == ".zarr" else
                             (max(1, BAND_BYTES // (math.prod(full[1:]))), shape[1]),
                             BAND_BYTES // channels):  # fmt: skip
            picks = [index[0][block[0]], index[1][block[1]], *index[2:]]
            out[block] = picture[np.ix_(*picks, np.arange(channels))]
    if path.suffix != ".zarr":
        out.flush()
    del out
    os.replace(tmp, path)
    return path


def is_huge(dims: int, size: int) -> bool:
    """Whether the input of ``size`` per axis in ``dims`` dimensions is one of the
    ``--huge`` ones (kept between runs)."""
    return size in (HUGE_2D if dims == 2 else HUGE_3D)


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def tree_peak(cmd: Sequence[str], timeout: float, *, terminal: bool = False,
              disks: Sequence[Path] = (), min_free: int = 0) -> dict[str, Any]:  # fmt: skip
    """Run ``cmd``; its exit status, seconds, stderr's last line and the peaks of the RSS
    and anonymous memory summed over its process tree (psutil, every SAMPLE_SECONDS).
    ``terminal``: stderr is a pseudo-terminal (the CLI then draws its progress bar), and
    ``progress`` is the last one it drew. ``disks``: folders whose file systems are watched
    (every :data:`DISK_SECONDS`): ``disk_peak`` is the most their free space fell below
    its start (the output, the spill), and the command is stopped, its tree with it, once
    one has less than ``min_free`` bytes free (the machine is shared)."""
    import psutil  # type: ignore[import-untyped]  # the scale extra; no stubs

    def free() -> int:
        return min((shutil.disk_usage(d).free for d in disks), default=0)

    started = time.perf_counter()
    free_start = free()
    stop = {"disk": False, "least": free_start}
    master = slave = -1
    if terminal:
        master, slave = pty.openpty()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE,
                            stderr=slave if terminal else subprocess.PIPE, text=True)  # fmt: skip
    peaks = {"rss": 0, "anon": 0}
    done = threading.Event()
    chunks: list[bytes] = []

    def sample() -> None:
        try:
            root = psutil.Process(proc.pid)
        except psutil.Error:
            return
        checked = -math.inf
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
            if disks and time.perf_counter() - checked >= DISK_SECONDS:
                checked = time.perf_counter()
                stop["least"] = min(stop["least"], free())
                if stop["least"] < min_free and not stop["disk"]:
                    stop["disk"] = True
                    _kill_tree(proc.pid)
            done.wait(SAMPLE_SECONDS)

    def drain() -> None:  # the pseudo-terminal's output, until the child closes it
        while True:
            try:
                got = os.read(master, 65536)
            except OSError as exc:  # EIO: every writer closed
                if exc.errno == errno.EIO:
                    return
                raise
            if not got:
                return
            chunks.append(got)

    watcher = threading.Thread(target=sample, daemon=True)
    watcher.start()
    reader = None
    if terminal:
        os.close(slave)
        reader = threading.Thread(target=drain, daemon=True)
        reader.start()
    timed_out = False
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        _kill_tree(proc.pid)
        out, err = proc.communicate()
    finally:
        done.set()
        watcher.join()
        if reader is not None:
            reader.join(timeout=10)
            os.close(master)
    if terminal:
        err = b"".join(chunks).decode("utf-8", "replace")
    err = err or ""
    lines = [ln.strip() for ln in re.split(r"[\r\n]", err) if ln.strip()]
    progress = next((ln for ln in reversed(lines) if PROGRESS.match(ln) and "%" in ln), "")
    said = [ln for ln in lines if ln.startswith("wavetex")]
    error = said[-1] if said else (lines[-1] if lines else "")
    so_far = f" (progress: {_progress(progress)})" if progress else ""
    if timed_out:
        error = f"wavetex: timed out after {timeout:.0f} s{so_far}"
    elif stop["disk"]:
        error = f"wavetex: stopped: under {min_free / 2**30:.0f} GiB of disk free{so_far}"
    return {
        "rc": proc.returncode,
        "seconds": time.perf_counter() - started,
        "peak_rss": peaks["rss"],
        "peak_anon": peaks["anon"],
        "stdout": out.strip(),
        "error": error,
        "progress": _progress(progress),
        "timed_out": timed_out,
        "disk_peak": max(0, free_start - stop["least"]) if disks else None,
    }


def _kill_tree(pid: int) -> None:
    """Kill ``pid`` and its descendants (the Dask workers), the children first."""
    import psutil

    try:
        root = psutil.Process(pid)
        family = [*root.children(recursive=True), root]
    except psutil.Error:
        return
    for p in family:
        with contextlib.suppress(psutil.Error):
            p.kill()


def _progress(line: str) -> str:
    """A tqdm line (``stage   |####  | 42% 0:01:10``) as ``stage 42% at 0:01:10``."""
    m = PROGRESS.match(line)
    if not m:
        return line
    stage = m.group(1).split("|")[0].strip()
    return f"{stage} {m.group(2)}% at {m.group(3)}".strip()


def _model(path: str, shape: tuple[int, ...], channels: int) -> int:
    from wavetex.encoder.cli import ENCODE_BYTES_PER_SAMPLE, TiledRun, tiled_memory
    from wavetex.encoder.options import TILED_SAMPLES
    from wavetex.encoder.tiled import default_tile

    samples = math.prod(shape) * channels
    if path == "whole" or (path == "default" and samples <= TILED_SAMPLES):
        return samples * ENCODE_BYTES_PER_SAMPLE
    flags = PATHS[path]
    run = TiledRun(
        tile=default_tile(len(shape), channels),
        workers=int(flags[1]) if flags else (os.cpu_count() or 1),
        processes="--processes" in flags,
        scheduler=None,
    )
    return tiled_memory(shape, channels, run)


def _manifest(path: Path) -> dict[str, Any]:
    from wavetex.encoder.container import Container

    return Container.open(path).manifest.to_json()


def mode_of(stdout: str) -> str:
    """What the CLI ran, from its summary line: ``whole``, or ``tiled: N tiles of T on X``."""
    last = stdout.strip().splitlines()[-1] if stdout.strip() else ""
    m = TILED_NOTE.search(last)
    return f"tiled: {m.group(1)} tiles of {m.group(2)} on {m.group(3)}" if m else "whole"


def case_name(shape: tuple[int, ...], channels: int) -> str:
    return "x".join(map(str, shape)) + (" RGB" if channels == 3 else "")


def run_case(source: Path, shape: tuple[int, ...], channels: int, kind: str, path: str,
             work: Path, timeout: float, commit: str = "",
             min_free: int = MIN_FREE) -> dict[str, Any]:  # fmt: skip
    """One ``wavetex encode`` of ``source`` along ``path`` (:data:`PATHS`): a row."""
    out = work / f"{source.stem}-{path}.wct"
    out.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "wavetex.encoder", "encode", str(source), "-o", str(out),
           "--channels-last", "--kind", kind, *PATHS[path]]  # fmt: skip
    load_start = probe.load_average()
    disks = (work, Path(tempfile.gettempdir()))  # the output, and the spill
    result = tree_peak(cmd, timeout, terminal=True, disks=disks, min_free=min_free)
    row: dict[str, Any] = {
        "case": case_name(shape, channels),
        "samples": math.prod(shape) * channels,
        "path": path,
        "mode": mode_of(result["stdout"]) if result["rc"] == 0 else None,
        "seconds": result["seconds"],
        "peak_rss": result["peak_rss"],
        "peak_anon": result["peak_anon"],
        "model": _model(path, shape, channels),
        "ratio": None,
        "psnr": None,
        "same": None,
        "error": None if result["rc"] == 0 else result["error"],
        "load_start": load_start,
        "load_end": probe.load_average(),
        "commit": commit,
        "disk_peak": result["disk_peak"],
        "command": "wavetex " + " ".join(cmd[3:]),
    }
    if result["rc"] == 0:
        stats = _manifest(out)["stats"]
        row["ratio"], row["psnr"] = stats.get("ratio"), stats.get("psnr")
    harness.log(
        f"{row['case']} {path}: {row['seconds']:.1f} s, peak {row['peak_rss'] / 2**20:.0f} MiB"
        f" (anon {row['peak_anon'] / 2**20:.0f} MiB), load {load_start}"
        f"{'; ' + row['error'] if row['error'] else ''}"
    )
    return row


def _same_as_whole(rows: list[dict[str, Any]], work: Path, stem: str) -> None:
    """Each tiled row's ``same``: its container equals the whole encode's but the stats."""
    whole = next((r for r in rows if r["error"] is None and r["mode"] == "whole"), None)
    if whole is None:
        return
    reference = _manifest(work / f"{stem}-{whole['path']}.wct")
    reference.pop("stats")
    for r in rows:
        if r is not whole and r["error"] is None and r["mode"] != "whole":
            m = _manifest(work / f"{stem}-{r['path']}.wct")
            m.pop("stats")
            r["same"] = m == reference


def cases(args: argparse.Namespace) -> list[tuple[int, int]]:
    """(dims, size) of every case this run measures. ``--sizes`` items are ``N`` (every
    series that has that size: 1024 is 1024^2 RGB and 1024^3) or ``2d:N`` / ``3d:N``; the
    quick sizes only with ``--quick``."""
    out: list[tuple[int, int]] = []
    for dims, sizes, quick, huge in ((2, SIZES_2D, QUICK_2D, HUGE_2D),
                                     (3, SIZES_3D, QUICK_3D, HUGE_3D)):  # fmt: skip
        if args.only not in (None, f"{dims}d"):
            continue
        chosen = list(quick if args.quick else sizes)
        if args.sizes:
            known = (*(quick if args.quick else ()), *sizes, *huge)
            chosen = [n for d, n in args.sizes if d in (None, dims) and n in known]
        elif args.huge:
            chosen += huge
        out += [(dims, n) for n in chosen]
    return out


def _size(text: str) -> tuple[int | None, int]:
    """A ``--sizes`` item: ``N``, ``2d:N`` or ``3d:N`` -> (dims or None, N)."""
    series, _, n = text.strip().rpartition(":")
    if series not in ("", "2d", "3d"):
        raise argparse.ArgumentTypeError(f"{text!r}: a size is N, 2d:N or 3d:N")
    return (int(series[0]) if series else None), int(n)


def _bytes(n: int | None) -> str:
    return "" if not n else f"{n / 2**20:.0f} MiB"


def table(rows: list[dict[str, Any]]) -> str:
    """The markdown table of ``rows``."""
    head = ("| case | samples | path | mode | s | peak RSS | peak anon | model | disk | ratio "
            "| PSNR | same | load |")  # fmt: skip
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        ratio = "" if r["ratio"] is None else f"{r['ratio']:.2f}"
        psnr = "" if r["psnr"] is None else f"{r['psnr']:.2f}"
        same = "" if r["same"] is None else ("yes" if r["same"] else "NO")
        seconds = f"{r['seconds']:.1f}"
        if r["error"] is not None:  # the CLI's up-front refusal, a failure, a timeout
            how = ("refused" if "over the bound" in r["error"] else
                   "stopped" if "timed out" in r["error"] or "stopped:" in r["error"] else
                   "failed")  # fmt: skip
            seconds = f"{how} at {r['seconds']:.0f} s: {r['error']}"
        lines.append(
            f"| {r['case']} | {r['samples']} | {r['path']} | {r.get('mode') or ''} | {seconds} "
            f"| {_bytes(r['peak_rss'])} | {_bytes(r['peak_anon'])} | {_bytes(r['model'])} | "
            f"{_bytes(r.get('disk_peak'))} | {ratio} | {psnr} | {same} | "
            f"{r.get('load_start') or ''} |"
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


def merge(rows: list[dict[str, Any]], files: Sequence[Path]) -> list[dict[str, Any]]:
    """The rows of the results ``files`` (oldest first) and then ``rows``, a later row
    replacing an earlier of the same case and path; a row without its own load or commit
    takes its file's."""
    by_key: dict[tuple[str, str], dict[str, Any]] = {}
    for file in files:
        record = json.loads(Path(file).read_text())
        meta = record.get("meta", {})
        for r in record["rows"]:
            r = {c: None for c in COLUMNS} | r
            r["load_start"] = r["load_start"] or meta.get("load_start")
            r["load_end"] = r["load_end"] or meta.get("load_end")
            r["commit"] = r["commit"] or meta.get("commit")
            r["from"] = str(file)
            by_key[(r["case"], r["path"])] = r
    for r in rows:
        by_key[(r["case"], r["path"])] = r
    return sorted(by_key.values(), key=lambda r: (r["case"].count("x"), r["samples"], r["path"]))


def plot(rows: list[dict[str, Any]], path: Path, paths: Sequence[str] | None = None) -> Path:
    """``path`` (.svg or .png): seconds and peak RSS (all processes summed) against the
    input's samples, log-log, one series per dimension and path (of ``paths``, default
    all); the 2 GiB target line. A row stopped or failed is an open marker at what it had
    reached (a lower bound)."""
    import matplotlib

    matplotlib.use("Agg")
    matplotlib.rcParams["svg.fonttype"] = "none"  # text stays text: smaller, searchable
    import matplotlib.pyplot as plt
    from matplotlib import ticker

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.4))
    series: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        if paths is not None and r["path"] not in paths:
            continue
        dims = "3D u8" if r["case"].count("x") == 2 else "2D RGB u8"
        series.setdefault(f"{dims}, {r['path']}", []).append(r)
    markers = iter("osD^v<>")
    for label, got in series.items():
        got.sort(key=lambda r: r["samples"])
        marker = next(markers, "o")
        for axis, key, unit in ((left, "seconds", 1), (right, "peak_rss", 2**30)):
            ok = [r for r in got if r["error"] is None]
            xs, ys = [r["samples"] for r in ok], [r[key] / unit for r in ok]
            line = axis.plot(xs, ys, marker=marker, label=label)
            bad = [r for r in got if r["error"] is not None and r[key]]
            if bad:
                axis.plot([r["samples"] for r in bad], [r[key] / unit for r in bad],
                          marker=marker, linestyle="none", markerfacecolor="none",
                          color=line[0].get_color(), label=f"{label}: stopped/failed")  # fmt: skip
    right.axhline(TARGET_PEAK / 2**30, color="red", linestyle="--", linewidth=1,
                  label="target: 2 GiB")  # fmt: skip
    left.axhline(30, color="grey", linestyle=":", linewidth=1, label="target: 30 s (16384² RGB)")
    for axis, what in ((left, "seconds, end to end"), (right, "peak RSS, all processes (GiB)")):
        axis.set_xscale("log")
        axis.set_yscale("log")
        plain = ticker.FuncFormatter(lambda v, _: f"{v:g}")  # 2, not 2 x 10^0
        axis.yaxis.set_major_formatter(plain)
        axis.yaxis.set_minor_formatter(plain)
        axis.set_xlabel("input samples (texels x channels)")
        axis.set_ylabel(what)
        axis.grid(True, which="both", alpha=0.3)
        axis.legend(fontsize=7)
    fig.suptitle("wavetex encode: time and peak memory against input size")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="wavetex encode: time and memory against size")
    p.add_argument("--quick", action="store_true", help="tiny sizes, for CI")
    p.add_argument("--huge", action="store_true", help="add 32768^2, 65536^2 RGB and 2048^3")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    p.add_argument("--out", type=Path, default=harness.RESULTS, help="where the JSON goes")
    p.add_argument("--name", default="scale", help="OUT/NAME.json and OUT/NAME.md")
    p.add_argument("--work", type=Path, default=DEFAULT_WORK, help="inputs and containers")
    p.add_argument("--input", choices=("zarr", "npy"), default="zarr", help="input format")
    p.add_argument("--keep-inputs", action="store_true", help="keep every synthesized input")
    p.add_argument("--only", choices=("2d", "3d"), help="one of the two series")
    p.add_argument("--sizes", type=lambda t: [_size(v) for v in t.split(",")],
                   help="these sizes only: N (each series with it), 2d:N or 3d:N "
                   "(e.g. 2d:16384,3d:1024)")  # fmt: skip
    p.add_argument("--paths", type=lambda t: t.split(","), default=["default"],
                   help=f"of {','.join(PATHS)} (default: default)")  # fmt: skip
    p.add_argument("--timeout", type=float, default=3600, help="seconds per case")
    p.add_argument("--min-free", type=lambda t: int(float(t) * 2**30), default=MIN_FREE,
                   help=f"GiB: stop a case below this free disk ({MIN_FREE >> 30})")  # fmt: skip
    p.add_argument("--merge", type=lambda t: [Path(v) for v in t.split(",")], default=[],
                   help="earlier results (JSON) whose rows join this run's")  # fmt: skip
    p.add_argument("--no-run", action="store_true", help="measure nothing: merge and plot")
    p.add_argument("--plot", type=Path, help="write the figure here (.svg or .png)")
    p.add_argument("--plot-paths", type=lambda t: t.split(","),
                   help="the paths the figure shows (default: every path)")  # fmt: skip
    args = p.parse_args(argv)
    unknown = set(args.paths) - set(PATHS)
    if unknown:
        p.error(f"unknown paths {sorted(unknown)}: use {', '.join(PATHS)}")
    missing = [str(f) for f in args.merge if not f.is_file()]
    if missing:
        p.error(f"no such results file: {', '.join(missing)}")
    args.data = args.data if present(args.data) else None
    return args


def _need_disk(work: Path, nbytes: int) -> None:
    free = shutil.disk_usage(work).free
    if free < nbytes + (4 << 30):
        raise SystemExit(
            f"wavetex.bench.scale: {work} has {free / 2**30:.1f} GiB free; the input needs "
            f"{nbytes / 2**30:.1f} GiB and 4 GiB to spare"
        )


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    pictures: dict[int, NDArray[np.uint8]] = {}
    started = probe.load_average()
    commit = probe.commit()
    for dims, size in [] if args.no_run else cases(args):
        if dims not in pictures:
            pictures[dims] = _picture(args.data, dims)
        picture = pictures[dims]
        shape, channels = (size,) * dims, int(picture.shape[-1])
        stem = f"scale-{dims}d-{size}"
        source = args.work / f"{stem}.{args.input}"
        if not source.exists():
            _need_disk(args.work, math.prod(shape) * channels)
            t0 = time.perf_counter()
            synthesize(source, picture, shape)
            harness.log(f"{source.name}: written in {time.perf_counter() - t0:.1f} s")
        kind = "image" if dims == 2 else "volume"
        case_rows = [
            run_case(
                source, shape, channels, kind, path, args.work, args.timeout, commit, args.min_free
            )
            for path in args.paths
        ]
        _same_as_whole(case_rows, args.work, stem)
        rows += case_rows
        for path in args.paths:
            (args.work / f"{stem}-{path}.wct").unlink(missing_ok=True)
        if not (args.keep_inputs or is_huge(dims, size)):
            _remove(source)
    rows = merge(rows, args.merge)
    record: dict[str, Any] = {
        "meta": {
            "mode": "quick" if args.quick else "full",
            "machine": probe.machine(),
            "versions": probe.versions((*probe.PACKAGES, "dask", "distributed", "psutil", "zarr")),
            "commit": commit,
            "date": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
            "data": str(args.data) if args.data else "absent: smooth noise",
            "input": f"{args.input} (uncompressed), synthesized under {args.work}",
            "load_start": started,
            "load_end": probe.load_average(),
            "sample_seconds": SAMPLE_SECONDS,
            "merged": [str(f) for f in args.merge],
        },
        "columns": list(COLUMNS),
        "rows": rows,
        "speedups": speedups(rows),
    }
    meta = record["meta"]
    text = (
        f"# Scale: wavetex encode against input size\n\n{meta['machine']}; load "
        f"{meta['load_start']} .. {meta['load_end']}; commit {meta['commit']}; "
        f"data: {meta['data']}; input: {meta['input']}"
        + (f"; rows merged from {', '.join(meta['merged'])}" if meta["merged"] else "")
        + "\n\n"
        + table(rows)
        + "\n"
        + "\n".join(record["speedups"])
        + "\n"
    )
    harness.write_results(args.out, args.name, record, text)
    if args.plot is not None:
        plot(rows, args.plot, args.plot_paths)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
