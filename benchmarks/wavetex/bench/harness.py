"""What the benchmark modules share to run: their options, a log with the elapsed time,
timing (median seconds; with the memory peak), the error of a reconstruction (the
library's own :mod:`wavetex.encoder.metrics`), a container cache shared by the sections,
and writing ``<name>.json`` with the machine, versions, commit and load averages."""

from __future__ import annotations

import argparse
import functools
import gc
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.bench import probe
from wavetex.bench.datasets import DEFAULT_DATA, Item, present, scales
from wavetex.encoder.metrics import measure_error, metric_name, peak_value

RESULTS = probe.CHECKOUT / "benchmarks" / "results"  # where full runs write by default
STARTED = time.perf_counter()


def log(msg: str) -> None:
    print(f"[{time.perf_counter() - STARTED:7.1f} s] {msg}", file=sys.stderr, flush=True)


def arguments(description: str, argv: list[str] | None = None) -> argparse.Namespace:
    """The ``wavetex bench`` sections' options: --quick, --data, --out, --work; ``data``
    None where the folder holds no shared data."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="small crops, for CI")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder")
    p.add_argument("--out", type=Path, required=True, help="where the JSON goes")
    p.add_argument("--work", type=Path, help="container cache shared by the sections")
    args = p.parse_args(argv)
    args.data = args.data if present(args.data) else None
    args.work = args.work or args.out / "work"
    args.work.mkdir(parents=True, exist_ok=True)
    return args


def meta(quick: bool, data: Path | None, **extra: Any) -> dict[str, Any]:
    """A result's ``meta``: mode, machine, versions, commit, date, data, load at start."""
    return {
        "mode": "quick" if quick else "full",
        "machine": probe.machine(),
        "versions": probe.versions(),
        "commit": probe.commit(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "data": str(data) if data else "absent: synthetic data only",
        "load_start": probe.load_average(),
        **extra,
    }


def rendered_meta(
    quick: bool, data: Path | None, commit: str, renderer: str | None, started: float, **extra: Any
) -> dict[str, Any]:
    """:func:`meta` of a run that renders: the commit at its start (the code it imported)
    and at its end, the GL renderer, the UTC date and the wall seconds since ``started``."""
    return meta(
        quick,
        data,
        commit=commit,
        commit_end=probe.commit(),
        gl_renderer=renderer,
        date=time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        wall_seconds=time.perf_counter() - started,
        **extra,
    )


def finish(out: Path, name: str, res: dict[str, Any]) -> None:
    """Write ``out/<name>.json`` with the wall time and the load at the end."""
    res["meta"]["wall_seconds"] = time.perf_counter() - STARTED
    res["meta"]["load_end"] = probe.load_average()
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(res, indent=1, default=_json_default) + "\n")
    log(f"wrote {out / name}.json")


def write_results(out: Path, name: str, record: dict[str, Any], text: str) -> None:
    """Write ``out/<name>.json`` (``record``) and ``out/<name>.md`` (``text``, the table)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(record, indent=1, default=_json_default) + "\n")
    (out / f"{name}.md").write_text(text)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON: {type(value)}")


# --- timing -----------------------------------------------------------------------------------


def median_seconds(fn: Callable[[], Any], repeats: int) -> tuple[Any, float, list[float]]:
    """(last result, median seconds, every run's seconds) of ``repeats`` runs of ``fn``."""
    times, result = [], None
    for _ in range(repeats):
        result = None
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return result, statistics.median(times), times


def proc_status() -> dict[str, int]:
    try:
        with open("/proc/self/status") as f:
            return {
                k: int(v.split()[0]) * 1024
                for k, v in (ln.split(":", 1) for ln in f)
                if k in ("VmRSS", "VmHWM")
            }
    except OSError:
        return {}


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets VmHWM to the current RSS (Linux)
        return True
    except OSError:
        return False


def measure(fn: Callable[[], Any], repeats: int = 1) -> tuple[Any, float, dict[str, int | None]]:
    """Run ``fn`` ``repeats`` times: (last result, median seconds, memory), memory = RSS before,
    the peak RSS during the runs (VmHWM, reset first) and the peak minus RSS before."""
    times: list[float] = []
    peak, before, result = 0, None, None
    for _ in range(repeats):
        result = None
        gc.collect()
        ok = _reset_peak()
        before = proc_status().get("VmRSS") if before is None else before
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
        peak = max(peak, (proc_status().get("VmHWM") or 0) if ok else 0)
    mem = {
        "rss_before": before,
        "peak": peak or None,
        "extra": peak - (before or 0) if peak else None,
    }
    return result, statistics.median(times), mem


# --- errors -----------------------------------------------------------------------------------


def errors(
    src: NDArray,
    rec: NDArray,
    peak: float | None = None,
    rows: int = 1 << 22,
    *,
    kind: str = "array",
    transform: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """rms, psnr (None: exact), max_abs_error and peak of ``rec`` against ``src``, in
    float64 (:func:`wavetex.encoder.metrics.measure_error`, about ``rows`` values at a
    time), in the library's metric for a wavetex ``kind`` coded with ``transform``;
    ``peak`` defaults to the library's (:func:`~wavetex.encoder.metrics.peak_value`)."""
    if peak is None:
        peak = peak_value(kind, src.dtype, src, transform=transform)
    metric = metric_name(kind, src.dtype, float(np.max(src)), transform)
    rec = rec.reshape(src.shape)
    step = max(1, rows // max(src[:1].size, 1))
    bands = ((i, rec[i : i + step]) for i in range(0, src.shape[0], step))
    return measure_error(src, bands, peak, transform=transform, metric=metric)


# --- containers -------------------------------------------------------------------------------


def encode_item(item: Item, **options: Any) -> tuple[Any, float]:
    """``encode(item.data, EncodeOptions(**options))`` with the item's metadata:
    (Encoded, seconds)."""
    from wavetex.encoder.encoding import EncodeOptions, encode

    t = time.perf_counter()
    encoded = encode(item.data, EncodeOptions(**options), **item.meta)
    return encoded, time.perf_counter() - t


def cached(work: Path, key: str, make: Callable[[], Any]) -> Any:
    """The container ``work/<key>.wct``, encoded by ``make()`` (an Encoded) when absent."""
    from wavetex.encoder.container import Container

    path = work / f"{key}.wct"
    if not path.exists():
        tmp = path.with_suffix(".tmp")
        make().write(str(tmp))
        os.replace(tmp, path)
    return Container.open(path)


def scale_containers(work: Path, data: Path | None, quick: bool) -> list[tuple[str, Any]]:
    """(name, container) of each scale dataset: from the cache, or encoded now."""

    def encoded(scale: Any) -> Any:
        return encode_item(scale.make(), threshold=scale.threshold)[0]

    return [
        (s.name, cached(work, s.key, functools.partial(encoded, s))) for s in scales(data, quick)
    ]
