"""Issue 17, item 2: the format candidates measured as PSNR at equal bytes, by a model.

    .venv/bin/python -m wavetex.bench.candidates --out DIR [--data DIR] [--quick]

Writes DIR/candidates.json and DIR/candidates.md. Subjects: 2048^2 centre crops of the
aerial photos (u8 RGB) at 3.56 and 8 bits per texel, the volume ``brainmask.mgz`` at 2 and
0.5 (its whole tree fits in 1.1: 2 does not bind) and the first BRDF of
:func:`wavetex.bench.datasets.brdfs` at 2 bits per texel, all in ``u8``
(quick: the quick items of :mod:`wavetex.bench.datasets`, one budget each).

The model. The encoder's own pyramid and selectors (``encoding._resolve``, ``_transform``:
a copy here would drift from the encoder it measures) give, for a threshold ``T``, the
stored groups of every node level. Bytes are counted per stored node per level: base
(float32) + child words (the children texture as the planner counts it) + per coefficient
texture ``nodes x components x bits / 8``, the 8-bit prefix padded to whole texture rows
as the encoder pads it, the rest per texture padded to whole rows. The squared error is
exact by orthogonality of the Haar basis (docs/format.md, "The transform"): the energy the
selector drops (unstored groups, chroma beyond its cut) plus, per stored node and
coefficient, ``w_c V (d - Q(d))**2``, ``V`` the node's valid finest samples and ``w_c`` the
colour weight. ``Q`` is today's u8 (``float32(peak / 127)`` per level and coefficient, as
:mod:`wavetex.encoder.quantization`) at 8 bits, and at fewer bits ``b`` a uniform
quantizer of ``2**(b-1) - 1`` steps per sign whose step minimises that level's and
coefficient's error (chosen on every 4th stored coefficient, then applied to all). A
candidate's threshold is the smallest whose bytes fit the budget (bisection over the
selector's candidate thresholds), at the base levels of the real encode and at the chroma
cut that gives the candidate its best PSNR. The real encode (``target_ratio`` = source bits
/ budget) calibrates the model: its bytes and measured PSNR against the model's at its own
threshold (``offset_db`` = real - model).

Candidates (issue 17, item 2), each as PSNR at the budget and the delta against the
model's figure for today's format:

1. ``today``: today's format (version 4), the model and the real encode;
2. ``bits``: 4 bits at the finest 1, 2, 3 node levels; 5 and 6 bits at the finest 1 and 2
   (for information: not a GPU-friendly packing); per-level depth chosen greedily among
   4/6/8, finest level first, each level the depth with the best PSNR at the budget;
3. ``rdo``: each coefficient costs its bytes whether zero or not (fixed-rate texels), so
   per coefficient the rate term is constant and nearest rounding is the RD optimum;
   measured: dead-zone rounding (``floor(|x|/s + 1/2 - z)``, z = 1/6 and 1/3) at equal
   bytes, and the only byte saving RDO can make, dropping stored leaf groups whose every
   coefficient quantizes to zero (same reconstruction, fewer bytes, spent on a lower
   threshold; three fixed-point rounds), at 8 bits and with 4 bits at the finest level;
4. ``klt``: a per-dataset KLT of the colour channels (of the pixels, or of the finest
   details) instead of opponent: orthonormal, so every channel weighs 1; channels 2-3
   take the chroma cut; today's format and with 4 bits at the finest level;
5. ``vq``: a codebook of the finest node level's full-class groups (``2**n`` nodes x the
   luma details: 12 values for RGB images), trained by k-means (Lloyd, on a subsample)
   with 256 and 4096 entries; index 8 or 16 bits per group in the texture, the codebook
   float16 (its rounding not counted); chroma at that level (cut 0) stays 8 bits;
6. ``words``: the child words' bytes per level and each level's fullness at today's
   threshold; PSNR at equal bytes when full levels carry no words, and the ceiling when no
   level carries any;
7. ``key``: groups ranked by energy per byte (weight ``sqrt(E / (2**n c))``, ``c`` the
   bytes per node of the group's level) instead of energy per node, today and with 4 bits
   at the finest level.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.bench.datasets import DEFAULT_DATA, Item, brdfs, photos, volumes
from wavetex.encoder.color import OPPONENT_WEIGHTS
from wavetex.encoder.encoding import (
    EncodeOptions,
    _resolve,
    _Resolved,
    _transform,
    encode,
    one_blas_thread,
    texture_plan,
)
from wavetex.encoder.errors import InputError
from wavetex.encoder.selection import (
    Norms,
    Pyramid,
    Selector,
    build_pyramid,
    keep_threshold,
    measure_norms,
)
from wavetex.encoder.transform import forward
from wavetex.encoder.tree import plan_layout

PHOTO_BPT = (3.56, 8.0)
OTHER_BPT = 2.0
VOLUME_BPT = (2.0, 0.5)  # brainmask's whole tree fits in 1.1 bpt: 2.0 does not bind
SEARCH_EVERY = 4  # step search of a low-bit quantizer on every 4th stored coefficient
STEP_GRID = 2.0 ** (-np.arange(0, 6.01, 0.25))  # step / (peak / qmax): 6 octaves, 2**(1/4)
DEAD_ZONES = (1 / 6, 1 / 3)
VQ_ENTRIES = (256, 4096)
VQ_TRAIN = 65536  # groups the codebook is trained on (quick: 4096)
VQ_ITERATIONS = 8
MAX_WIDTH = 16384


def _noop(*_: Any) -> None:
    return None


@dataclass
class Subject:
    """One dataset at one budget, with its pyramid and selectors in a colour transform."""

    name: str
    kind: str
    bpt: float
    r: _Resolved
    pyr: Pyramid
    selectors: dict[int, Selector]
    weights: tuple[float, ...]  # per channel, the squared-error weight
    color: str  # "opponent" or "none" (a KLT subject uses "opponent"'s texture classes)
    base_levels: int
    budget: float  # bytes
    real: dict[str, Any] = field(default_factory=dict)
    _vol: dict[int, NDArray[np.float64]] = field(default_factory=dict, repr=False)

    @property
    def h(self) -> int:
        return self.pyr.levels

    @property
    def z(self) -> int:
        return 1 << self.pyr.dims

    @property
    def d(self) -> int:
        return self.z - 1

    @property
    def samples(self) -> int:
        return math.prod(self.pyr.shape) * self.r.source.shape[-1]

    def psnr(self, err: float) -> float:
        return 10 * math.log10(self.r.peak**2 / max(err / self.samples, 1e-300))

    def volume(self, level: int) -> NDArray[np.float64]:
        """``(*S[level])``: valid finest samples under each node of ``level``."""
        if level not in self._vol:
            size = 1 << (self.h - level)
            v = np.ones((), np.float64)
            for s, n in zip(self.pyr.shape, self.pyr.level_shape(level), strict=True):
                lo = np.arange(n, dtype=np.int64) * size
                v = np.multiply.outer(v, (np.minimum(lo + size, s) - lo).astype(np.float64))
            self._vol[level] = v
        return self._vol[level]

    def classes(self, cut: int) -> list[tuple[int, int, int]]:
        """Coefficient textures (first, components, node levels) at chroma cut ``cut``."""
        return texture_plan(self.pyr, self.color, self.h - self.base_levels, cut)

    def node_bytes(self, cut: int, bits: Sequence[int]) -> list[float]:
        """Coefficient bytes per stored node, per node level b..h-1."""
        out = [0.0] * (self.h - self.base_levels)
        for _, comps, levels in self.classes(cut):
            for lv in range(levels):
                out[lv] += comps * bits[lv] / 8
        return out


def today_bits(s: Subject) -> tuple[int, ...]:
    return (8,) * (s.h - s.base_levels)


def fine_bits(s: Subject, levels: int, bits: int) -> tuple[int, ...]:
    n = s.h - s.base_levels
    levels = min(levels, n)
    return (8,) * (n - levels) + (bits,) * levels


# -- the stored set -------------------------------------------------------------------------


def group_mask(sel: Selector, level: int, t: float) -> NDArray[np.bool_]:
    """``(*S[level])``: the groups under the nodes of parent level ``level`` stored at T."""
    k = sel.key[level]
    return np.asarray((k >= keep_threshold(t)) & (k > 0))


def expand(mask: NDArray[np.bool_], shape: tuple[int, ...]) -> NDArray[np.bool_]:
    """A parent-level mask to its children's level ``shape`` (each parent's 2x..x2 block)."""
    out = mask
    for axis in range(mask.ndim):
        out = np.repeat(out, 2, axis=axis)
    return out[tuple(slice(0, n) for n in shape)]


def node_masks(s: Subject, sel: Selector, t: float) -> list[NDArray[np.bool_]]:
    """Per node level b..h-1, ``(*S[L])`` the stored nodes (level b: every root)."""
    b = s.base_levels
    out = [np.ones(s.pyr.level_shape(b), bool)] if b < s.h else []
    for level in range(b + 1, s.h):
        out.append(expand(group_mask(sel, level - 1, t), s.pyr.level_shape(level)))
    return out


# -- bytes ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Costs:
    """How a candidate's bytes are counted beyond its per-level bit depths."""

    words: str = "all"  # "all", "not-full" (full levels carry no words), "none"
    saved_nodes: tuple[int, ...] = ()  # per node level, stored nodes not counted (RDO)
    vq_index_bits: int = 0  # > 0: the finest level's full class as a codebook index
    vq_codebook_bytes: int = 0


def full_values(s: Subject) -> int:
    """Coefficients per node of the full class (luma with opponent, else every channel)."""
    return s.d if s.color == "opponent" else s.d * s.pyr.channels


def base_bytes(s: Subject) -> int:
    pyr = s.pyr
    return 4 * pyr.channels * sum(math.prod(pyr.level_shape(lv)) for lv in range(s.base_levels + 1))


def count_bytes(
    s: Subject, sel: Selector, cut: int, t: float, bits: Sequence[int], costs: Costs = Costs()
) -> float:
    """The model's GPU bytes at threshold ``t``; for today's format the planner's exactly."""
    b = s.base_levels
    roots = math.prod(s.pyr.level_shape(b)) if b < s.h else 0
    groups = sel.groups(b, t)
    layout = plan_layout(s.pyr.dims, roots, groups, MAX_WIDTH)
    total = float(base_bytes(s))
    nodes = [e - st for st, e in layout.level_nodes]
    if costs.saved_nodes:
        nodes = [n - k for n, k in zip(nodes, costs.saved_nodes, strict=True)]
    if costs.words == "all":
        cw = layout.children_width
        total += 8 * cw * -(-layout.children_words // cw)
    elif costs.words == "not-full":
        for lv in range(len(nodes) - 1):
            if groups[lv] < nodes[lv]:  # not every node of the level has children
                total += nodes[lv] / 4  # 2 bits per inner node
    w = layout.width
    for first, comps, levels in s.classes(cut):
        n8 = 0
        while n8 < levels and bits[n8] == 8:
            n8 += 1
        # the 8-bit prefix, padded to whole rows (as the encoder's textures)
        total += w * -(-(s.z + sum(nodes[:n8])) // w) * comps
        rest = 0.0
        coded = costs.vq_index_bits and first < full_values(s)  # the codebook's class
        for lv in range(n8, levels):
            if coded and lv == len(nodes) - 1:
                rest += nodes[lv] / s.z * costs.vq_index_bits / 8 if first == 0 else 0.0
            else:
                rest += nodes[lv] * comps * bits[lv] / 8
        if rest:
            row = w * (1 if coded else comps)
            total += math.ceil(rest / row) * row
    return total + costs.vq_codebook_bytes


def thresholds(sel: Selector) -> NDArray[np.float64]:
    return np.concatenate([[0.0], sel.candidates.astype(np.float64), [np.inf]])


def for_budget(
    bytes_at: Callable[[float], float], cands: NDArray[np.float64], budget: float
) -> float | None:
    """The smallest candidate threshold whose bytes fit ``budget`` (bytes fall as T rises)."""
    lo, hi = 0, cands.size - 1
    if bytes_at(cands[hi]) > budget:
        return None
    while lo < hi:
        mid = (lo + hi) // 2
        if bytes_at(cands[mid]) <= budget:
            hi = mid
        else:
            lo = mid + 1
    return float(cands[lo])


# -- squared error --------------------------------------------------------------------------


def quantize_values(
    d: NDArray[np.float32], step: np.float32, bits: int, rounding: float = 0.5
) -> NDArray[np.float32]:
    """``d`` through a uniform quantizer of ``step`` with ``2**(bits-1) - 1`` steps per
    sign: nearest rounding (``rounding`` 0.5) or a dead zone (``floor(|x| / s + rounding)``),
    dequantized in float32 as every decoder does (``float32(q) * step``)."""
    qmax = (1 << (bits - 1)) - 1
    y = d / step
    q = np.rint(y) if rounding == 0.5 else np.sign(y) * np.floor(np.abs(y) + np.float32(rounding))
    np.clip(q, -qmax, qmax, out=q)
    return np.asarray(q.astype(np.float32) * step, np.float32)


def choose_step(d: NDArray[np.float32], v: NDArray[np.float64], bits: int) -> np.float32:
    """The step of one level's and coefficient's stored values ``d`` (weights ``v``): at 8
    bits today's u8, ``float32(peak / 127)``; at fewer bits the step of ``STEP_GRID`` with
    the least weighted error on every ``SEARCH_EVERY``-th value. 0 where every ``d`` is 0."""
    peak = float(np.abs(d).max()) if d.size else 0.0
    if peak == 0:
        return np.float32(0)
    if bits == 8:
        return np.float32(np.float32(peak) / np.float32(127))
    qmax = (1 << (bits - 1)) - 1
    xs, ws = d[::SEARCH_EVERY], v[::SEARCH_EVERY]

    def err(step: np.float32) -> float:
        return float(np.dot(np.square(xs - quantize_values(xs, step, bits), dtype=np.float64), ws))

    return min((np.float32(peak / qmax * g) for g in STEP_GRID), key=err)


def quant_error(
    d: NDArray[np.float32], v: NDArray[np.float64], bits: int, rounding: float = 0.5
) -> float:
    """``sum v (d - Q(d))**2`` of one level's and coefficient's stored values ``d``, ``Q``
    at the step of :func:`choose_step` (a step of 0: the values are all zero)."""
    step = choose_step(d, v, bits)
    if step == 0:
        return float(np.dot(np.square(d, dtype=np.float64), v))
    r = d - quantize_values(d, step, bits, rounding)
    return float(np.dot(np.square(r, dtype=np.float64), v))


VqError = Callable[[Selector, float], float]  # (selector, T) -> the codebook's error


@dataclass
class Outcome:
    threshold: float
    bytes: float
    dropped: float
    quant: float
    cut: int

    @property
    def error(self) -> float:
        return self.dropped + self.quant


def coefficient_weights(s: Subject) -> NDArray[np.float64]:
    return np.repeat(np.asarray(s.weights, np.float64), s.d)


def level_quant_errors(
    s: Subject,
    masks: list[NDArray[np.bool_]],
    cut: int,
    bits: Sequence[int],
    rounding: float = 0.5,
    vq_level_error: float | None = None,
) -> list[float]:
    """Per node level, the quantization error of its stored coefficients."""
    w = coefficient_weights(s)
    out = []
    classes = s.classes(cut)
    for lv, mask in enumerate(masks):
        level = s.base_levels + lv
        det = s.pyr.details[level][mask]
        vol = s.volume(level)[mask]
        total = 0.0
        for first, comps, levels in classes:
            if lv >= levels:
                continue
            if (
                vq_level_error is not None
                and lv == len(masks) - 1
                and first < s.d * (1 if s.color == "opponent" else s.pyr.channels)
            ):
                continue  # counted by the codebook
            for k in range(first, first + comps):
                r = rounding if bits[lv] == 8 else 0.5
                total += quant_error(np.ascontiguousarray(det[:, k]), vol * w[k], bits[lv], r)
        out.append(total)
    if vq_level_error is not None:
        out[-1] += vq_level_error
    return out


def dropped_error(s: Subject, sel: Selector, t: float, ref: Selector | None = None) -> float:
    """Dropped energy at ``t``: ``sel``'s own, or with ``ref``'s energies under ``sel``'s
    stored set (a selector ranked by another key)."""
    if ref is None:
        return sel.dropped(s.base_levels, t)
    total = sum(ref.lost[s.base_levels :])
    for lv in range(s.base_levels, s.h - 1):
        unstored = ref.weight[lv][~group_mask(sel, lv, t)].astype(np.float64)
        total += s.z * float(np.dot(unstored, unstored))
    return total


def evaluate(
    s: Subject,
    cut: int,
    bits: Sequence[int],
    *,
    t: float | None = None,
    sel: Selector | None = None,
    ref: Selector | None = None,
    costs: Costs = Costs(),
    rounding: float = 0.5,
    vq: VqError | None = None,
) -> Outcome | None:
    """The outcome at the budget (or at threshold ``t``), None where nothing fits."""
    sel = sel if sel is not None else s.selectors[cut]
    if t is None:
        t = for_budget(
            lambda x: count_bytes(s, sel, cut, x, bits, costs), thresholds(sel), s.budget
        )
        if t is None:
            return None
    masks = node_masks(s, sel, t)
    vq_err = vq(sel, t) if vq is not None else None
    quant = sum(level_quant_errors(s, masks, cut, bits, rounding, vq_err))
    return Outcome(
        threshold=t,
        bytes=count_bytes(s, sel, cut, t, bits, costs),
        dropped=dropped_error(s, sel, t, ref),
        quant=quant,
        cut=cut,
    )


def cuts(s: Subject) -> list[int]:
    return [c for c in s.selectors if c <= s.h - s.base_levels]


def best_of(outcomes: Sequence[Outcome | None]) -> Outcome | None:
    outs = [o for o in outcomes if o is not None]
    return min(outs, key=lambda o: o.error) if outs else None


def best_over_cuts(s: Subject, bits: Sequence[int], **options: Any) -> Outcome | None:
    """:func:`evaluate` at every chroma cut, the least error."""
    return best_of([evaluate(s, c, bits, **options) for c in cuts(s)])


# -- candidates -----------------------------------------------------------------------------


def row(
    s: Subject, candidate: str, variant: str, o: Outcome | None, base: float | None, **extra: Any
) -> dict[str, Any]:
    out: dict[str, Any] = {
        "dataset": s.name,
        "bpt": s.bpt,
        "candidate": candidate,
        "variant": variant,
    }
    if o is None:
        out.update(psnr=None, delta_db=None, note="nothing fits the budget")
    else:
        p = s.psnr(o.error)
        out.update(
            psnr=round(p, 3),
            delta_db=None if base is None else round(p - base, 3),
            bytes=int(o.bytes),
            cut=o.cut,
            threshold=o.threshold,
            dropped_share=round(o.dropped / o.error, 4) if o.error else 0.0,
        )
    out.update(extra)
    return out


def run_bits(s: Subject, base: float) -> tuple[list[dict[str, Any]], int]:
    rows = []
    best_cut, best = s.real["chroma_cut"], -math.inf
    for bits, levels in ((4, 1), (4, 2), (4, 3), (5, 1), (5, 2), (6, 1), (6, 2)):
        if levels > s.h - s.base_levels:
            continue
        o = best_over_cuts(s, fine_bits(s, levels, bits))
        rows.append(row(s, "bits", f"{bits} bits, finest {levels}", o, base,
                        gpu_friendly=bits == 4))  # fmt: skip
        if o is not None and bits == 4 and s.psnr(o.error) > best:
            best, best_cut = s.psnr(o.error), o.cut
    # greedy per level, finest first, among 4/6/8 and among 4/8 (the GPU-friendly
    # packings), from today's depths at today's cut and at the best 4-bit cut: the better
    for choices, label in (((4, 6), "greedy 4/6/8 per level"), ((4,), "greedy 4/8 per level")):
        found: list[tuple[Outcome | None, list[int]]] = []
        for cut in sorted({best_cut, s.real["chroma_cut"]}):
            depth = list(today_bits(s))
            current = evaluate(s, cut, depth)
            for lv in range(len(depth) - 1, -1, -1):
                for choice in choices:
                    trial = depth.copy()
                    trial[lv] = choice
                    o = evaluate(s, cut, trial)
                    if o is not None and (current is None or o.error < current.error):
                        depth, current = trial, o
            found.append((current, depth))
        current, depth = min(found, key=lambda f: math.inf if f[0] is None else f[0].error)
        rows.append(row(s, "bits", label, current, base, depths=depth))
    return rows, best_cut


def prune_zero_groups(
    s: Subject, sel: Selector, t: float, cut: int, bits: Sequence[int]
) -> tuple[int, ...]:
    """Per node level, the nodes of stored leaf groups whose every coefficient quantizes to
    zero (at that level's scale): droppable with the same reconstruction."""
    masks = node_masks(s, sel, t)
    classes = s.classes(cut)
    saved = [0] * len(masks)
    for lv in range(1, len(masks)):
        level = s.base_levels + lv
        shape = s.pyr.level_shape(level)
        det = s.pyr.details[level]
        zero = np.ones(shape, bool)
        for first, comps, levels in classes:
            if lv >= levels:
                continue
            for k in range(first, first + comps):
                x = det[..., k]
                stored = x[masks[lv]]
                vs = s.volume(level)[masks[lv]]
                step = float(choose_step(np.ascontiguousarray(stored), vs, bits[lv]))
                if step == 0:
                    continue
                zero &= np.abs(x) < step / 2
        leaf = (
            np.ones(shape, bool) if level == s.h - 1 else ~expand(group_mask(sel, level, t), shape)
        )
        node_ok = zero & leaf & masks[lv]
        # a group is droppable when all of its 2**n nodes are (blocks of the level)
        parent = s.pyr.level_shape(level - 1)
        padded = np.zeros(tuple(2 * n for n in parent), bool)
        padded[tuple(slice(0, n) for n in shape)] = True
        full = np.zeros_like(padded)
        full[tuple(slice(0, n) for n in shape)] = node_ok
        padded_ok = full | ~padded  # nodes outside the data count as zero
        blocks = padded_ok.reshape([v for n in parent for v in (n, 2)])
        whole = blocks.all(axis=tuple(2 * i + 1 for i in range(len(parent))))
        saved[lv] = int((whole & group_mask(sel, level - 1, t)).sum()) * s.z
    return tuple(saved)


def run_rdo(s: Subject, base: float, cut4: int) -> list[dict[str, Any]]:
    rows = []
    cut = s.real["chroma_cut"]
    for z in DEAD_ZONES:
        o = evaluate(s, cut, today_bits(s), rounding=0.5 - z)
        rows.append(row(s, "rdo", f"dead zone z={z:.3f}, 8 bits", o, base))
    for label, bits, c in (
        ("8 bits", today_bits(s), cut),
        ("4 bits finest 1", fine_bits(s, 1, 4), cut4),
    ):
        sel = s.selectors[c]
        start = evaluate(s, c, bits)
        if start is None:
            continue
        t = start.threshold
        saved: tuple[int, ...] = ()
        best: Outcome | None = start
        for _ in range(3):
            saved_t = prune_zero_groups(s, sel, t, c, bits)
            costs = Costs(saved_nodes=saved_t)
            if any(saved_t) and count_bytes(s, sel, c, t, bits, costs) <= s.budget:
                o = evaluate(s, c, bits, t=t, costs=costs)
                if o is not None and (best is None or o.error <= best.error):
                    best, saved = o, saved_t
            nxt = for_budget(
                partial(count_bytes, s, sel, c, bits=bits, costs=costs), thresholds(sel), s.budget
            )
            if nxt is None or nxt == t:
                break
            t = nxt
        nodes_saved = sum(saved)
        rows.append(row(s, "rdo", f"drop all-zero leaf groups, {label}", best, base,
                        nodes_saved=nodes_saved))  # fmt: skip
    return rows


def klt_matrix(values: NDArray[np.float64]) -> NDArray[np.float32]:
    """Rows: the eigenvectors of the channels' covariance, largest first, each signed so
    its sum is positive (the first is then a luma)."""
    ev, vecs = np.linalg.eigh(np.cov(values.T))
    m = vecs[:, ::-1].T.copy()
    m *= np.where(m.sum(axis=1) < 0, -1.0, 1.0)[:, None]
    return m.astype(np.float32)


def klt_subject(s: Subject, on: str) -> Subject | None:
    """``s`` coded in a KLT of its channels (computed on the pixels or the finest details)."""
    r = s.r
    if r.valid is not None or r.source.shape[-1] != 3:
        return None
    values = r.source.astype(np.float32)
    if r.transform is not None and r.transform["type"] != "none":
        values = forward(values, r.transform).astype(np.float32)
    flat = values.reshape(-1, 3)
    if on == "pixels":
        m = klt_matrix(flat[:: max(1, flat.shape[0] // 1_000_000)].astype(np.float64))
    else:
        fine = s.pyr.details[s.h - 1]  # opponent details (C, d) -> RGB details
        from wavetex.encoder.color import OPPONENT_INVERSE

        dets = fine.reshape(-1, 3, s.d).transpose(0, 2, 1).reshape(-1, 3).astype(np.float64)
        m = klt_matrix(dets @ OPPONENT_INVERSE.T.astype(np.float64))
    pyr = build_pyramid(values, lambda band: (band.astype(np.float32) @ m.T).astype(np.float32))
    weights = (1.0, 1.0, 1.0)
    norms = measure_norms(pyr, weights, (1, 2))
    selectors = {c: Selector(norms, pyr.dims, c) for c in s.selectors}
    return Subject(
        name=s.name, kind=s.kind, bpt=s.bpt, r=r, pyr=pyr, selectors=selectors,
        weights=weights, color="opponent", base_levels=s.base_levels, budget=s.budget,
        real={**s.real, "klt": m.round(4).tolist()},
    )  # fmt: skip


def run_klt(s: Subject, base: float) -> list[dict[str, Any]]:
    rows = []
    for on in ("pixels", "details"):
        k = klt_subject(s, on)
        if k is None:
            rows.append(row(s, "klt", f"KLT of the {on}", None, base, note="not 3 channels"))
            continue
        for label, nbits in (("8 bits", None), ("4 bits finest 1", 1)):
            o = best_over_cuts(k, today_bits(k) if nbits is None else fine_bits(k, nbits, 4))
            rows.append(row(s, "klt", f"KLT of the {on}, {label}", o, base, matrix=k.real["klt"]))
    return rows


def _kmeans(x: NDArray[np.float32], k: int, iterations: int, seed: int = 0) -> NDArray[np.float32]:
    rng = np.random.default_rng(seed)
    c = x[rng.choice(x.shape[0], k, replace=False)].copy()
    for _ in range(iterations):
        idx, _ = _assign(x, c)
        sums = np.zeros_like(c, dtype=np.float64)
        np.add.at(sums, idx, x)
        counts = np.bincount(idx, minlength=k)
        live = counts > 0
        c[live] = (sums[live] / counts[live, None]).astype(np.float32)
        dead = np.flatnonzero(~live)  # empty cells: reseed at random points
        if dead.size:
            c[dead] = x[rng.choice(x.shape[0], dead.size, replace=False)]
    return c


def _assign(
    x: NDArray[np.float32], c: NDArray[np.float32]
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Nearest entry and squared distance per row of ``x``, in chunks (BLAS products)."""
    cc = np.einsum("ij,ij->i", c, c)
    idx = np.empty(x.shape[0], np.int64)
    dist = np.empty(x.shape[0], np.float64)
    for lo in range(0, x.shape[0], 8192):
        part = x[lo : lo + 8192]
        dd = cc[None, :] - 2 * (part @ c.T)
        i = dd.argmin(axis=1)
        idx[lo : lo + 8192] = i
        diff = part.astype(np.float64) - c[i].astype(np.float64)
        dist[lo : lo + 8192] = np.einsum("ij,ij->i", diff, diff)
    return idx, dist


def finest_groups(s: Subject) -> tuple[NDArray[np.float32], NDArray[np.float64], int]:
    """The finest node level's full-class groups: ``(G, 2**n * kv)`` vectors, their
    per-coefficient error weight ``(G, 2**n * kv)`` (w V, 0 outside the data), and kv."""
    level = s.h - 1
    kv = full_values(s)
    det = s.pyr.details[level][..., :kv]
    vol = s.volume(level) * s.weights[0]
    parent = s.pyr.level_shape(level - 1)
    dims = s.pyr.dims
    pad = np.zeros((*(2 * n for n in parent), kv), np.float32)
    pad[tuple(slice(0, n) for n in det.shape[:-1])] = det
    pv = np.zeros(tuple(2 * n for n in parent), np.float64)
    pv[tuple(slice(0, n) for n in vol.shape)] = vol
    axes = (*range(0, 2 * dims, 2), *range(1, 2 * dims, 2))
    g = pad.reshape(*[v for n in parent for v in (n, 2)], kv).transpose(*axes, 2 * dims)
    gv = pv.reshape([v for n in parent for v in (n, 2)]).transpose(*axes)
    groups = g.reshape(-1, s.z * kv)
    weight = np.repeat(gv.reshape(-1, s.z), kv, axis=1)
    return np.ascontiguousarray(groups), weight, kv


def run_vq(s: Subject, base: float, quick: bool) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    if s.h - s.base_levels < 2:
        return rows
    groups, weight, kv = finest_groups(s)
    energy = np.einsum("ij,ij->i", groups.astype(np.float64) ** 2, weight)
    nonzero = np.flatnonzero(energy > 0)
    rng = np.random.default_rng(1)
    train = groups[
        rng.choice(nonzero, min(nonzero.size, 4096 if quick else VQ_TRAIN), replace=False)
    ]
    for entries in VQ_ENTRIES:
        k = min(entries, max(1, train.shape[0] // 4))
        started = time.perf_counter()
        book = _kmeans(train, k, VQ_ITERATIONS)
        idx, _ = _assign(groups, book)
        err_g = np.einsum("ij,ij->i", (groups.astype(np.float64) - book[idx]) ** 2, weight)
        err_map = err_g.reshape(s.pyr.level_shape(s.h - 2))
        seconds = time.perf_counter() - started
        index_bits = 8 if entries <= 256 else 16
        costs = Costs(vq_index_bits=index_bits, vq_codebook_bytes=k * s.z * kv * 2)

        def vq_error(sel: Selector, t: float, e: NDArray[np.float64] = err_map) -> float:
            return float(e[group_mask(sel, s.h - 2, t)].sum())  # the finest level's groups

        def run(c: int, costs: Costs = costs, vq: VqError = vq_error) -> Outcome | None:
            return evaluate(s, c, today_bits(s), costs=costs, vq=vq)

        o = best_of([run(c) for c in cuts(s)])
        extra = {
            "entries": k,
            "codebook_bytes": costs.vq_codebook_bytes,
            "group_values": s.z * kv,
            "train_groups": int(train.shape[0]),
            "kmeans_seconds": round(seconds, 1),
        }
        variant = f"codebook {entries} entries, {index_bits}-bit index"
        rows.append(row(s, "vq", variant, o, base, **extra))
    return rows


def word_table(s: Subject) -> list[dict[str, Any]]:
    """Per node level at the real threshold: nodes, fullness, child-word and coefficient
    bytes."""
    cut, t = s.real["chroma_cut"], s.real["threshold"]
    sel = s.selectors[cut]
    groups = sel.groups(s.base_levels, t)
    nb = s.node_bytes(cut, today_bits(s))
    roots = math.prod(s.pyr.level_shape(s.base_levels))
    nodes = [roots] + [g * s.z for g in groups]
    out = []
    for lv, n in enumerate(nodes):
        inner = lv < len(nodes) - 1
        out.append({
            "level": s.base_levels + lv,
            "nodes": n,
            "full_fraction": round(groups[lv] / n, 4) if inner and n else None,
            "word_bytes": n / 4 if inner else 0,
            "coeff_bytes": n * nb[lv],
        })  # fmt: skip
    return out


def run_words(s: Subject, base: float) -> list[dict[str, Any]]:
    rows = []
    for words, label in (
        ("not-full", "full levels without words"),
        ("none", "ceiling: no child words"),
    ):
        o = best_over_cuts(s, today_bits(s), costs=Costs(words=words))
        rows.append(row(s, "words", label, o, base))
    return rows


def run_key(s: Subject, base: float, norms: Norms) -> list[dict[str, Any]]:
    rows = []
    for label, nbits in (("8 bits", None), ("4 bits finest 1", 1)):

        def one(c: int, n: int | None = nbits) -> Outcome | None:
            bits = today_bits(s) if n is None else fine_bits(s, n, 4)
            cost = s.node_bytes(c, bits)
            scale = [1.0] * s.h
            for lv, nb in enumerate(cost):
                scale[s.base_levels + lv] = 1 / math.sqrt(nb) if nb else 1.0
            scaled = Norms(
                full=[
                    (f * np.float32(scale[i])).astype(np.float32) for i, f in enumerate(norms.full)
                ],
                short=[
                    (f * np.float32(scale[i])).astype(np.float32) for i, f in enumerate(norms.short)
                ],
            )
            sel = Selector(scaled, s.pyr.dims, c)
            return evaluate(s, c, bits, sel=sel, ref=s.selectors[c])

        o = best_of([one(c) for c in cuts(s)])
        rows.append(row(s, "key", f"energy per byte, {label}", o, base))
    return rows


# -- subjects -------------------------------------------------------------------------------


def subject(item: Item, bpt: float) -> Subject:
    """Transform ``item`` as the encoder does and encode it for real at ``bpt``."""
    ratio = item.source_bits_per_texel / bpt
    options = EncodeOptions(target_ratio=ratio, quant="u8")
    kind = item.meta.get("kind", "array")
    with one_blas_thread():
        started = time.perf_counter()
        enc = encode(item.data, options, kind=kind, extra=item.meta.get("extra"))
        seconds = time.perf_counter() - started
        r = _resolve(item.data, options, kind)
        pyr, selectors = _transform(r, _noop)
    m = enc.manifest
    channels = r.source.shape[-1]
    weights = tuple(OPPONENT_WEIGHTS[:channels]) if r.color == "opponent" else (1.0,) * channels
    if r.nodata is not None:
        weights = (*weights, 0.0)
    real = {
        "psnr": m.stats["psnr"],
        "gpu_bytes": m.stats["gpu_bytes"],
        "bits_per_texel": m.stats["bits_per_texel"],
        "base_levels": m.base_levels,
        "chroma_cut": m.selection["chroma_cut"],
        "threshold": m.selection["threshold"] if m.selection["threshold"] is not None else math.inf,
        "encode_seconds": round(seconds, 1),
    }
    texels = math.prod(item.data.shape[:-1])
    return Subject(
        name=item.name, kind=item.kind, bpt=bpt, r=r, pyr=pyr, selectors=selectors,
        weights=weights, color=r.color, base_levels=m.base_levels,
        budget=texels * item.source_bits_per_texel / ratio / 8, real=real,
    )  # fmt: skip


def calibrate(s: Subject) -> dict[str, Any]:
    cut, t = s.real["chroma_cut"], s.real["threshold"]
    o = evaluate(s, cut, today_bits(s), t=t)
    assert o is not None
    model = s.psnr(o.error)
    return {
        "model_psnr": round(model, 3),
        "real_psnr": round(s.real["psnr"], 3),
        "offset_db": round(s.real["psnr"] - model, 4),
        "model_bytes": int(o.bytes),
        "real_bytes": s.real["gpu_bytes"],
        "budget": int(s.budget),
        "dropped_share": round(o.dropped / o.error, 4),
    }


def measure(s: Subject, quick: bool, log: Callable[[str], None]) -> dict[str, Any]:
    started = time.perf_counter()
    cal = calibrate(s)
    today = evaluate(s, s.real["chroma_cut"], today_bits(s))
    base = s.psnr(today.error) if today is not None else None
    assert base is not None
    rows = [row(s, "today", "model", today, base), {
        "dataset": s.name, "bpt": s.bpt, "candidate": "today", "variant": "real encode",
        "psnr": round(s.real["psnr"], 3), "delta_db": round(s.real["psnr"] - base, 3),
        "bytes": s.real["gpu_bytes"], "cut": s.real["chroma_cut"],
    }]  # fmt: skip
    log(f"{s.name} {s.bpt}: today {base:.3f} (real {s.real['psnr']:.3f})")
    more, cut4 = run_bits(s, base)
    rows += more
    log(f"  bits done ({time.perf_counter() - started:.0f} s)")
    rows += run_rdo(s, base, cut4)
    log(f"  rdo done ({time.perf_counter() - started:.0f} s)")
    rows += run_words(s, base)
    channels = s.r.source.shape[-1]
    norms = measure_norms(s.pyr, s.weights, (1, 2) if s.color == "opponent" else ())
    rows += run_key(s, base, norms)
    log(f"  words, key done ({time.perf_counter() - started:.0f} s)")
    rows += run_vq(s, base, quick)
    log(f"  vq done ({time.perf_counter() - started:.0f} s)")
    if channels == 3:
        rows += run_klt(s, base)
        log(f"  klt done ({time.perf_counter() - started:.0f} s)")
    return {
        "dataset": s.name,
        "kind": s.kind,
        "bpt": s.bpt,
        "shape": list(s.pyr.shape),
        "calibration": cal,
        "real": s.real,
        "levels": word_table(s),
        "rows": rows,
        "seconds": round(time.perf_counter() - started, 1),
    }


def items(data: Path, quick: bool) -> list[tuple[Item, float]]:
    """The subjects in run order: photos at the lower budget, the volume (at 2 and 0.5
    bpt), the BRDF, then photos at the higher budget (quick: one budget each)."""
    pics = photos(data, quick)
    vols = [v for v in volumes(data, quick) if "brainmask" in v.name or quick]
    out = [(p, PHOTO_BPT[0]) for p in pics]
    out += [(v, bpt) for v in vols[:1] for bpt in (VOLUME_BPT[:1] if quick else VOLUME_BPT)]
    out += [(b, OTHER_BPT) for b in brdfs(data, quick)[:1]]
    return out + ([] if quick else [(p, bpt) for bpt in PHOTO_BPT[1:] for p in pics])


def markdown(results: list[dict[str, Any]], machine: str) -> str:
    lines = [
        "# Issue 17 item 2: candidates at equal bytes (model, u8)",
        "",
        f"Machine: {machine}. PSNR in dB at the budget; delta against the model's today.",
        "",
        "## Calibration (the model of today's format against the real encode)",
        "",
        "| dataset | bpt | real PSNR | model PSNR | offset dB | real bytes | model bytes "
        "| budget | dropped share |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for res in results:
        c = res["calibration"]
        lines.append(
            f"| {res['dataset']} | {res['bpt']} | {c['real_psnr']:.3f} | {c['model_psnr']:.3f} | "
            f"{c['offset_db']:+.4f} | {c['real_bytes']} | {c['model_bytes']} | {c['budget']} | "
            f"{c['dropped_share']:.3f} |"
        )
    lines += ["", "## Candidates", ""]
    names = [f"{r['dataset'].split('/')[-1]} {r['bpt']:g}" for r in results]
    lines.append("| candidate | variant | " + " | ".join(names) + " |")
    lines.append("|---|---|" + "---|" * len(names))
    keys: list[tuple[str, str]] = []
    for res in results:
        for r in res["rows"]:
            if (r["candidate"], r["variant"]) not in keys:
                keys.append((r["candidate"], r["variant"]))
    for cand, var in keys:
        cells = []
        for res in results:
            hit = [r for r in res["rows"] if r["candidate"] == cand and r["variant"] == var]
            if not hit or hit[0]["psnr"] is None:
                cells.append("-")
            elif cand == "today":
                cells.append(f"{hit[0]['psnr']:.2f}")
            else:
                cells.append(f"{hit[0]['psnr']:.2f} ({hit[0]['delta_db']:+.2f})")
        lines.append(f"| {cand} | {var} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Bytes per node level at the real threshold (child words: 2 bits per inner node)",
        "",
    ]
    for res in results:
        lines += [f"{res['dataset']} at {res['bpt']} bpt:", "",
                  "| level | nodes | full fraction | word bytes | coefficient bytes |",
                  "|---|---|---|---|---|"]  # fmt: skip
        for lv in res["levels"]:
            full = "-" if lv["full_fraction"] is None else f"{lv['full_fraction']:.3f}"
            lines.append(
                f"| {lv['level']} | {lv['nodes']} | {full} | {lv['word_bytes']:.0f} "
                f"| {lv['coeff_bytes']:.0f} |"
            )
        lines.append("")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m wavetex.bench.candidates", description=__doc__.split("\n")[0]
    )
    p.add_argument("--out", required=True)
    p.add_argument("--data", default=str(DEFAULT_DATA))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--only", default="", help="run only datasets whose name contains this")
    a = p.parse_args(argv)
    out = Path(a.out)
    data = Path(a.data)
    try:
        if not data.is_dir():
            raise InputError(f"no data folder {data}")
        out.mkdir(parents=True, exist_ok=True)
        results = []
        for item, bpt in items(data, a.quick):
            if a.only and a.only not in item.name:
                continue
            s = subject(item, bpt)
            results.append(measure(s, a.quick, lambda msg: print(msg, flush=True)))
            del s
            (out / "candidates.json").write_text(json.dumps(results, indent=1, default=float))
        machine = f"{platform.node()} ({platform.machine()}, {os.cpu_count()} cores, shared)"
        (out / "candidates.md").write_text(markdown(results, machine))
        print((out / "candidates.md").read_text())
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
