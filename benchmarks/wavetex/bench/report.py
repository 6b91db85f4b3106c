"""The report of ``wavetex bench``: Markdown tables and matplotlib plots from the sections'
JSON (:mod:`wavetex.bench.cli` calls :func:`plots`, :func:`markdown` and
:func:`update_docs`).

    .venv/bin/python -m wavetex.bench.report OUT [--plots DIR] [--docs PAGE]

redoes them from OUT/bench.json without measuring again.

Every comparison is computed from the measured rows: "wavetex - X" at equal bits per texel
interpolates wavetex's PSNR (linear in log2 bits per texel, within its measured range
only) at each of X's points and averages the differences.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from wavetex.encoder.vocabulary import FILTERS

BEGIN = "<!-- wavetex bench: generated part, begin -->"
END = "<!-- wavetex bench: generated part, end -->"
KIND_TITLES = {
    "photo": "Aerial photos (uint8 RGB)",
    "hdr": "HDR photos (float RGB(A))",
    "dem": "Elevation (SRTM int16)",
    "volume": "Volumes (MRI, CT)",
    "brdf": "BRDF tables (float RGB, 3D and 4D)",
}
BASELINE_STYLE = {  # method -> (color, linestyle, marker)
    "bilinear": ("0.45", "-", "s"),
    "trilinear": ("0.45", "-", "s"),
    "quadrilinear": ("0.45", "-", "s"),
    "BC1": ("tab:red", "", "v"),
    "BC7": ("tab:red", "", "^"),
    "BC4": ("tab:red", "", "D"),
    "ASTC": ("tab:olive", "-", "h"),  # 2D blocks for photos and the DEM, 3D for volumes
    "JPEG 2000": ("tab:purple", "-", "P"),
    "ZFP fixed-rate": ("tab:brown", "-", "X"),
    "ZFP fixed-accuracy": ("tab:brown", ":", "x"),
    "SVD rank-k": ("tab:green", "-", "*"),
}
QUANT_COLOR = {"u8": "tab:blue", "f16": "tab:cyan", "f32": "navy"}


def _mb(n: float | None) -> str:
    return "-" if n is None else f"{n / 1e6:.3g}"


def _f(v: Any, spec: str = ".2f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return "inf"
    return format(v, spec)


# --- rate-distortion helpers ------------------------------------------------------------------


def default_quant(dtype: str) -> str:
    return "f16" if dtype.startswith("float") else "u8"


def series(rows: list[dict], dataset: str) -> dict[str, list[tuple[float, float]]]:
    """label -> sorted (bits per texel, PSNR) of one dataset's rows (exact points left out)."""
    out: dict[str, list[tuple[float, float]]] = {}
    for r in rows:
        if r["dataset"] != dataset or r["psnr"] is None:
            continue
        if r["method"] == "wavetex":
            label = f"wavetex {r['quant']} {r['strategy']}"
        else:
            label = r["method"]
        out.setdefault(label, []).append((r["bits_per_texel"], r["psnr"]))
    return {k: sorted(v) for k, v in out.items()}


SLACK = 0.03  # log2 bits per texel: a point 2% past the ends still counts as at the end


def interpolate(points: list[tuple[float, float]], bpt: float) -> float | None:
    """PSNR at ``bpt`` on the polyline of ``points`` (in log2 bpt), None outside its range
    (widened by ``SLACK``: BC7's 8 bits against wavetex's 7.99, no further)."""
    xs = [math.log2(b) for b, _ in points]
    x = math.log2(bpt)
    if not points or x < xs[0] - SLACK or x > xs[-1] + SLACK:
        return None
    x = min(max(x, xs[0]), xs[-1])
    for (x0, (_, y0)), (x1, (_, y1)) in zip(
        zip(xs, points, strict=True), zip(xs[1:], points[1:], strict=True), strict=False
    ):
        if x0 - 1e-9 <= x <= x1 + 1e-9:
            return y0 if x1 == x0 else y0 + (y1 - y0) * (x - x0) / (x1 - x0)
    return points[0][1]


def gap(wavetex: list[tuple[float, float]], other: list[tuple[float, float]]) -> float | None:
    """Mean of wavetex's interpolated PSNR minus ``other``'s, at ``other``'s points."""
    diffs = [w - p for b, p in other if (w := interpolate(wavetex, b)) is not None]
    return statistics.mean(diffs) if diffs else None


def bounded_gap(
    wavetex: list[tuple[float, float]], other: list[tuple[float, float]]
) -> tuple[float | None, str]:
    """:func:`gap`, or where no point overlaps but one side dominates (more PSNR for fewer
    bits: e.g. wavetex at 3.2 bits beating BC4 at 4), the difference to the dominating
    end point, marked ">=" (wavetex at least that much better) or "<=" (at most)."""
    if not wavetex or not other:
        return None, ""
    if (g := gap(wavetex, other)) is not None:
        return g, ""
    (b_lo, p_lo), (b_hi, p_hi) = wavetex[0], wavetex[-1]
    above = [p_hi - p for b, p in other if b > b_hi and p_hi >= p]
    below = [p_lo - p for b, p in other if b < b_lo and p >= p_lo]
    if above and not below:
        return min(above), ">="
    if below and not above:
        return max(below), "<="
    return None, ""


DOWNSAMPLING = ("bilinear", "trilinear", "quadrilinear")


def rd_gaps(rd: dict) -> tuple[list[str], list[dict[str, Any]]]:
    """Baselines present (downsampling in any dimension as one), and per dataset:
    {dataset, kind, baseline: gap dB}."""
    present = {r["method"] for r in rd["rows"]}
    methods = ["downsampling"] if present & set(DOWNSAMPLING) else []
    methods += [m for m in BASELINE_STYLE if m in present and m not in DOWNSAMPLING]
    out = []
    for d in rd["datasets"]:
        s = series(rd["rows"], d["dataset"])
        for name in DOWNSAMPLING:
            if name in s:
                s["downsampling"] = s[name]
        wt = s.get(f"wavetex {default_quant(d['dtype'])} ratio", [])
        entry: dict[str, Any] = {"dataset": d["dataset"], "kind": d["kind"]}
        for m in methods:
            entry[m] = bounded_gap(wt, s.get(m, []))
        out.append(entry)
    return methods, out


# --- plots ------------------------------------------------------------------------------------


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 9, "axes.grid": True, "grid.alpha": 0.3})
    return plt


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def plot_rd(rd: dict, folder: Path) -> list[Path]:
    plt = _pyplot()
    paths = []
    kinds = [k for k in KIND_TITLES if any(d["kind"] == k for d in rd["datasets"])]
    for kind in kinds:
        ds = [d for d in rd["datasets"] if d["kind"] == kind]
        cols = min(3, len(ds))
        nrows = math.ceil(len(ds) / cols)
        fig, axes = plt.subplots(nrows, cols, figsize=(4.6 * cols, 3.4 * nrows), squeeze=False)
        handles: dict[str, Any] = {}
        for ax, d in zip(axes.flat, ds, strict=False):
            default = default_quant(d["dtype"])
            for label, pts in series(rd["rows"], d["dataset"]).items():
                x, y = zip(*pts, strict=True)
                if label.startswith("wavetex"):
                    _, quant, strategy = label.split()
                    main = quant == default and strategy == "ratio"
                    ratio = strategy == "ratio"
                    style = dict(color=QUANT_COLOR[quant], marker="o" if ratio else ".",
                                 linestyle="-" if ratio else "--", zorder=3 if main else 2,
                                 linewidth=2.2 if main else 1.1)  # fmt: skip
                else:
                    color, ls, marker = BASELINE_STYLE[label]
                    style = dict(color=color, linestyle=ls or "none", marker=marker,
                                 markersize=7 if not ls else 4, linewidth=1.2)  # fmt: skip
                (h,) = ax.plot(x, y, label=label, **style)
                handles.setdefault(label, h)
            ax.set_xscale("log", base=2)
            ax.set_xlim(0.08, 20)
            short = d["dataset"].split("/")[-1]
            ax.set_title(f"{short} {'x'.join(map(str, d['shape']))}", fontsize=9)
            ax.set_xlabel("bits per texel")
            ax.set_ylabel("PSNR (dB)")
        for ax in list(axes.flat)[len(ds) :]:
            ax.set_visible(False)
        order = sorted(handles, key=lambda k: (not k.startswith("wavetex"), k))
        fig.legend([handles[k] for k in order], order, loc="upper center", fontsize=8,
                   ncol=min(6, len(order)), bbox_to_anchor=(0.5, 1.0 + 0.06 / nrows))  # fmt: skip
        fig.suptitle(KIND_TITLES[kind] + ": PSNR against GPU bits per texel", y=1.0 + 0.13 / nrows)
        fig.tight_layout()
        paths.append(_save(fig, folder / f"rd_{kind}.png"))
    return paths


def plot_speed(speed: dict, folder: Path) -> list[Path]:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    cases = list(dict.fromkeys(r["dataset"] for r in speed["rows"]))
    markers = "osD^vP*X"
    colors = {"numpy": "tab:blue", "onnx": "tab:orange", "gl": "tab:green"}
    for i, case in enumerate(cases):
        rows = sorted((r for r in speed["rows"] if r["dataset"] == case and r["psnr"]),
                      key=lambda r: r["psnr"])  # fmt: skip
        if not rows:
            continue
        psnr = [r["psnr"] for r in rows]
        short = case.split("/")[-1]
        axes[0].plot(psnr, [r["encode_seconds"] for r in rows], marker=markers[i % 8], label=short)
        for j, filter in enumerate(FILTERS):
            for dec, color in colors.items():
                axes[1 + j].plot(psnr, [r[f"{dec}_{filter}_per_s"] / 1e6 for r in rows],
                                 color=color, marker=markers[i % 8], linewidth=1,
                                 label=f"{dec}: {short}" if True else None)  # fmt: skip
    axes[0].set(yscale="log", xlabel="PSNR (dB)", ylabel="encode seconds",
                title="encode time per threshold")  # fmt: skip
    axes[0].legend(fontsize=7)
    for j, filter in enumerate(FILTERS):
        ax = axes[1 + j]
        ax.set(yscale="log", xlabel="PSNR (dB)", ylabel="million samples / s",
               title=f"decode, {filter} (color: decoder, marker: dataset)")  # fmt: skip
    from matplotlib.lines import Line2D

    legend = [Line2D([], [], color=c, label=d) for d, c in colors.items()]
    legend += [Line2D([], [], color="0.3", marker=markers[i % 8], linestyle="none",
                      label=c.split("/")[-1]) for i, c in enumerate(cases)]  # fmt: skip
    axes[2].legend(handles=legend, fontsize=7, loc="best")
    fig.tight_layout()
    return [_save(fig, folder / "speed.png")]


def _render_groups(render: dict) -> list[tuple[str, list[dict]]]:
    groups: dict[str, list[dict]] = {}
    for r in render["rows"]:
        title = r["scene"] + ("" if r["scene"] != "quad" else f" {r['view']}")
        if r.get("scale"):
            size = "x".join(map(str, r["shape"])) if "shape" in r else ""
            title += f" ({'photo' if 'mirror' in r['dataset'] else 'noise'} {size})"
        groups.setdefault(title, []).append(r)
    return list(groups.items())


def plot_render(render: dict, folder: Path) -> list[Path]:
    plt = _pyplot()
    groups = _render_groups(render)
    cols = 4
    nrows = math.ceil(len(groups) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.2 * nrows), squeeze=False)
    variants = [("nearest", True), ("nearest", False), ("linear", True), ("linear", False)]
    colors = ["tab:blue", "lightsteelblue", "tab:orange", "navajowhite"]
    for ax, (title, rows) in zip(axes.flat, groups, strict=False):
        evals = list(dict.fromkeys(r["evaluation"] for r in rows))
        for k, (filter, exit_) in enumerate(variants):
            values = [
                next((r["ms_per_frame"] for r in rows if r["evaluation"] == e
                      and r["filter"] == filter and r["early_exit"] == exit_), 0.0)
                for e in evals
            ]  # fmt: skip
            xs = [i + (k - 1.5) * 0.2 for i in range(len(evals))]
            ax.bar(xs, values, 0.2, color=colors[k],
                   label=f"{filter}, early exit {'on' if exit_ else 'off'}")  # fmt: skip
        ax.set_xticks(range(len(evals)), [e.replace("encoder's choice", "auto") for e in evals],
                      fontsize=8)  # fmt: skip
        ax.set_title(title, fontsize=9)
        ax.set_ylabel("ms per frame")
    for ax in list(axes.flat)[len(groups) :]:
        ax.set_visible(False)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=4, bbox_to_anchor=(0.5, 1.05))
    size = "x".join(map(str, render["meta"]["size"]))
    fig.suptitle(f"ms per frame at {size} ({render['meta']['gl_renderer'].split(' (')[0]})",
                 y=1.1)  # fmt: skip
    fig.tight_layout()
    return [_save(fig, folder / "render.png")]


def plot_table1(table1: dict, folder: Path) -> list[Path]:
    plt = _pyplot()
    cells = table1["cells"]
    sizes = sorted({c["size"] for c in cells})
    rows = list(dict.fromkeys(c["row"] for c in cells))
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    for ax, filter in zip(axes, FILTERS, strict=True):
        bars = [(f"ours {n}^2", n, False) for n in sizes] + [
            (f"paper {n}^2", n, True) for n in sizes
        ]
        for k, (label, n, paper) in enumerate(bars):
            values = []
            for row in rows:
                c = next((c for c in cells if c["size"] == n and c["row"] == row
                          and c["filter"] == filter), None)  # fmt: skip
                v = (
                    (c["paper_mtexels_per_s"] if paper else c["wt_sample_per_s"] / 1e6)
                    if c
                    else None
                )
                values.append(v or 0.0)
            xs = [i + (k - (len(bars) - 1) / 2) * 0.18 for i in range(len(rows))]
            ax.bar(xs, values, 0.18, label=label, hatch="//" if paper else None,
                   color=f"C{k % len(sizes)}", alpha=0.55 if paper else 1.0)  # fmt: skip
        ax.set_xticks(range(len(rows)), rows)
        ax.set(ylabel="million samples / s", title=f"wt_sample, {filter}")
    axes[1].legend(fontsize=8)
    fig.suptitle("The paper's Table 1 (GeForce 6800) beside this renderer", y=1.02)
    fig.tight_layout()
    return [_save(fig, folder / "table1.png")]


def plot_stream(stream: dict, folder: Path) -> list[Path]:
    plt = _pyplot()
    rows = stream["rows"]
    fig, ax = plt.subplots(figsize=(10, 0.55 * len(rows) + 1.2))
    kinds = [("full_bytes", "dataset (every blob)", "0.6"),
             ("gpu_bytes", "GPU resident", "tab:blue"),
             ("fetched_bytes", "fetched", "tab:orange"), ("wire_bytes", "on the wire", "gold"),
             ("touched_bytes", "touched by the samples", "tab:green")]  # fmt: skip
    labels = [f"{r['dataset'].split('/')[-1]}: {r['view']} (level {r['level']}/{r['levels']})"
              for r in rows]  # fmt: skip
    for k, (key, label, color) in enumerate(kinds):
        ys = [i + (k - 2) * 0.16 for i in range(len(rows))]
        ax.barh(ys, [max(r[key], 1) for r in rows], 0.16, color=color, label=label)
    ax.set_yticks(range(len(rows)), labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("bytes")
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("What a view fetches and keeps, against the dataset and what its samples read")
    fig.tight_layout()
    return [_save(fig, folder / "stream.png")]


def plots(res: dict, folder: Path) -> list[Path]:
    """Every plot the sections' results allow, as PNG files in ``folder``."""
    s = res["sections"]
    out: list[Path] = []
    for name, fn in (("rd", plot_rd), ("speed", plot_speed), ("render", plot_render),
                     ("table1", plot_table1), ("stream", plot_stream)):  # fmt: skip
        if s.get(name):
            out += fn(s[name], folder)
    return out


# --- markdown ---------------------------------------------------------------------------------


def machine_meta(sections: dict[str, Any]) -> dict[str, Any]:
    """Machine, versions, GL renderer, commit and data, from the first section that has each."""
    out: dict[str, Any] = {}
    for s in sections.values():
        if not s:
            continue
        m = s.get("meta", {})
        for key in ("machine", "versions", "commit", "data", "gl_renderer"):
            if key in m and key not in out:
                out[key] = m[key]
        if "renderer" in m and "gl_renderer" not in out:
            out["gl_renderer"] = f"{m['renderer']} ({m.get('gl_version', '')})"
    return out


def _table(head: Iterable[str], rows: Iterable[Iterable[Any]]) -> list[str]:
    head = list(head)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines + [""]


def _img(path: Path, md_dir: Path, alt: str) -> str:
    return f"![{alt}]({os.path.relpath(path, md_dir)})"


def rd_markdown(rd: dict, plots_dir: Path, md_dir: Path) -> list[str]:
    lines = ["## Rate-distortion: PSNR against GPU bits per texel", ""]
    lines += [f"- {n}" for n in rd.get("notes", [])] + [""]
    kinds = [k for k in KIND_TITLES if any(d["kind"] == k for d in rd["datasets"])]
    for kind in kinds:
        lines += [_img(plots_dir / f"rd_{kind}.png", md_dir, f"rate-distortion {kind}"), ""]
    methods, gaps = rd_gaps(rd)
    lines += [
        "**wavetex minus each alternative, dB at equal bits per texel** (wavetex in the "
        "default quantization, target-ratio sweep, interpolated at the alternative's points; "
        "positive: wavetex is better; - : not run):",
        "",
    ]
    lines += _table(["dataset", *methods], ([g["dataset"], *(g[m][1] + _f(g[m][0], "+.1f")
                                                            for m in methods)]
                                           for g in gaps))  # fmt: skip
    lines += ["(>= x: no bits per texel in common, and wavetex gives more PSNR for fewer bits "
              "than all of the alternative's points, by at least x; <= x: the reverse.)",
              ""]  # fmt: skip
    lines += ["**Every point of the first dataset of each kind** (PSNR dB at bits per texel):", ""]
    for kind in kinds:
        d = next(d for d in rd["datasets"] if d["kind"] == kind)
        rows = [r for r in rd["rows"] if r["dataset"] == d["dataset"]]
        lines += [f"*{d['dataset']}* {'x'.join(map(str, d['shape']))}x{d['channels']} "
                  f"{d['dtype']}{', ' + d['note'] if d['note'] else ''}:", ""]  # fmt: skip
        lines += _table(
            ["method", "setting", "bits/texel", "PSNR dB", "max abs err", "encode s",
             "random access"],
            ([r["method"], r["setting"], f"{r['bits_per_texel']:.3f}",
              "exact" if r["psnr"] is None else f"{r['psnr']:.2f}", f"{r['max_abs_error']:.4g}",
              f"{r['encode_seconds']:.2f}", "yes" if r["random_access"] else "no"]
             for r in sorted(rows, key=lambda r: (r["method"] != "wavetex", r["method"],
                                                  r.get("quant", ""), r.get("strategy", ""),
                                                  r["bits_per_texel"]))),
        )  # fmt: skip
    lines += ["Datasets:", ""]
    lines += _table(
        ["dataset", "shape x C", "dtype", "PSNR peak", "grid", "note", "seconds"],
        ([d["dataset"], "x".join(map(str, d["shape"])) + f" x{d['channels']}", d["dtype"],
          f"{d['peak']:.4g}", "full" if d["full_grid"] else "default quant", d["note"],
          f"{d['seconds']:.0f}"] for d in rd["datasets"]),
    )  # fmt: skip
    return lines


def _case(r: dict) -> str:
    name, shape = r["dataset"].split("/")[-1], "x".join(map(str, r["shape"]))
    return name if shape in name else f"{name} {shape}"


def speed_markdown(speed: dict, plots_dir: Path, md_dir: Path) -> list[str]:
    lines = ["## Time against error: encode and decode, per threshold", ""]
    lines += [f"- {n}" for n in speed.get("notes", [])]
    if speed["rows"]:
        points = speed["rows"][0]["points"]
        lines += [f"- Points per decode run: {points['nearest']} nearest, {points['linear']} "
                  f"linear; GL renderer: {speed['meta']['gl_renderer']}.", ""]  # fmt: skip
    lines += [_img(plots_dir / "speed.png", md_dir, "time against error"), ""]
    lines += _table(
        ["dataset", "threshold", "bits/texel", "PSNR dB", "encode s", "numpy near M/s",
         "onnx near M/s", "GL near M/s", "numpy lin M/s", "onnx lin M/s", "GL lin M/s",
         "GL = numpy (max diff)"],
        ([_case(r), f"{r['threshold']:g}",
          f"{r['bits_per_texel']:.3f}", _f(r["psnr"]), f"{r['encode_seconds']:.2f}",
          *(f"{r[f'{d}_{f}_per_s'] / 1e6:.2f}" for f in FILTERS
            for d in ("numpy", "onnx", "gl")), f"{r['gl_max_diff']:.2g}"]
         for r in speed["rows"]),
    )  # fmt: skip
    return lines


def render_markdown(render: dict, plots_dir: Path, md_dir: Path) -> list[str]:
    meta = render["meta"]
    lines = [f"## Rendering: ms per frame at {'x'.join(map(str, meta['size']))}", ""]
    lines += [f"- {n}" for n in render.get("notes", [])]
    lines += [f"- Renderer: {meta['gl_renderer']}.", ""]
    lines += [_img(plots_dir / "render.png", md_dir, "rendering"), ""]
    table = []
    for title, rows in _render_groups(render):
        for e in dict.fromkeys(r["evaluation"] for r in rows):
            sel = [r for r in rows if r["evaluation"] == e]

            def ms(filter: str, exit_: bool, sel: list = sel) -> str:
                r = next(
                    (r for r in sel if r["filter"] == filter and r["early_exit"] == exit_), None
                )
                return "-" if r is None else f"{r['ms_per_frame']:.1f}"

            r0 = sel[0]
            table.append([title, r0["dataset"].split("/")[-1], e, r0["base_levels"],
                          f"{r0['level']}/{r0['levels']}", ms("nearest", True),
                          ms("nearest", False), ms("linear", True), ms("linear", False),
                          _mb(r0["texture_bytes"])])  # fmt: skip
    lines += _table(
        [
            "scene",
            "dataset",
            "evaluation",
            "b",
            "level",
            "nearest ms",
            "nearest, no exit ms",
            "linear ms",
            "linear, no exit ms",
            "texture MB",
        ],
        table,
    )
    return lines


def table1_markdown(t1: dict, plots_dir: Path, md_dir: Path) -> list[str]:
    meta = t1["meta"]
    cells = t1["cells"]
    sizes = sorted({c["size"] for c in cells})
    rows = list(dict.fromkeys(c["row"] for c in cells))
    by = {(c["size"], c["row"], c["filter"]): c for c in cells}
    lines = ["## The paper's Table 1 on this renderer (wavetex.bench.sampler)", ""]
    lines += [f"- Renderer: {meta['renderer']} ({meta['gl_version']}); median of "
              f"{meta['frames']} frames; cells: wt_sample million samples/s, the paper's "
              "GeForce 6800 in brackets, and plain fetches per sample on this renderer.",
              ""]  # fmt: skip
    lines += [_img(plots_dir / "table1.png", md_dir, "table 1"), ""]
    head = ["levels"] + [f"{n}^2 {f}" for n in sizes for f in FILTERS]
    body = []
    for row in rows:
        cells_ = []
        for n in sizes:
            for f in FILTERS:
                c = by.get((n, row, f))
                if c is None:
                    cells_.append("-")
                    continue
                paper = c["paper_mtexels_per_s"]
                ours = c["wt_sample_per_s"] / 1e6
                cells_.append(f"{ours:.2f} ({'-' if paper is None else paper})"
                              f", {c['fetches_per_sample']:.1f} fetches")  # fmt: skip
        body.append([row, *cells_])
    return lines + _table(head, body)


def stream_markdown(stream: dict, plots_dir: Path, md_dir: Path) -> list[str]:
    lines = [f"## Streaming: bytes per view ({'x'.join(map(str, stream['meta']['size']))}, "
             "linear, from a loopback wavetex serve)", ""]  # fmt: skip
    lines += [f"- {n}" for n in stream.get("notes", [])] + [""]
    lines += [_img(plots_dir / "stream.png", md_dir, "streaming"), ""]
    lines += _table(
        ["dataset", "view", "level", "dataset MB", "fetched MB", "wire MB", "requests",
         "GPU MB", "touched MB", "fetched / dataset", "fetched / touched", "frame = local"],
        ([r["dataset"].split("/")[-1], r["view"], f"{r['level']}/{r['levels']}",
          _mb(r["full_bytes"]), _mb(r["fetched_bytes"]), _mb(r["wire_bytes"]), r["requests"],
          _mb(r["gpu_bytes"]), _mb(r["touched_bytes"]),
          f"{r['fetched_bytes'] / r['full_bytes']:.1%}",
          f"{r['fetched_bytes'] / max(r['touched_bytes'], 1):.1f}x",
          "yes" if r["matches_local"] else "NO"] for r in stream["rows"]),
    )  # fmt: skip
    return lines


def levels_markdown(section: dict, plots_dir: Path, md_dir: Path) -> list[str]:
    from wavetex.bench.levels import report_markdown

    return report_markdown(section, plots_dir, md_dir)


SECTION_MARKDOWN = {
    "rd": rd_markdown,
    "speed": speed_markdown,
    "render": render_markdown,
    "table1": table1_markdown,
    "stream": stream_markdown,
    "levels": levels_markdown,
}


def markdown(res: dict, plots_dir: Path, md_dir: Path, level: int = 1) -> str:
    """The report; image links relative to ``md_dir``; ``level``: of the top heading."""
    meta = res["meta"]
    h = "#" * level
    versions = ", ".join(f"{k} {v}" for k, v in meta.get("versions", {}).items())
    lines = [
        f"{h} wavetex benchmarks ({meta['mode']} run)",
        "",
        f"- Machine: {meta.get('machine', '?')}; GL: {meta.get('gl_renderer', '?')}.",
        f"- Versions: {versions}.",
        f"- Date: {meta['date']}; commit {meta.get('commit', '?')}; data: {meta.get('data', '?')}.",
        f"- Load average at start / end: {meta['load_start']} / {meta['load_end']}; "
        f"wall time {meta['wall_seconds'] / 60:.1f} min. Regenerate: `{meta['command']}`.",
        "",
    ]
    lines += _table(
        ["section", "module", "wall s", "status"],
        ([r["section"], r.get("module", r.get("script")), f"{r['seconds']:.0f}",
          "ok" if r["ok"] else f"FAILED: {r['error'][-300:]}"] for r in res["runs"]),
    )  # fmt: skip
    for name, fn in SECTION_MARKDOWN.items():
        section = res["sections"].get(name)
        if section:
            body = fn(section, plots_dir, md_dir)
            body[0] = "#" * (level + 1) + body[0].lstrip("#")
            lines += body
        else:
            lines += [f"{'#' * (level + 1)} {name}: no results (the section failed)", ""]
    return "\n".join(lines).rstrip() + "\n"


def update_docs(path: Path, res: dict, plots_dir: Path) -> None:
    """Put the report between the markers of ``path`` (created with them when missing)."""
    text = path.read_text() if path.exists() else f"# Benchmarks\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        text = text.rstrip() + f"\n\n{BEGIN}\n{END}\n"
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    body = markdown(res, plots_dir, path.parent, level=2)
    path.write_text(f"{head}{BEGIN}\n\n{body}\n{END}{tail}")


def main() -> int:
    p = argparse.ArgumentParser(description="Redo the report and plots from OUT/bench.json")
    p.add_argument("out", type=Path)
    p.add_argument("--plots", type=Path, help="plot folder (default OUT/plots)")
    p.add_argument("--docs", type=Path, help="also update this page's generated part")
    a = p.parse_args()
    res = json.loads((a.out / "bench.json").read_text())
    folder = a.plots or a.out / "plots"
    plots(res, folder)
    (a.out / "bench.md").write_text(markdown(res, folder, a.out))
    if a.docs:
        update_docs(a.docs, res, folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())
