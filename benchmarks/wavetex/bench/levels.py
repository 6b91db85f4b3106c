"""Where the bytes and the error go: per node level and channel class of one container.

    .venv/bin/python -m wavetex.bench.levels --out DIR [--quick] [--data DIR] [--work DIR]

Cases, each encoded twice, with the defaults (the default PSNR target of the data's class)
and at a fixed rate: the four aerial photos (centre 2048^2 crops; fixed rate
``EncodeOptions(target_ratio=24/3.56, quant="u8")``, 3.56 bits per texel, ASTC 6x6's
rate), the brainmask MRI volume and the first neural MERL BRDF (fixed rate: 2 bits per
texel, the default quantization). ``--quick``: a 256^2 crop of the first photo, a 32^3
crop of the volume, the analytic Ward table at 8^4. Writes OUT/levels.json and
OUT/levels.md (one table per case, the per-class table and the findings).

Per node level ``L`` (its details refine level ``L`` to ``L + 1``; ``b .. h-1``) and the
base pyramid (levels ``0 .. b``, one row):

- nodes stored (node rows of the level, padding children included), groups stored and the
  fraction of the level's possible groups (one per texel of level ``L - 1``);
- bytes per blob from the manifest's ``level_ranges`` (byte ``[start, end)`` per level):
  each coefficient texture (and format 5's 4-bit fine textures) by its channel class
  (``Y``, chroma ``C1C2``, ``alpha`` with the opponent transform, else ``all``; ``mask``
  with nodata), the child words, the base.
  The rest of each blob (the zero group, the padding to whole texture rows, and a child
  word shared by two levels, counted once, at the coarser) is the ``overhead`` row; the
  per-level bytes plus the overhead equal each blob's size and, over the blobs,
  ``stats["gpu_bytes"]`` (checked, as is that the overhead is at most the zero group and
  one texture row);
- the squared error the level leaves, split into the part from dropped coefficients
  (groups not stored, and chroma past its cut) and the part from the quantization of
  stored ones, in the data's error units (the squared error the PSNR is computed from:
  8-bit RGB for photos, data units for volumes, the asinh domain for BRDFs), and the PSNR
  the decode would have if that level's error were zero.

The error split is exact by orthogonality. The error ``e = source - decode`` is taken in
the coded domain (after the value and the colour transform, where the tree is), from the
walk of the numpy reference decoder (checked equal to :func:`wavetex.encoder.decoder.
decode`). Its Haar pyramid in the averaging convention, in float64 with each level padded
to even with zeros (so the transform is the orthogonal Haar of ``e`` zero-padded to
``2**h`` per axis), gives ``sum w_c e**2 = sum_L sum_nodes w_c |D_L|**2 V_L + sum_base
w_c A_b**2 V_b`` (``V_L = 2**(n (h - L))`` samples per node, ``w_c`` the colour weights
3, 2, 1.5 of Y, C1, C2: :data:`wavetex.encoder.color.OPPONENT_WEIGHTS`, so the sum is the
RGB error). The module asserts that the levels and the base sum to the measured total
to 1e-6 relative. A node's error is the quantization's where the node is stored (the
decoder's walk reaches it) and its channel's texture covers the level, else what was
dropped. For shapes that are not powers of two the zero-padded pyramid differs from the
codec's edge-replicated one at the nodes straddling the data's edge: the totals per level
stay exact, and the dropped/quantization split of those edge nodes is approximate (it
follows the walk's stored flag).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.bench import datasets as ds
from wavetex.bench import harness
from wavetex.encoder.color import OPPONENT_WEIGHTS, to_opponent
from wavetex.encoder.container import QUANT_DTYPE, BlobSource, Manifest
from wavetex.encoder.decoder import TreeReader, decode, to_output, walk_to_level
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.errors import InputError, TargetError
from wavetex.encoder.haar import child_offsets, inverse_level, sign_matrix
from wavetex.encoder.transform import forward
from wavetex.encoder.tree import WORD_BYTES

PHOTO_BPT = 3.56  # ASTC 6x6
PHOTO_RATIO = 24 / PHOTO_BPT
FIXED_BPT = 2.0  # volume and BRDF
SUM_RTOL = 1e-6  # levels + base against the measured total: float64 sums of float32 data


# --- channel classes and bytes ----------------------------------------------------------------


def channel_classes(m: Manifest) -> list[str]:
    """The class of each stored channel: ``Y``, ``C1C2``, ``alpha`` (opponent), ``all``
    (no colour transform), ``mask`` (the validity channel of nodata)."""
    if m.color_transform == "opponent":
        out = ["Y", "C1C2", "C1C2", "alpha"][: m.channels]
    else:
        out = ["all"] * m.channels
    if m.mask_channel is not None:
        out[m.mask_channel] = "mask"
    return out


def texture_classes(m: Manifest) -> dict[str, str]:
    """Blob name -> the channel class of the coefficient texture (one class per texture)."""
    d = (1 << m.dims) - 1
    classes = channel_classes(m)
    out = {}
    for t in (*m.coeff_textures, *m.fine_textures):
        names = {classes[k // d] for k in range(t.first, t.first + t.components)}
        if len(names) != 1:
            raise AssertionError(f"{t.blob} mixes channel classes {sorted(names)}")
        out[t.blob] = names.pop()
    return out


def level_bytes(m: Manifest) -> dict[str, Any]:
    """Bytes per level of every blob, from ``level_ranges`` (module docstring).

    Returns ``levels`` (node level -> blob -> bytes), ``base`` (blob "base" -> bytes of
    levels 0..b), ``overhead`` (blob -> bytes in no level), ``nbytes`` (blob -> size). A
    range shared with the level before (a child word holding the last nodes of one level
    and the first of the next) counts at the coarser level only."""
    b = m.base_levels
    levels: dict[int, dict[str, int]] = {b + i: {} for i in range(len(m.level_nodes))}
    overhead: dict[str, int] = {}
    nbytes: dict[str, int] = {}
    base = 0
    fine = {t.blob for t in m.fine_textures}  # version 5: from node level b + coarse_levels
    for name, spec in m.blobs.items():
        first = b + (m.coarse_levels if name in fine else 0)
        counted, end_before = 0, 0
        for i, (start, end) in enumerate(spec.level_ranges):
            if not 0 <= start <= end <= spec.nbytes or end < end_before:
                raise AssertionError(f"{name}: level range {i} {start, end} out of order")
            part = end - max(start, end_before)
            end_before = end
            counted += part
            if name == "base":
                base += part
            else:
                levels[first + i][name] = part
        nbytes[name] = spec.nbytes
        overhead[name] = spec.nbytes - counted
    return {"levels": levels, "base": base, "overhead": overhead, "nbytes": nbytes}


def check_bytes(m: Manifest, by_level: dict[str, Any]) -> None:
    """Each blob's levels and overhead sum to its size and the blobs to ``gpu_bytes``; the
    overhead of a node texture is at most the zero group and one texture row (of a child
    texture: one row, and a shared word per level); coefficient bytes per level are the
    level's node rows times the texel size."""
    total = sum(by_level["nbytes"].values())
    if total != m.stats["gpu_bytes"]:
        raise AssertionError(f"blobs hold {total} bytes, stats gpu_bytes {m.stats['gpu_bytes']}")
    itemsize = np.dtype(QUANT_DTYPE[m.quant]).itemsize
    for t in m.coeff_textures:
        texel = t.components * itemsize
        for i, (start, end) in enumerate(m.level_nodes[: t.levels]):
            got = by_level["levels"][m.base_levels + i][t.blob]
            if got != (end - start) * texel:
                raise AssertionError(f"{t.blob} level {i}: {got} bytes, {end - start} nodes")
        spare = by_level["overhead"][t.blob]
        if spare > (m.zero_nodes + m.texture_width) * texel:
            raise AssertionError(f"{t.blob}: {spare} bytes in no level")
    for t in m.fine_textures:  # two nodes a texel, no zero group: at most one row spare
        spare = by_level["overhead"][t.blob]
        if spare > m.blobs[t.blob].width * t.components:
            raise AssertionError(f"{t.blob}: {spare} bytes in no level")
    if "children" in m.blobs:
        spec = m.blobs["children"]
        if by_level["overhead"]["children"] > (spec.width + len(m.level_nodes)) * WORD_BYTES:
            raise AssertionError(f"children: {by_level['overhead']['children']} in no level")


# --- the coded-domain decode and the error's pyramid -------------------------------------------


def coded_source(source: NDArray, m: Manifest) -> NDArray[np.float32]:
    """``source`` ``(*shape, C)`` in the domain the tree codes (float32): the value transform,
    then the colour transform, as the encoder does (docs/format.md, "Version 3")."""
    if m.nodata is not None:
        raise InputError("wavetex.bench.levels takes datasets without nodata")
    coded = np.array(forward(source, m.transform), np.float32)  # a copy: to_opponent is in place
    return to_opponent(coded) if m.color_transform == "opponent" else coded


def walk_coded(container: BlobSource) -> tuple[NDArray[np.float32], dict[int, NDArray[np.bool_]]]:
    """The finest level in the coded domain ``(*shape, C)`` float32 (the decoder's
    :func:`wavetex.encoder.decoder.walk_to_level`, then the finest details), and per node
    level ``L`` the nodes the walk reaches (stored nodes), ``(*S[L])`` bool."""
    r = TreeReader(container)
    m = r.m
    b, h = m.base_levels, m.levels
    if b == h:  # no node level: the base is the data
        return r.base[b], {}
    visited: dict[int, NDArray[np.int64]] = {}
    averages, _ = walk_to_level(r, h - 1, visited)
    stored: dict[int, NDArray[np.bool_]] = {}
    for lv, positions in visited.items():
        flags = np.zeros(math.prod(m.level_shape(lv)), bool)
        flags[positions[positions >= 0]] = True
        stored[lv] = flags.reshape(m.level_shape(lv))
    start, end = m.level_nodes[h - 1 - b]  # the finest node level's details, to level h
    positions = visited[h - 1]
    valid = positions >= 0
    shape = m.level_shape(h - 1)
    details = np.zeros((math.prod(shape), m.coefficients), np.float32)
    details[positions[valid]] = r.coeffs[start:end][valid]
    averages = inverse_level(averages, details.reshape(*shape, -1), m.level_shape(h))
    return averages, stored


def error_energies(
    e: NDArray[np.float64], levels: int, stop: int
) -> tuple[dict[int, NDArray[np.float64]], NDArray[np.float64]]:
    """The Haar pyramid of ``e`` ``(*shape, C)`` (float64, levels padded to even with
    zeros): per node level ``L`` in ``stop .. levels-1`` each node's detail energy per
    channel ``sum_j D_L[j]**2 * V_L``, ``(*S[L], C)``, and the base's ``A_stop**2 *
    V_stop``, ``(*S[stop], C)``. Their sum over everything is ``sum e**2`` (Parseval)."""
    dims = e.ndim - 1
    z = 1 << dims
    signs = sign_matrix(dims).astype(np.float64)
    slices = [tuple(slice(int(o), None, 2) for o in offs) for offs in child_offsets(dims)]
    out: dict[int, NDArray[np.float64]] = {}
    a = e
    for lv in range(levels - 1, stop - 1, -1):
        widths = [(0, s & 1) for s in a.shape[:dims]] + [(0, 0)]
        if any(w for _, w in widths):
            a = np.pad(a, widths)
        kids = [a[s] for s in slices]
        energy = np.zeros(kids[0].shape, np.float64)
        for j in range(z - 1):
            d = sum(float(signs[q, j]) * kids[q] for q in range(z)) / z
            energy += d * d
        out[lv] = energy * float(1 << (dims * (levels - lv)))
        a = sum(kids[1:], kids[0]) / z
    return out, a * a * float(1 << (dims * (levels - stop)))


# --- one container ------------------------------------------------------------------------------


def _psnr(peak: float, sse: float, n: int) -> float | None:
    return None if sse <= 0 else 10 * math.log10(peak * peak * n / sse)


def analyse(container: BlobSource, source: NDArray) -> dict[str, Any]:
    """The per-level and per-class bytes and errors of ``container``, the encode of
    ``source`` ``(*shape, C)`` (module docstring)."""
    m = container.manifest
    coded = coded_source(source, m)
    walked, stored = walk_coded(container)
    reference = decode(container)
    if not np.array_equal(reference, to_output(m, walked.copy())):
        raise AssertionError("the coded walk differs from wavetex.encoder.decoder.decode")
    e = np.subtract(coded, walked, dtype=np.float64)
    classes = channel_classes(m)
    weights = np.array(
        OPPONENT_WEIGHTS[: m.channels] if m.color_transform == "opponent" else (1.0,) * m.channels
    )
    if m.mask_channel is not None:
        weights[m.mask_channel] = 0.0
    total = float(((e * e).reshape(-1, m.channels).sum(axis=0) * weights).sum())
    b, h = m.base_levels, m.levels
    energies, base_energy = error_energies(e, h, b)
    del e
    d = (1 << m.dims) - 1
    covered = np.zeros((h, m.channels), bool)  # [level, channel]: a texture holds it
    for t in m.coeff_textures:
        for k in range(t.first, t.first + t.components):
            covered[b : b + t.levels, k // d] = True
    for t in m.fine_textures:  # version 5: the finest levels at 4 bits
        lo = b + m.coarse_levels
        for k in range(t.first, t.first + t.components):
            covered[lo : lo + t.levels, k // d] = True
    by_level = level_bytes(m)
    check_bytes(m, by_level)
    blob_class = texture_classes(m)
    n = math.prod(m.shape) * m.data_channels
    peak = float(m.stats["peak"])
    rows = []
    sums = 0.0
    for lv in range(b, h):
        energy = energies[lv] * weights
        keep = stored[lv]
        quant = energy[keep].sum(axis=0) * covered[lv]  # per channel
        dropped = energy.sum(axis=(*range(m.dims),)) - quant
        cut = energy[keep].sum(axis=0) * ~covered[lv]
        i = lv - b
        start, end = m.level_nodes[i]
        possible = math.prod(m.level_shape(lv - 1)) if lv > b else math.prod(m.level_shape(b))
        groups = (end - start) // (1 << m.dims) if lv > b else None  # the roots
        blob_bytes = by_level["levels"][lv]
        row: dict[str, Any] = {
            "level": lv,
            "texels": list(m.level_shape(lv)),
            "nodes": end - start,
            "nodes_reached": int(keep.sum()),
            "groups": groups,
            "possible_groups": possible,
            "fraction": None if groups is None else groups / possible,
            "bytes": dict(blob_bytes),
            "bytes_by_class": _by_class(blob_bytes, blob_class),
            "sse_dropped": float(dropped.sum()),
            "sse_cut": float(cut.sum()),
            "sse_quant": float(quant.sum()),
            "sse_by_class": {
                c: {
                    "dropped": float(sum(dropped[k] for k in range(m.channels) if classes[k] == c)),
                    "quant": float(sum(quant[k] for k in range(m.channels) if classes[k] == c)),
                }
                for c in dict.fromkeys(classes)
            },
        }
        row["sse"] = row["sse_dropped"] + row["sse_quant"]
        row["level_bytes"] = sum(blob_bytes.values())
        sums += row["sse"]
        rows.append(row)
    base_sse_c = (base_energy * weights).sum(axis=(*range(m.dims),))
    base: dict[str, Any] = {
        "levels": f"0..{b}",
        "texels": list(m.level_shape(b)),
        "bytes": by_level["base"],
        "sse": float(base_sse_c.sum()),
        "sse_by_class": {
            c: float(sum(base_sse_c[k] for k in range(m.channels) if classes[k] == c))
            for c in dict.fromkeys(classes)
        },
    }
    sums += base["sse"]
    if abs(sums - total) > SUM_RTOL * max(total, 1e-300):
        raise AssertionError(f"levels + base sum to {sums!r}, the total squared error is {total!r}")
    for row in rows + [base]:
        row["psnr_without"] = _psnr(peak, total - row["sse"], n)
        row["error_share"] = row["sse"] / total if total > 0 else 0.0
    gpu = int(m.stats["gpu_bytes"])
    for row in rows:
        row["byte_share"] = row["level_bytes"] / gpu
    base["byte_share"] = base["bytes"] / gpu
    class_bytes: dict[str, int] = {}
    for row in rows:
        for c, v in row["bytes_by_class"].items():
            class_bytes[c] = class_bytes.get(c, 0) + v
    per_class = {
        c: {
            "bytes": class_bytes.get(c, 0),
            "sse_dropped": sum(r["sse_by_class"][c]["dropped"] for r in rows),
            "sse_quant": sum(r["sse_by_class"][c]["quant"] for r in rows),
            "sse_base": base["sse_by_class"][c],
        }
        for c in dict.fromkeys(classes)
    }
    metric_rms = m.stats.get("coded_rms", m.stats["rms"])
    return {
        "shape": list(m.shape),
        "channels": m.channels,
        "levels": h,
        "base_levels": b,
        "quant": m.quant,
        "color_transform": m.color_transform,
        "transform": m.transform,
        "chroma_cut": m.selection.get("chroma_cut"),
        "gpu_bytes": gpu,
        "bits_per_texel": m.stats["bits_per_texel"],
        "psnr": m.stats["psnr"],
        "metric": m.stats["metric"],
        "peak": peak,
        "samples": n,
        "sse_total": total,
        "sse_metric": metric_rms**2 * n,
        "psnr_from_sse": _psnr(peak, total, n),
        "rows": rows,
        "base": base,
        "overhead": by_level["overhead"],
        "children_bytes": sum(r["bytes"].get("children", 0) for r in rows),
        "classes": per_class,
    }


def _by_class(blob_bytes: dict[str, int], blob_class: dict[str, str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for name, v in blob_bytes.items():
        key = blob_class.get(name, name)  # children: "children"
        out[key] = out.get(key, 0) + v
    return out


# --- the report ---------------------------------------------------------------------------------


def _kib(n: float) -> str:
    return f"{n / 1024:.1f}"


def _db(v: float | None) -> str:
    return "inf" if v is None else f"{v:.2f}"


def case_table(case: dict[str, Any]) -> list[str]:
    """The per-level table of one case (Markdown lines)."""
    a = case["analysis"]
    cols = [c for c in a["classes"] if any(r["bytes_by_class"].get(c) for r in a["rows"])]
    head = ["level", "texels", "nodes", "groups (of possible)", *(f"{c} KiB" for c in cols),
            "children KiB", "total KiB", "bytes %", "dropped SSE", "of which chroma cut",
            "quant SSE", "error %", "PSNR without"]  # fmt: skip
    lines = [
        f"#### {case['dataset']}, {case['case']}: {a['bits_per_texel']:.2f} bpt, "
        f"PSNR {_db(a['psnr'])} dB ({a['metric']}), {a['quant']}, b = {a['base_levels']}, "
        f"h = {a['levels']}, chroma cut {a['chroma_cut']}",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in a["rows"]:
        cells = [
            str(r["level"]),
            "x".join(map(str, r["texels"])),
            str(r["nodes"]),
            "roots" if r["groups"] is None else f"{r['groups']} ({100 * r['fraction']:.1f}%)",
            *(_kib(r["bytes_by_class"].get(c, 0)) for c in cols),
            _kib(r["bytes_by_class"].get("children", 0)),
            _kib(r["level_bytes"]),
            f"{100 * r['byte_share']:.1f}",
            f"{r['sse_dropped']:.4g}",
            f"{r['sse_cut']:.4g}",
            f"{r['sse_quant']:.4g}",
            f"{100 * r['error_share']:.1f}",
            _db(r["psnr_without"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    base = a["base"]
    lines.append(
        f"| base {base['levels']} | {'x'.join(map(str, base['texels']))} | | | "
        + " | ".join("" for _ in cols)
        + f" | | {_kib(base['bytes'])} | {100 * base['byte_share']:.1f} | | | "
        f"{base['sse']:.4g} | {100 * base['error_share']:.1f} | {_db(base['psnr_without'])} |"
    )
    over = sum(a["overhead"].values())
    lines.append(
        f"| overhead | | | | {' | '.join('' for _ in cols)} | | {_kib(over)} | "
        f"{100 * over / a['gpu_bytes']:.1f} | | | | | |"
    )
    lines += ["", "| class | KiB | dropped SSE | quant SSE | base SSE | error % |"]
    lines.append("|---|---|---|---|---|---|")
    for c, v in a["classes"].items():
        sse = v["sse_dropped"] + v["sse_quant"] + v["sse_base"]
        share = 100 * sse / a["sse_total"] if a["sse_total"] > 0 else 0.0
        lines.append(
            f"| {c} | {_kib(v['bytes'])} | {v['sse_dropped']:.4g} | {v['sse_quant']:.4g} | "
            f"{v['sse_base']:.4g} | {share:.1f} |"
        )
    lines += [
        "",
        f"Total squared error {a['sse_total']:.6g} (levels + base; the metric's own "
        f"{a['sse_metric']:.6g}), {a['gpu_bytes']} bytes ({_kib(a['gpu_bytes'])} KiB, of "
        f"which child words {_kib(a['children_bytes'])}).",
        "",
    ]
    return lines


def finding(case: dict[str, Any]) -> str:
    """One sentence: the finest level's share of the bytes and of the error."""
    a = case["analysis"]
    if not a["rows"]:
        return f"{case['dataset']} ({case['case']}): no node level (all in the base)."
    fine = a["rows"][-1]
    big = max(a["rows"], key=lambda r: r["level_bytes"])
    worst = max(a["rows"], key=lambda r: r["sse"])
    quant = sum(r["sse_quant"] for r in a["rows"])
    return (
        f"{case['dataset']} ({case['case']}, {a['bits_per_texel']:.2f} bpt): the finest node "
        f"level {fine['level']} holds {100 * fine['byte_share']:.0f}% of the bytes and "
        f"{100 * fine['error_share']:.0f}% of the error (PSNR {_db(a['psnr'])} -> "
        f"{_db(fine['psnr_without'])} dB without it); the most bytes at level {big['level']} "
        f"({100 * big['byte_share']:.0f}%), the most error at level {worst['level']} "
        f"({100 * worst['error_share']:.0f}%); quantization is "
        f"{100 * quant / a['sse_total'] if a['sse_total'] else 0:.0f}% of the error, child "
        f"words {100 * a['children_bytes'] / a['gpu_bytes']:.1f}% of the bytes."
    )


def summary_table(cases: list[dict[str, Any]]) -> list[str]:
    """One row per case: the two finest node levels' shares of the bytes and the error,
    the error's split (dropped, of which the chroma cut; quantization), the child words'
    and the chroma's share of the bytes."""
    head = ["dataset", "case", "bpt", "PSNR", "finest: bytes / error %",
            "next: bytes / error %", "dropped % (chroma cut)", "quant %", "child words %",
            "chroma bytes %"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in cases:
        a = c["analysis"]
        rows, total, gpu = a["rows"], a["sse_total"] or 1.0, a["gpu_bytes"]
        shares = [
            f"{100 * r['byte_share']:.0f} / {100 * r['error_share']:.0f}" for r in rows[-1:-3:-1]
        ]
        shares += ["-"] * (2 - len(shares))
        dropped = sum(r["sse_dropped"] for r in rows) / total
        cut = sum(r["sse_cut"] for r in rows) / total
        quant = sum(r["sse_quant"] for r in rows) / total
        chroma = a["classes"].get("C1C2", {}).get("bytes", 0) / gpu
        cells = [c["dataset"], c["case"], f"{a['bits_per_texel']:.2f}", _db(a["psnr"]), *shares,
                 f"{100 * dropped:.0f} ({100 * cut:.0f})", f"{100 * quant:.0f}",
                 f"{100 * a['children_bytes'] / gpu:.1f}", f"{100 * chroma:.0f}"]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return lines + [""]


def markdown(res: dict[str, Any]) -> str:
    lines = [
        "### Where the bytes and the error go",
        "",
        "Per node level L (its details refine level L to L+1): node rows stored, groups "
        "stored (of one per texel of level L-1), bytes per channel class from the "
        "manifest's level_ranges, and the squared error the level leaves (dropped: "
        "coefficients not stored, chroma past its cut; quant: the quantization of stored "
        "ones; the base row's error is the float32 rounding of the base), in the PSNR's own "
        "units; PSNR without: the PSNR if that level's error were zero. Exact by "
        "orthogonality of the Haar transform (levels + base = the total, checked to 1e-6).",
        "",
    ]
    done = [c for c in res["cases"] if "analysis" in c]
    lines += summary_table(done)
    for case in done:
        lines += case_table(case)
    lines += [f"{c['dataset']}, {c['case']}: skipped ({c['skipped']})" for c in res["cases"]
              if "skipped" in c]  # fmt: skip
    lines += ["", "### Findings", ""] + [f"- {finding(c)}" for c in done]
    return "\n".join(lines) + "\n"


def report_markdown(res: dict[str, Any], plots_dir: Path, md_dir: Path) -> list[str]:
    """The section's part of ``wavetex bench``'s report (:mod:`wavetex.bench.report`'s
    signature; no plots)."""
    return markdown(res).splitlines() + [""]


# --- the cases ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    item: ds.Item
    label: str
    options: dict[str, Any]


def items(data: Path | None, quick: bool) -> list[ds.Item]:
    """The photos, the brainmask volume and the first BRDF of ``wavetex.bench.datasets``;
    without the shared data, its synthetic RGB image and BRDF."""
    if data is None:
        return ds.datasets(None, quick)
    from wavetex.encoder.readers import read_dataset

    out = ds.photos(data, quick)
    path = data / "volume" / "brainmask.mgz"
    if path.is_file():
        v = read_dataset(str(path))
        a = ds.fit(v.data, (32, 32, 32)) if quick else np.ascontiguousarray(v.data)
        out.append(ds.Item(f"volume/{path.name}", "volume", a, _meta(v)))
    out += ds.brdfs(data, quick)[:1]
    return out


def _meta(d: Any) -> dict[str, Any]:
    return {"kind": d.kind, "name": d.name, "axes": d.axes, "channel_names": d.channel_names,
            "extra": d.extra}  # fmt: skip


def cases(item: ds.Item) -> list[Case]:
    if item.kind == "photo":
        fixed = {"target_ratio": PHOTO_RATIO, "quant": "u8"}
        label = f"{PHOTO_BPT} bpt u8"
    else:
        fixed = {"target_ratio": item.source_bits_per_texel / FIXED_BPT}
        label = f"{FIXED_BPT:g} bpt"
    return [Case(item, "default", {}), Case(item, label, fixed)]


def run_case(case: Case) -> dict[str, Any]:
    """One encode and its :func:`analyse`; a target the data cannot reach (a fixed rate
    below the smallest tree of a tiny quick crop) is recorded as ``skipped``."""
    record: dict[str, Any] = {
        "dataset": case.item.name,
        "kind": case.item.kind,
        "note": case.item.note,
        "case": case.label,
        "options": case.options,
    }
    try:
        encoded = encode(case.item.data, EncodeOptions(**case.options), **case.item.meta)
    except TargetError as e:
        return {**record, "skipped": str(e)}
    record["encode_seconds"] = encoded.manifest.stats["encode_seconds"]
    record["analysis"] = analyse(encoded.container(), case.item.data)
    return record


def main(argv: list[str] | None = None) -> int:
    args = harness.arguments(__doc__.splitlines()[0], argv)
    res: dict[str, Any] = {"meta": harness.meta(args.quick, args.data), "cases": []}
    for item in items(args.data, args.quick):
        for case in cases(item):
            harness.log(f"levels: {item.name} {item.data.shape} {case.label}")
            res["cases"].append(run_case(case))
            done = res["cases"][-1]
            harness.log("  " + (finding(done) if "analysis" in done else done["skipped"]))
    harness.finish(args.out, "levels", res)
    text = markdown(res)
    (args.out / "levels.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
