"""``wavetex bench``: every benchmark series in one run, one JSON, one report, plots.

    wavetex bench [--quick] [--data DIR] [--out DIR] [--only SECTION ...]

Each section is a module of this package, run as its own process (``python -m
wavetex.bench.<module>``), one after the other, so that each is timed alone and a crash in
one leaves the others standing:

==========  ======================  ====================================================
section     module                  what
==========  ======================  ====================================================
rd          wavetex.bench.rd        PSNR against bits per texel: wavetex (f32/f16/u8,
                                    ratio and threshold) against BC1/BC7/BC4, JPEG 2000,
                                    ZFP, SVD and downsampling
speed       wavetex.bench.speed     encode seconds and numpy/ONNX/GL samples per second
                                    against the error, per threshold
render      wavetex.bench.render    ms per frame of the four scenes: all levels against
                                    the last 3, nearest against linear, early exit on/off
table1      wavetex.bench.sampler   the paper's Table 1 on this renderer
stream      wavetex.bench.stream    bytes fetched and resident per view, against the
                                    dataset and the bytes its samples touch
levels      wavetex.bench.levels    where the bytes and the error go: per node level and
                                    channel class, bytes of coefficients, child words and
                                    base, and the error each level leaves (dropped /
                                    quantization), photos, a volume and a BRDF
==========  ======================  ====================================================

Output in ``--out`` (quick: a temporary folder unless given; full: benchmarks/results/
bench of the source checkout): ``<section>.json`` from each module, ``bench.json`` (all of
them, the machine and each section's wall time and status) and ``bench.md`` (the report),
and the plots (PNG). A full run without ``--out`` also writes the plots to
docs/images/bench/ and the report into docs/benchmarks.md (between its generated-part
markers; the rest of that file is kept; :mod:`wavetex.bench.report` writes both); those
defaults, and the default ``--data`` (../shared/data beside the checkout), need a source
checkout (an installed wheel is refused in one line). ``--only`` reruns some sections
and keeps the others' JSON from ``--out``.
Exit status: 0, 1 when a section failed (the report says which), 2 a user error.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from wavetex.bench import probe, report
from wavetex.encoder.cli import run_command
from wavetex.encoder.errors import InputError

# (name, module of wavetex.bench, title)
SECTIONS = (
    ("rd", "rd", "Rate-distortion"),
    ("speed", "speed", "Time against error"),
    ("render", "render", "Rendering"),
    ("table1", "sampler", "The paper's Table 1"),
    ("stream", "stream", "Streaming"),
    ("levels", "levels", "Where the bytes and the error go"),
)
TIMEOUT = {"quick": 900, "full": 3600}


def checkout() -> Path:
    """The source checkout this package runs from (benchmarks/wavetex/bench/ in it)."""
    root = probe.CHECKOUT
    if not (root / "pyproject.toml").is_file() or not (root / "benchmarks").is_dir():
        raise InputError(
            f"wavetex bench writes into a source checkout by default, and {root} is none: "
            "give --data and --out, or install from a clone (pip install -e .)"
        )
    return root


def run_section(name: str, module: str, out: Path, args: argparse.Namespace,
                work: Path) -> dict[str, Any]:  # fmt: skip
    """Run one section's module: its status, wall time and (on failure) stderr's tail."""
    module = f"wavetex.bench.{module}"
    cmd = [sys.executable, "-m", module, "--out", str(out)]
    if args.quick:
        cmd.append("--quick")
    if module != "wavetex.bench.sampler":
        cmd += ["--data", str(args.data), "--work", str(work)]
    print(f"wavetex bench: {name} ({module}) ...", file=sys.stderr, flush=True)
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
    return {"section": name, "module": module, "seconds": seconds, "ok": ok, "error": tail}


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
        docs = args.out is None and not args.quick
        root = checkout() if docs or args.data is None else probe.CHECKOUT
        args.data = args.data or root.parent / "shared" / "data"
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
        load_start = probe.load_average()
        work = Path(tempfile.mkdtemp(prefix="wavetex-bench-work-"))
        try:
            for name, module, _ in SECTIONS:
                if args.only is None or name in args.only:
                    runs[name] = run_section(name, module, out, args, work)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        res: dict[str, Any] = {
            "meta": {
                "mode": "quick" if args.quick else "full",
                "date": time.strftime("%Y-%m-%d %H:%M"),
                "command": "wavetex bench" + (" --quick" if args.quick else ""),
                "wall_seconds": time.perf_counter()
                - started
                + sum(r["seconds"] for n, r in runs.items() if args.only and n not in args.only),
                "load_start": load_start,
                "load_end": probe.load_average(),
            },
            "runs": [runs[n] for n, _, _ in SECTIONS if n in runs],
            "sections": {n: load(out, n) for n, _, _ in SECTIONS},
        }
        res["meta"].update(report.machine_meta(res["sections"]))
        figures = report.plots(res, plots)
        res["plots"] = [str(f.relative_to(plots)) for f in figures]
        (out / "bench.json").write_text(json.dumps(res, indent=1) + "\n")
        text = report.markdown(res, plots, out)
        (out / "bench.md").write_text(text)
        if docs:
            report.update_docs(root / "docs" / "benchmarks.md", res, plots)
        failed = [r["section"] for r in res["runs"] if not r["ok"]]
        print(f"wavetex bench: wrote {out / 'bench.md'}, {out / 'bench.json'} and "
              f"{len(figures)} plots in {plots}" + (f"; FAILED: {', '.join(failed)}" if failed
                                                     else ""))  # fmt: skip
        return 1 if failed else 0

    return run_command(body)
