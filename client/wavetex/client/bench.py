"""``wavetex bench``: every benchmark series in one run, one JSON, one report, plots.

    wavetex bench [--quick] [--data DIR] [--out DIR] [--only SECTION ...]

The measuring lives in the benchmark scripts of a source checkout (``benchmarks/`` beside
the package folders; an installed wheel has none and is refused in one line). Each
section runs as its own process, one after the other, so that each is timed alone and a
crash in one leaves the others standing:

==========  ======================  ====================================================
section     script                  what
==========  ======================  ====================================================
rd          bench_rd.py             PSNR against bits per texel: wavetex (f32/f16/u8,
                                    ratio and threshold) against BC1/BC7/BC4, JPEG 2000,
                                    ZFP, SVD and downsampling
speed       bench_speed.py          encode seconds and numpy/ONNX/GL samples per second
                                    against the error, per threshold
render      bench_render.py         ms per frame of the four scenes: all levels against
                                    the last 3, nearest against linear, early exit on/off
table1      sampler.py              the paper's Table 1 on this renderer
stream      bench_stream.py         bytes fetched and resident per view, against the
                                    dataset and the bytes its samples touch
==========  ======================  ====================================================

Output in ``--out`` (quick: a temporary folder unless given; full: benchmarks/results/
bench): ``<section>.json`` from each script, ``bench.json`` (all of them, the machine and
each section's wall time and status) and ``bench.md`` (the report), and the plots (PNG).
A full run without ``--out`` also writes the plots to docs/images/bench/ and the report
into docs/benchmarks.md (between its generated-part markers; the rest of that file is
kept; benchmarks/bench_report.py writes both). ``--only`` reruns some sections and keeps
the others' JSON from ``--out``.
Exit status: 0, 1 when a section failed (the report says which), 2 a user error.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from wavetex.encoder.cli import run_command
from wavetex.encoder.errors import InputError

# (name, script, title)
SECTIONS = (
    ("rd", "bench_rd.py", "Rate-distortion"),
    ("speed", "bench_speed.py", "Time against error"),
    ("render", "bench_render.py", "Rendering"),
    ("table1", "sampler.py", "The paper's Table 1"),
    ("stream", "bench_stream.py", "Streaming"),
)
SCRIPTS = tuple(s[1] for s in SECTIONS)
TIMEOUT = {"quick": 900, "full": 3600}


def checkout() -> Path:
    """The source checkout this package runs from (benchmarks/ beside client/)."""
    root = Path(__file__).resolve().parents[3]
    if not all((root / "benchmarks" / s).is_file() for s in (*SCRIPTS, "bench_report.py")):
        raise InputError(
            f"wavetex bench runs the benchmark scripts of a source checkout, and {root} has "
            "no benchmarks/: install from a clone (pip install -e .)"
        )
    return root


def run_section(root: Path, name: str, script: str, out: Path, args: argparse.Namespace,
                work: Path) -> dict[str, Any]:  # fmt: skip
    """Run one section's script: its status, wall time and (on failure) stderr's tail."""
    cmd = [sys.executable, str(root / "benchmarks" / script), "--out", str(out)]
    if args.quick:
        cmd.append("--quick")
    if script != "sampler.py":
        cmd += ["--data", str(args.data), "--work", str(work)]
    print(f"wavetex bench: {name} ({script}) ...", file=sys.stderr, flush=True)
    started = time.perf_counter()
    log = out / f"{name}.log"
    with open(log, "w") as f:
        try:
            r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, text=True,
                               timeout=TIMEOUT["quick" if args.quick else "full"])  # fmt: skip
            code = r.returncode
        except subprocess.TimeoutExpired:
            code = -1
    seconds = time.perf_counter() - started
    produced = out / f"{'sampler' if name == 'table1' else name}.json"
    ok = code == 0 and produced.exists()
    tail = "" if ok else " | ".join(log.read_text(errors="replace").splitlines()[-8:])
    print(f"wavetex bench: {name} {'done' if ok else 'FAILED'} in {seconds:.0f} s",
          file=sys.stderr, flush=True)  # fmt: skip
    return {"section": name, "script": script, "seconds": seconds, "ok": ok, "error": tail}


def load(out: Path, name: str) -> dict[str, Any] | None:
    path = out / f"{'sampler' if name == 'table1' else name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def bench_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="wavetex bench", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small crops: a few minutes (CI)")
    p.add_argument("--data", type=Path, help="the shared data folder (default ../shared/data)")
    p.add_argument("--out", type=Path, help="output folder (see above)")
    p.add_argument("--only", nargs="+", choices=[s[0] for s in SECTIONS], help="sections")
    args = p.parse_args(argv)

    def body() -> int:
        root = checkout()
        args.data = args.data or root.parent / "shared" / "data"
        docs = args.out is None and not args.quick
        out = args.out or (
            Path(tempfile.mkdtemp(prefix="wavetex-bench-"))
            if args.quick
            else root / "benchmarks" / "results" / "bench"
        )
        out.mkdir(parents=True, exist_ok=True)
        plots = root / "docs" / "images" / "bench" if docs else out / "plots"
        previous = json.loads((out / "bench.json").read_text()) if args.only and (
            out / "bench.json").exists() else {}  # fmt: skip
        runs = {r["section"]: r for r in previous.get("runs", [])}
        started = time.perf_counter()
        load_start = " ".join(f"{v:.2f}" for v in os.getloadavg())
        work = Path(tempfile.mkdtemp(prefix="wavetex-bench-work-"))
        try:
            for name, script, _ in SECTIONS:
                if args.only is None or name in args.only:
                    runs[name] = run_section(root, name, script, out, args, work)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        bench_report = report_module(root)
        res = {
            "meta": {
                "mode": "quick" if args.quick else "full",
                "date": time.strftime("%Y-%m-%d %H:%M"),
                "command": "wavetex bench" + (" --quick" if args.quick else ""),
                "wall_seconds": time.perf_counter()
                - started
                + sum(r["seconds"] for n, r in runs.items() if args.only and n not in args.only),
                "load_start": load_start,
                "load_end": " ".join(f"{v:.2f}" for v in os.getloadavg()),
            },
            "runs": [runs[n] for n, _, _ in SECTIONS if n in runs],
            "sections": {n: load(out, n) for n, _, _ in SECTIONS},
        }
        res["meta"].update(bench_report.machine_meta(res["sections"]))
        figures = bench_report.plots(res, plots)
        res["plots"] = [str(f.relative_to(plots)) for f in figures]
        (out / "bench.json").write_text(json.dumps(res, indent=1) + "\n")
        text = bench_report.markdown(res, plots, out)
        (out / "bench.md").write_text(text)
        if docs:
            bench_report.update_docs(root / "docs" / "benchmarks.md", res, plots)
        failed = [r["section"] for r in res["runs"] if not r["ok"]]
        print(f"wavetex bench: wrote {out / 'bench.md'}, {out / 'bench.json'} and "
              f"{len(figures)} plots in {plots}" + (f"; FAILED: {', '.join(failed)}" if failed
                                                     else ""))  # fmt: skip
        return 1 if failed else 0

    return run_command(body)


def report_module(root: Path) -> Any:
    """benchmarks/bench_report.py of the checkout: the report and the plots."""
    spec = importlib.util.spec_from_file_location(
        "wavetex_bench_report", root / "benchmarks" / "bench_report.py"
    )
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
