"""The encoder: data -> pyramid -> cut -> packed, quantized tree -> container.

``encode`` takes an array ``(*shape, C)`` (or a :class:`~wavetex.encoder.readers.Dataset`)
and returns an :class:`Encoded` whose error statistics were measured by decoding it with
the reference decoder, never predicted.

Selection modes (exactly one): ``lossless`` (nothing dropped, f32), ``threshold`` (in data
units, see :mod:`wavetex.encoder.selection`), ``target_ratio`` (source bytes / GPU bytes
at least this), ``target_psnr`` (dB, at least this after quantization, by measurement).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder import quantization
from wavetex.encoder.color import OPPONENT_WEIGHTS, to_opponent
from wavetex.encoder.container import (
    QUANT_DTYPE,
    QUANTS,
    BlobSpec,
    CoeffTexture,
    ColorTransform,
    Container,
    Kind,
    Manifest,
    Quant,
    base_texture_size,
    container_from_blobs,
    finalize_manifest,
    node_blob_spec,
    to_base_texture,
    write_container,
)
from wavetex.encoder.decoder import iter_bands
from wavetex.encoder.errors import InputError, TargetError
from wavetex.encoder.haar import MAX_CHANNELS, check_range, check_shape
from wavetex.encoder.metrics import describe_values, measure_error, metric_name, peak_from_range
from wavetex.encoder.nodata import fill_nodata, valid_mask
from wavetex.encoder.packing import Tree, pack_nibbles, pack_tree
from wavetex.encoder.selection import (
    Pyramid,
    Selector,
    build_pyramid,
    keep_threshold,
    mask_groups,
    measure_norms,
)
from wavetex.encoder.transform import IDENTITY, default_scale, forward
from wavetex.encoder.tree import Layout, children_words, plan_layout, word_range
from wavetex.encoder.vocabulary import DEFAULT_MAX_WIDTH

Progress = Callable[[float, str], None]

if TYPE_CHECKING:
    from wavetex.encoder.readers import Dataset
MAX_3D_TEXTURE = 2048  # GL_MAX_3D_TEXTURE_SIZE of common drivers (Mesa llvmpipe: 2048)


@dataclass(frozen=True, kw_only=True)
class EncodeOptions:
    """How to encode. Leave all targets unset for the default: a PSNR target per class of
    data (:data:`DEFAULT_PSNR`)."""

    lossless: bool = False
    threshold: float | None = None
    target_ratio: float | None = None
    target_psnr: float | None = None
    quant: Quant | Literal["auto"] = "auto"  # auto: u8 for integer sources, f16 for float
    base_levels: int | Literal["auto"] = "auto"
    color: ColorTransform | Literal["auto"] = "auto"  # auto: opponent for 3-4 channels, lossy
    max_width: int = DEFAULT_MAX_WIDTH
    nonfinite: float | None = None  # None: NaN/Inf are nodata; a number: replace them with it
    nodata: float | None = None  # samples equal to this (in every channel) carry no value
    # the value transform: auto is asinh for BRDFs and float images, none otherwise
    transform: Literal["auto", "none", "asinh"] = "auto"
    # format version 5: the finest node levels at 4 bits (u8 only; at most the node levels)
    fine_levels: int | Literal["auto"] = 0

    def mode(self) -> tuple[str, float]:
        given = {
            "threshold": self.threshold,
            "ratio": self.target_ratio,
            "psnr": self.target_psnr,
        }
        chosen = {k: v for k, v in given.items() if v is not None}
        if self.lossless:
            if chosen:
                raise InputError("lossless mode takes no threshold or target")
            return "lossless", 0.0
        if len(chosen) > 1:
            raise InputError("give at most one of threshold, target ratio, target PSNR")
        # no selection option: a PSNR target, the default of the data's class, which
        # _resolve sets (DEFAULT_PSNR; "array" stands in here)
        mode, value = next(iter(chosen.items()), ("psnr", DEFAULT_PSNR["array"]))
        if not math.isfinite(value) or value < 0 or (mode != "threshold" and value == 0):
            raise TargetError(f"{mode} target {value} is not a positive finite number")
        return mode, float(value)


# The default PSNR target (dB, in the metric of wavetex.encoder.metrics) of each class of
# data, chosen by measurement on ../shared/data: the numpy decode at the finest level and
# the source, both mapped by the dataset's default display (wavetex.encoder.display), SSIM
# (scikit-image) of the Rec.601 luma of the 8-bit pictures (3-D for volumes); the figures
# are SSIM (ratio). The target is the lowest whole dB that keeps every dataset of the
# class at SSIM >= 0.98 (README, "The command").
DEFAULT_PSNR: dict[str, float] = {
    # aerial JPEGs 2212/2168/2280: 44 dB 0.978/0.983/0.983, 45 dB 0.983/0.989/0.988 (4.0-4.2)
    "photo": 45.0,
    # SRTM N37W118, N36W116 (peak: valid range): 45 dB 0.959/0.964 (31-35), 50 dB
    # 0.985/0.986 (10.4-12.0), 55 dB 0.993
    "elevation": 50.0,
    # CT head uint16: 50 dB 0.955 (7.3), 55 dB 0.987 (2.4); MNI int16 and brainmask uint8
    # at 55 dB: 0.999/0.998 (8.6/9.5)
    "volume": 55.0,
    # EXR in the asinh domain, exposure to middle grey: Kerner 55 dB 0.979, 56 dB 0.982,
    # 57 dB 0.985 (4.6); GoldenGate 55 dB 0.986, 57 dB 0.990 (3.5); MtTamWest, Tree,
    # StillLife >= 0.998 from 55 dB (2.1-2.4 at 57)
    "hdr": 57.0,
    # MERL fits, brdf scene against the lossless render: see the README's table
    "brdf": 50.0,
    # no display to judge by: as elevation data
    "array": 50.0,
}
LOW_RATIO = 2.0  # below this the default target says so (stats "note", ``wavetex info``)


def default_class(kind: str, metric: str) -> str:
    """The class of :data:`DEFAULT_PSNR` a dataset belongs to: photographs (PSNR against
    the type maximum), HDR images (images coded in the log domain), BRDFs, volumes, other
    images (elevations, single-channel or integer data that does not span its type) and
    arrays."""
    if kind == "image":
        if metric == "psnr-type-max":
            return "photo"
        return "hdr" if metric == "psnr-log-domain" else "elevation"
    return kind if kind in ("brdf", "volume") else "array"


@dataclass(frozen=True)
class Encoded:
    """An encoded dataset: manifest and blobs, ready to write or to decode in memory."""

    manifest: Manifest
    blobs: dict[str, NDArray]

    def container(self) -> Container:
        return container_from_blobs(self.manifest, self.blobs)

    def write(self, path: str) -> None:
        write_container(path, self.manifest, self.blobs)


@dataclass(frozen=True, kw_only=True)
class _Meta:
    kind: Kind = "array"
    name: str = "array"
    axes: tuple[str, ...] = ()
    channel_names: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def named(
        cls,
        kind: Kind,
        name: str,
        dims: int,
        channels: int,
        axes: Sequence[str] | None,
        channel_names: Sequence[str] | None,
        extra: dict[str, Any],
    ) -> _Meta:
        """The manifest's names: the given axes and channel names, else a0.. and c0.."""
        return cls(
            kind=kind,
            name=name,
            axes=tuple(axes) if axes else tuple(f"a{i}" for i in range(dims)),
            channel_names=tuple(channel_names)
            if channel_names
            else tuple(f"c{i}" for i in range(channels)),
            extra=extra,
        )


def _prepare(
    data: NDArray, options: EncodeOptions
) -> tuple[NDArray, dict[str, Any], NDArray[np.bool_] | None]:
    """Validate ``data``: ``(source, notes, valid)``. The source stays in its dtype (bands
    are converted to float32 as the transform reads them); NaN/Inf are replaced by
    ``options.nonfinite`` when given, else they are nodata, as are samples equal to
    ``options.nodata``; ``valid`` ``(*shape,)`` marks the samples that count (None: all)."""
    if data.ndim < 2:
        raise InputError(f"array of shape {data.shape}: expected (*spatial, channels)")
    check_shape(data.shape[:-1])
    if not 1 <= data.shape[-1] <= MAX_CHANNELS:
        hint = (
            " (one channel of shape S is (*S, 1): pass data[..., None])" if data.ndim == 2 else ""
        )
        raise InputError(f"{data.shape[-1]} channels: wavetex takes 1 to {MAX_CHANNELS}{hint}")
    if not (np.issubdtype(data.dtype, np.number) or data.dtype == np.bool_):
        raise InputError(f"unsupported dtype {data.dtype}")
    if np.issubdtype(data.dtype, np.complexfloating):
        raise InputError("complex data is not supported")
    if options.nodata is not None and not math.isfinite(options.nodata):
        raise InputError(f"nodata {options.nodata} is not finite (NaN/Inf are nodata already)")
    notes: dict[str, Any] = {}
    values = data.astype(np.uint8) if data.dtype == np.bool_ else data
    if np.issubdtype(data.dtype, np.floating):
        # min and max are NaN or infinite exactly when a NaN or Inf is present, so the
        # full-size mask is only built for data that has them
        lo, hi = float(np.min(data)), float(np.max(data))
        if not (math.isfinite(lo) and math.isfinite(hi)) and options.nonfinite is not None:
            bad = ~np.isfinite(data)
            values = data.astype(np.float32)
            values[bad] = np.float32(options.nonfinite)
            notes["nonfinite_replaced"] = int(bad.sum())
    valid: NDArray[np.bool_] | None = None
    nonfinite = np.issubdtype(values.dtype, np.floating) and not bool(
        np.isfinite(np.min(values)) and np.isfinite(np.max(values))
    )
    if nonfinite or options.nodata is not None:
        valid = valid_mask(values, options.nodata)
        if valid.all():
            valid = None
    if valid is not None:
        notes["void_samples"] = int(valid.size - np.count_nonzero(valid))
        if values.shape[-1] == MAX_CHANNELS:
            raise InputError(
                f"{notes['void_samples']} void samples in {MAX_CHANNELS}-channel data: the "
                f"validity mask needs a channel of its own; drop a channel or fill the voids"
            )
    if np.issubdtype(values.dtype, np.floating):
        if valid is None:
            lo, hi = float(np.min(values)), float(np.max(values))
        elif valid.any():
            kept = values[valid]
            lo, hi = float(np.min(kept)), float(np.max(kept))
        else:
            lo = hi = 0.0
        check_range(lo, hi)  # also refuses float64 beyond float32's range
    return values, notes, valid


def _value_transform(
    options: EncodeOptions,
    kind: Kind,
    source: NDArray,
    source_dtype: np.dtype,
    valid: NDArray[np.bool_] | None,
) -> dict[str, Any]:
    """The manifest's ``transform``: asinh with the default scale for ``transform="asinh"``
    and, under ``"auto"``, for BRDFs and float images; none otherwise."""
    if transform_kind(options, kind, source_dtype) == "none":
        return dict(IDENTITY)
    return {"type": "asinh", "scale": default_scale(source, valid)}


def transform_kind(options: EncodeOptions, kind: Kind, source_dtype: np.dtype) -> str:
    """``none`` or ``asinh``: the option, or under ``"auto"`` asinh for BRDFs and float
    images."""
    chosen = options.transform
    if chosen == "auto":
        floating = np.issubdtype(source_dtype, np.floating)
        chosen = "asinh" if kind == "brdf" or (kind == "image" and floating) else "none"
    if chosen not in ("none", "asinh"):
        raise InputError(f"unknown transform {chosen!r}: use auto, none or asinh")
    return chosen


def resolve_quant(options: EncodeOptions, mode: str, dtype: np.dtype) -> Quant:
    """The quantization: the option, ``auto`` as u8 for integer data and f16 for float
    data; f32 when lossless."""
    quant = options.quant
    if quant == "auto":
        quant = "u8" if np.issubdtype(dtype, np.integer) or dtype == np.bool_ else "f16"
    if mode == "lossless":
        quant = "f32"
    for known in QUANTS:  # the Literal the option's text names
        if quant == known:
            return known
    raise InputError(f"unknown quantization {quant!r}: use f32, f16 or u8")


def resolve_color(options: EncodeOptions, mode: str, channels: int) -> ColorTransform:
    """The colour transform: the option, ``auto`` as opponent for 3-4 channels unless
    lossless."""
    color = options.color
    if color == "auto":
        return "opponent" if channels >= 3 and mode != "lossless" else "none"
    if color == "opponent" and channels < 3:
        raise InputError(
            f"the opponent color transform needs 3 or 4 channels, the data has {channels}"
        )
    return color


CHROMA_CUTS = (0, 1, 2, 3)  # how many finest levels may drop chroma detail


@dataclass(frozen=True, kw_only=True)
class _Plan:
    """A candidate encoding: base levels, chroma cut, threshold, and what it costs."""

    base_levels: int
    chroma_cut: int
    threshold: float
    gpu_bytes: int
    dropped: float  # predicted squared error, before quantization
    fine_levels: int = 0  # format version 5: the finest node levels at 4 bits


class _Planner:
    """Bytes and predicted error of each (base level, chroma cut, threshold), before packing."""

    def __init__(
        self,
        pyr: Pyramid,
        selectors: dict[int, Selector],
        options: EncodeOptions,
        color: str,
        source_bytes: int,
    ) -> None:
        self.pyr, self.selectors, self.options, self.color = pyr, selectors, options, color
        self.source_bytes = source_bytes

    def layout(self, b: int, cut: int, t: float) -> Layout:
        pyr = self.pyr
        roots = math.prod(pyr.level_shape(b)) if b < pyr.levels else 0
        groups = self.selectors[cut].groups(b, t)
        return plan_layout(pyr.dims, roots, groups, self.options.max_width)

    def bytes(self, b: int, cut: int, t: float, fine: int = 0) -> int:
        """GPU bytes of the plan; ``fine``: the finest node levels at half a byte per
        coefficient (format version 5, whole texture rows as the blobs hold them)."""
        layout = self.layout(b, cut, t)
        itemsize = np.dtype(QUANT_DTYPE[self.options.quant]).itemsize
        total = _base_bytes(self.pyr, b) + 8 * layout.children_width * -(
            -layout.children_words // layout.children_width
        )
        node_levels = len(layout.level_nodes)
        coarse = node_levels - fine
        start = layout.level_nodes[coarse][0] if fine else 0
        for _, comps, levels in texture_plan(self.pyr, self.color, node_levels, cut):
            rows = layout.nodes_through(min(levels, coarse))
            total += layout.width * layout.rows(rows) * comps * itemsize
            if levels > coarse:
                texels = -(-(layout.nodes_through(levels) - start) // 2)
                total += layout.width * max(-(-texels // layout.width), 1) * comps
        return total

    def quant_error(self, b: int, cut: int, t: float, fine: int) -> float:
        """Predicted squared error of quantizing the plan's node levels (the last ``fine``
        at 4 bits, the others at 8), for ``fine_levels`` auto: per level and coefficient,
        the rounding (and clipping) error of the stored nodes' values at the step the
        encoder would choose (:func:`quantization.fine_step`, or peak / 127), measured on a
        sample of them, times the channel's weight and the samples under a node (the
        energy of a detail is ``d**2 V``). Stored nodes: the children of the groups the
        threshold keeps (every root at the base level)."""
        pyr = self.pyr
        h, dims = pyr.levels, pyr.dims
        d = (1 << dims) - 1
        weights = (
            OPPONENT_WEIGHTS[: pyr.channels] if self.color == "opponent" else (1.0,) * pyr.channels
        )
        selector = self.selectors[cut]
        total = 0.0
        for level in range(b, h):
            details = pyr.details[level].reshape(-1, pyr.channels * d)
            if level == b:
                rows = np.arange(details.shape[0])
            else:
                parents = selector.key[level - 1] >= keep_threshold(t)
                parents &= selector.key[level - 1] > 0
                stored = parents
                for axis in range(dims):
                    stored = np.repeat(stored, 2, axis=axis)
                shape = pyr.level_shape(level)
                stored = stored[tuple(slice(0, s) for s in shape)]
                rows = np.flatnonzero(stored.reshape(-1))
            if rows.size == 0:
                continue
            sample = rows[:: -(-rows.size // AUTO_SAMPLE)]
            scale = rows.size / sample.size
            samples = float((1 << dims) ** (h - level))
            chroma_cut = level >= h - cut
            for k in range(details.shape[1]):
                channel = k // d
                if chroma_cut and self.color == "opponent" and channel in (1, 2):
                    continue  # not stored: in the dropped energy already
                x = details[sample, k]
                x = x[x != 0]
                if x.size == 0:
                    continue
                if level >= h - fine:
                    step, limit = quantization.fine_step(x), quantization.FINE_MAX
                else:
                    step, limit = float(np.abs(x).max()) / 127, 127
                if step <= 0:
                    continue
                q = np.clip(np.rint(x / np.float32(step)), -limit, limit) * np.float32(step)
                err = float(np.square(x - q, dtype=np.float64).sum())
                total += err * scale * weights[channel] * samples
        return total

    def plan(self, b: int, cut: int, t: float, fine: int = 0) -> _Plan:
        return _Plan(
            base_levels=b,
            chroma_cut=cut,
            threshold=t,
            gpu_bytes=self.bytes(b, cut, t, fine),
            dropped=self.selectors[cut].dropped(b, t),
            fine_levels=fine,
        )

    def thresholds(self, b: int, cut: int) -> NDArray[np.float64]:
        """Candidate thresholds, ascending: 0 (keep every non-zero group), each key, inf."""
        keys = self.selectors[cut].candidates.astype(np.float64)
        return np.concatenate([[0.0], keys, [np.inf]])

    def for_budget(self, b: int, cut: int, budget: float, fine: int = 0) -> float | None:
        """Smallest threshold whose bytes fit ``budget`` (bytes fall as T rises), or None."""
        cands = self.thresholds(b, cut)
        lo, hi = 0, cands.size - 1
        if self.bytes(b, cut, cands[hi], fine) > budget:
            return None
        while lo < hi:
            mid = (lo + hi) // 2
            if self.bytes(b, cut, cands[mid], fine) <= budget:
                hi = mid
            else:
                lo = mid + 1
        return float(cands[lo])

    def for_error(self, b: int, cut: int, allowed: float) -> float | None:
        """Largest threshold whose dropped energy stays within ``allowed``, or None."""
        sel = self.selectors[cut]
        cands = self.thresholds(b, cut)
        if sel.dropped(b, cands[0]) > allowed:
            return None
        lo, hi = 0, cands.size - 1
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if sel.dropped(b, cands[mid]) <= allowed:
                lo = mid
            else:
                hi = mid - 1
        return float(cands[lo])


def _choose(
    planner: _Planner, mode: str, value: float, allowed_sq: float, bases: list[int]
) -> _Plan:
    """The fewest bytes for threshold, lossless and PSNR targets (the deepest base within
    1% of the fewest, as it evaluates fastest); the least predicted error for a ratio."""
    option = planner.options.fine_levels
    if option == "auto":
        return _choose_fine(planner, mode, value, allowed_sq, bases)
    plans: list[_Plan] = []
    for b in bases:
        (fine,) = fine_for_base(option, planner.pyr.levels - b)
        for cut in planner.selectors:
            if cut > planner.pyr.levels - b:
                continue
            lost = planner.selectors[cut].lost_weight
            if mode in ("threshold", "lossless") and lost > 0 and lost >= value:
                continue  # a cut may only drop chroma that the threshold drops anyway
            if mode == "ratio":
                t = planner.for_budget(b, cut, planner.source_bytes / value, fine)
            elif mode == "psnr":
                t = planner.for_error(b, cut, allowed_sq)
            else:
                t = value
            if t is not None:
                plans.append(planner.plan(b, cut, t, fine))
    if not plans:
        if mode == "psnr":
            raise TargetError(f"PSNR {value:g} dB is not reachable with these options")
        best = min(planner.bytes(b, 0, math.inf) for b in bases)
        raise TargetError(
            f"ratio {value:g} is not reachable: the smallest tree is {best} bytes "
            f"(ratio {planner.source_bytes / best:.3g})"
        )
    if mode == "ratio":
        least = min(p.dropped for p in plans)
        near = [p for p in plans if p.dropped <= least * 1.0001 + 1e-30]
    else:
        fewest = min(p.gpu_bytes for p in plans)
        near = [p for p in plans if p.gpu_bytes <= fewest * 1.01]
    return max(near, key=lambda p: (p.base_levels, -p.chroma_cut))


AUTO_FINE = 2  # fine_levels auto chooses 0 .. AUTO_FINE fine levels
AUTO_SAMPLE = 1 << 16  # stored values per (level, k) the auto choice's error estimate reads
AUTO_ROUNDS = 3  # a PSNR target: rounds of (threshold for what the rounding leaves, rounding)


def _choose_fine(
    planner: _Planner, mode: str, value: float, allowed_sq: float, bases: list[int]
) -> _Plan:
    """``fine_levels`` auto: per count 0 .. :data:`AUTO_FINE`, the plan :func:`_choose`
    makes with it; then, for a ratio, the one of least predicted error (dropped plus
    :meth:`_Planner.quant_error`), for a PSNR target the fewest bytes once the predicted
    quantization error is taken from what may be dropped (:data:`AUTO_ROUNDS` rounds, as a
    lower threshold stores more nodes to round; then the search measures)."""
    counts = sorted({f for b in bases for f in fine_for_base("auto", planner.pyr.levels - b)})
    options = planner.options
    best: tuple[tuple[float, float], _Plan] | None = None
    try:
        for fine in counts:
            planner.options = replace(options, fine_levels=fine)
            try:
                plan = _choose(planner, mode, value, allowed_sq, bases)
            except TargetError:
                continue
            q_err = planner.quant_error(
                plan.base_levels, plan.chroma_cut, plan.threshold, plan.fine_levels
            )
            score: tuple[float, float]
            if mode == "psnr":
                # drop less by the predicted rounding; more stored nodes round more: a few
                # rounds toward the fixed point (any base and cut)
                for _ in range(AUTO_ROUNDS):
                    left = allowed_sq - q_err
                    if left <= 0:
                        break
                    try:
                        plan = _choose(planner, mode, value, left, bases)
                    except TargetError:
                        break
                    b, cut, t = plan.base_levels, plan.chroma_cut, plan.threshold
                    q_err = planner.quant_error(b, cut, t, plan.fine_levels)
                # predicted to miss the target: only when every count does
                misses = plan.dropped + q_err > allowed_sq * 1.02
                score = (float(misses), float(plan.gpu_bytes))
            else:
                score = (plan.dropped + q_err, 0.0)
            if best is None or score < best[0]:
                best = (score, plan)
    finally:
        planner.options = options
    if best is None:
        planner.options = replace(options, fine_levels=0)
        try:
            return _choose(planner, mode, value, allowed_sq, bases)  # its refusal
        finally:
            planner.options = options
    return best[1]


def fine_for_base(option: int | str, node_levels: int) -> list[int]:
    """The fine levels a plan with ``node_levels`` node levels may have: the option's count,
    at most the node levels (a deeper base leaves fewer); auto: 0 .. :data:`AUTO_FINE`."""
    if option == "auto":
        return sorted({min(f, node_levels) for f in range(AUTO_FINE + 1)})
    if not isinstance(option, int) or isinstance(option, bool):
        raise InputError(f"fine levels {option!r}: expected a count >= 0 or auto")
    return [min(option, node_levels)]


def check_fine_levels(options: EncodeOptions, quant: Quant, nodata: object) -> None:
    """Refuse fine levels (format version 5) that this encoder cannot write: they need
    u8 coefficients, and no validity mask (its 4-bit details could flip the mask)."""
    fine = options.fine_levels
    if fine == 0:
        return
    if fine == "auto":
        if options.threshold is not None or options.lossless:
            raise InputError("fine levels auto needs a target (ratio or PSNR), not a threshold")
    elif not isinstance(fine, int) or isinstance(fine, bool) or fine < 0:
        raise InputError(f"fine levels {fine!r}: expected a count >= 0 or auto")
    if quant != "u8":
        raise InputError(f"fine levels need --quant u8 (4-bit finest levels), not {quant}")
    if nodata is not None:
        raise InputError(
            "fine levels are not supported with nodata yet: the validity mask needs its"
            " 8-bit details; fill the voids or encode without --fine-levels"
        )


def texture_plan(
    pyr: Pyramid, color: str, node_levels: int, chroma_cut: int
) -> list[tuple[int, int, int]]:
    """Coefficient textures as (first coefficient, components, node levels): each channel
    class (full; opponent chroma, which stops ``chroma_cut`` levels early) packed in fours."""
    d = (1 << pyr.dims) - 1
    if color == "opponent":
        classes = [(0, d, node_levels), (d, 3 * d, max(node_levels - chroma_cut, 0))]
        if pyr.channels == 4:
            classes.append((3 * d, 4 * d, node_levels))
    else:
        classes = [(0, pyr.channels * d, node_levels)]
    return [
        (first, min(4, end - first), levels)
        for start, end, levels in classes
        for first in range(start, end, 4)
    ]


@dataclass(frozen=True, kw_only=True)
class _Resolved:
    """What the options mean for this data: the selection mode and its target, the
    quantization and color transform, the validated source ``(*shape, C)`` in its dtype,
    the samples that count (``valid`` ``(*shape,)``, None: all) and the value transform,
    the peak its PSNR is measured against and what that PSNR is (``metric``), the valid
    values' statistics (:func:`wavetex.encoder.metrics.describe_values`), and the default
    class whose PSNR is the target (None when the user gave a target)."""

    mode: str
    value: float
    quant: Quant
    color: ColorTransform
    source: NDArray
    source_dtype: np.dtype
    peak: float
    notes: dict[str, Any]
    metric: str = "psnr-valid-range"
    values: dict[str, Any] = field(default_factory=dict)
    default_class: str | None = None
    valid: NDArray[np.bool_] | None = None
    transform: dict[str, Any] | None = None
    nodata: dict[str, Any] | None = None  # the manifest's nodata (None: no void sample)


def _resolve(data: NDArray, options: EncodeOptions, kind: Kind = "array") -> _Resolved:
    """Step 1: resolve the "auto" options against ``data`` and validate it; without a
    selection option the target is the default PSNR of the data's class."""
    mode, value = options.mode()
    defaulted = mode == "psnr" and options.target_psnr is None
    quant = resolve_quant(options, mode, data.dtype)
    source, notes, valid = _prepare(data, options)
    channels = source.shape[-1]
    color = resolve_color(options, mode, channels)
    source_dtype = np.dtype(np.uint8) if data.dtype == np.bool_ else data.dtype
    transform = _value_transform(options, kind, source, source_dtype, valid)
    nodata = None if valid is None else {"value": options.nodata}
    values = describe_values(source, valid)
    lo, hi = values["range"]
    peak = peak_from_range(kind, source_dtype, lo, hi, transform)
    metric = metric_name(kind, source_dtype, hi, transform)
    cls = default_class(kind, metric) if defaulted else None
    if cls is not None:
        value = DEFAULT_PSNR[cls]
    return _Resolved(
        mode=mode,
        value=value,
        quant=quant,
        color=color,
        source=source,
        source_dtype=source_dtype,
        peak=peak,
        notes=notes,
        metric=metric,
        values=values,
        default_class=cls,
        valid=valid,
        transform=transform,
        nodata=nodata,
    )


def _coded(r: _Resolved) -> NDArray[np.float32] | None:
    """The values the pyramid transforms, in the encoding order of docs/format.md: the
    value transform, the color transform, the voids filled (pull-push), then the validity
    mask appended as the last channel; None where there is no transform and no void (the
    pyramid then converts bands of the source as it reads them, with no full copy)."""
    if r.transform is None or (r.transform["type"] == "none" and r.valid is None):
        return None
    values = r.source if r.valid is None else np.where(r.valid[..., None], r.source, 0)
    coded = forward(values, r.transform)
    if r.color == "opponent":
        coded = to_opponent(coded)
    if r.valid is None:
        return coded
    filled = fill_nodata(coded, r.valid)
    return np.concatenate([filled, r.valid[..., None].astype(np.float32)], axis=-1)


def _transform(r: _Resolved, report: Progress) -> tuple[Pyramid, dict[int, Selector]]:
    """Step 2: the wavelet pyramid and, per chroma cut, the selector that ranks its groups.

    With nodata the mask channel weighs nothing in the error, and every group holding a
    nonzero mask detail is kept whatever the threshold (``Selector``'s ``forced``), so the
    decoded mask at 0.5 is the source's validity exactly."""
    report(0.0, "transform")
    coded = _coded(r)

    def convert(band: NDArray) -> NDArray[np.float32]:
        band = band.astype(np.float32)
        return to_opponent(band) if r.color == "opponent" else band

    if coded is None:
        pyr = build_pyramid(r.source, convert, lambda f: report(0.35 * f, "transform"))
    else:
        pyr = build_pyramid(
            coded, lambda b: b.astype(np.float32), lambda f: report(0.35 * f, "transform")
        )
    channels = r.source.shape[-1]
    weights = OPPONENT_WEIGHTS[:channels] if r.color == "opponent" else (1.0,) * channels
    forced = None
    if r.nodata is not None:
        weights = (*weights, 0.0)
        forced = mask_groups(pyr, pyr.channels - 1)
    norms = measure_norms(pyr, weights, (1, 2) if r.color == "opponent" else ())
    cuts = CHROMA_CUTS if r.color == "opponent" else (0,)
    selectors = {
        cut: Selector(norms, pyr.dims, cut, forced=forced) for cut in cuts if cut <= pyr.levels
    }
    report(0.4, "select")
    return pyr, selectors


def _candidate_bases(pyr: Pyramid, options: EncodeOptions) -> list[int]:
    """The base level counts the search may choose from (all that fit, or the one given)."""
    if options.base_levels == "auto":
        return [b for b in range(pyr.levels + 1) if _base_fits(pyr, b, options.max_width)]
    b = int(options.base_levels)
    if not 0 <= b <= pyr.levels:
        raise InputError(f"base levels {b} outside 0..{pyr.levels} for shape {pyr.shape}")
    if not _base_fits(pyr, b, options.max_width):
        raise InputError(f"base level {b} of shape {pyr.shape} exceeds the texture size limit")
    return [b]


def _pack(
    pyr: Pyramid,
    selector: Selector,
    plan: _Plan,
    r: _Resolved,
    meta: _Meta,
    max_width: int,
) -> tuple[Manifest, dict[str, NDArray]]:
    """Step 4: pack the plan's tree, quantize it and lay its blobs out as textures."""
    tree = pack_tree(pyr, selector, plan.base_levels, plan.threshold, max_width)
    return _assemble(
        pyr,
        tree,
        plan,
        r.quant,
        r.color,
        meta=meta,
        source_dtype=r.source_dtype,
        transform=r.transform,
        nodata=r.nodata,
        selection=selection_record(r, plan),
    )


def selection_record(r: _Resolved, plan: _Plan) -> dict[str, Any]:
    """The manifest's ``selection``: the mode, its target, the plan's chroma cut and
    threshold (null: no group below the base is stored)."""
    return {
        "mode": r.mode,
        "target": r.value,
        "chroma_cut": plan.chroma_cut,
        "threshold": plan.threshold if math.isfinite(plan.threshold) else None,
    }


def _search(
    r: _Resolved,
    planner: _Planner,
    bases: list[int],
    meta: _Meta,
    max_width: int,
    report: Progress,
    pack: Callable[[_Plan], tuple[Manifest, dict[str, NDArray]]] | None = None,
    measure: Callable[[Container], dict[str, Any]] | None = None,
) -> tuple[_Plan, Manifest, dict[str, NDArray], dict[str, Any]]:
    """Steps 3 to 5: choose a plan, pack it and measure it by decoding; for a PSNR target,
    again with less dropped while quantization pushed the measured PSNR below it.

    ``pack``: plan -> manifest and blobs, when the planner's pyramid holds only the top of
    the tree (:mod:`wavetex.encoder.tiled`); ``measure``: container -> the errors of
    :func:`~wavetex.encoder.metrics.measure_error` (default: over ``r.source`` in bands)."""
    pyr, selectors = planner.pyr, planner.selectors
    samples = r.values.get("valid_samples", math.prod(r.source.shape[:-1])) * r.source.shape[-1]
    target_sq = (r.peak / 10 ** (r.value / 20)) ** 2 * samples if r.mode == "psnr" else 0.0
    allowed = target_sq
    blobs: dict[str, NDArray] = {}
    for attempt in range(8):
        plan = _choose(planner, r.mode, r.value, allowed, bases)
        if planner.options.fine_levels == "auto":  # chosen once: the search measures it
            planner.options = replace(planner.options, fine_levels=plan.fine_levels)
        report(0.5, "pack")
        blobs = {}  # the last attempt's container, freed before the next is packed
        if pack is not None:
            manifest, blobs = pack(plan)
        else:
            manifest, blobs = _pack(pyr, selectors[plan.chroma_cut], plan, r, meta, max_width)
        report(0.7, "measure")
        if r.mode != "psnr" and pack is None:  # no second attempt: free the transform
            pyr.details.clear()
            pyr.averages.clear()
            selectors.clear()
        if measure is not None:
            stats = measure(container_from_blobs(manifest, blobs))
        else:
            stats = measure_error(
                r.source,
                iter_bands(container_from_blobs(manifest, blobs)),
                r.peak,
                valid=r.valid,
                transform=r.transform,
                metric=r.metric,
            )
        step = next_attempt(r, plan, stats, bases, samples, target_sq, attempt)
        if step is None:
            break
        bases, allowed = step
        if not bases:
            break
    check_reached(r, stats)
    return plan, manifest, blobs, stats


def next_attempt(
    r: _Resolved,
    plan: _Plan,
    stats: dict[str, Any],
    bases: list[int],
    samples: float,
    target_sq: float,
    attempt: int,
) -> tuple[list[int], float] | None:
    """After attempt ``attempt`` of a search: None when it is the last (not a PSNR target,
    or the target reached), else the bases and the dropped energy allowed for the next.
    Quantization added error on top of what was dropped: drop less, by measurement; when
    nothing is dropped any more, only a deeper (float32) base can help (no bases left:
    give up). The one rule of :func:`_search` and the tiled encoder's search."""
    if r.mode != "psnr" or stats["psnr"] is None or stats["psnr"] >= r.value:
        return None
    if plan.dropped == 0.0:
        return [b for b in bases if b > plan.base_levels], target_sq
    # in the coded domain, where the pyramid and its dropped energy are
    coded_rms = stats.get("coded_rms", stats["rms"])
    quant_sq = max(coded_rms**2 * samples - plan.dropped, 0.0)
    return bases, (max((target_sq - quant_sq) * 0.97, 0.0) if attempt < 4 else 0.0)


def check_reached(r: _Resolved, stats: dict[str, Any]) -> None:
    """A :class:`TargetError` where a search ended below its PSNR target."""
    if r.mode == "psnr" and stats["psnr"] is not None and stats["psnr"] < r.value:
        raise TargetError(
            f"PSNR {r.value:g} dB is not reachable with --quant {r.quant} "
            f"(best {stats['psnr']:.2f} dB): use f16 or f32, or more base levels"
        )


def _size_stats(
    blobs: dict[str, NDArray], plan: _Plan, r: _Resolved, source_bytes: int
) -> dict[str, Any]:
    """The statistics of the result's size and of the source's valid values, beside the
    measured errors; a default target whose ratio is below :data:`LOW_RATIO` says so."""
    gpu = sum(int(a.nbytes) for a in blobs.values())
    source = r.source
    stats: dict[str, Any] = {
        "gpu_bytes": gpu,
        "source_bytes": source_bytes,
        "ratio": source_bytes / gpu,
        "bits_per_texel": 8 * gpu / math.prod(source.shape[:-1]),
        # the cut alone, before quantization (in the coded domain with a value transform)
        "predicted_rms": math.sqrt(plan.dropped / math.prod(source.shape)),
        **r.values,
    }
    if r.default_class is not None:
        stats["default_target"] = {"class": r.default_class, "psnr": r.value}
        if stats["ratio"] < LOW_RATIO:
            stats["note"] = (
                f"the default target for {r.default_class} data ({r.value:g} dB) compresses "
                f"this dataset only {stats['ratio']:.2g}x; a lower --target-psnr or a "
                "--target-ratio trades accuracy for size"
            )
    return stats


def one_blas_thread() -> Any:
    """numpy's BLAS on one thread meanwhile (threadpoolctl; restored after): the colour
    transforms are ``(n, 3) @ (3, 3)`` products, which BLAS's own threads, spinning on the
    cores the encoder's threads (or other work) use, made up to 15 times slower on this
    2-core machine; each output is one row's sum, so the bits do not depend on it."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def encode(
    data: NDArray,
    options: EncodeOptions | None = None,
    *,
    kind: Kind = "array",
    name: str = "array",
    axes: tuple[str, ...] | None = None,
    channel_names: tuple[str, ...] | None = None,
    extra: dict[str, Any] | None = None,
    progress: Progress | None = None,
) -> Encoded:
    """Encode ``data`` ``(*shape, C)`` (any numeric dtype; channels last, C in 1..4).

    The steps: resolve the options against the data (:func:`_resolve`), transform
    (:func:`_transform`), search for the plan that meets the target (:func:`_search`:
    choose, pack and quantize (:func:`_pack`), measure by decoding), then the size
    statistics."""
    started = time.perf_counter()
    options = options or EncodeOptions()
    report = progress or (lambda fraction, stage: None)
    with one_blas_thread():
        r = _resolve(data, options, kind)
        check_fine_levels(options, r.quant, r.nodata)
        dims, channels = r.source.ndim - 1, r.source.shape[-1]
        pyr, selectors = _transform(r, report)
        source_bytes = r.source.size * r.source_dtype.itemsize
        planner = _Planner(pyr, selectors, replace(options, quant=r.quant), r.color, source_bytes)
        bases = _candidate_bases(pyr, options)
        meta = _Meta.named(
            kind, name, dims, channels, axes, channel_names, {**(extra or {}), **r.notes}
        )
        plan, manifest, blobs, stats = _search(r, planner, bases, meta, options.max_width, report)
    stats.update(_size_stats(blobs, plan, r, source_bytes))
    stats["encode_seconds"] = time.perf_counter() - started
    manifest, _ = finalize_manifest(replace(manifest, stats=stats), blobs)
    report(1.0, "done")
    return Encoded(manifest, blobs)


def encode_dataset(
    ds: Dataset, options: EncodeOptions | None = None, progress: Progress | None = None
) -> Encoded:
    """:func:`encode` a :class:`~wavetex.encoder.readers.Dataset` with its metadata; the
    dataset's ``nodata`` (SRTM voids) applies unless ``options`` give one."""
    options = options or EncodeOptions()
    if options.nodata is None and ds.nodata is not None:
        options = replace(options, nodata=ds.nodata)
    return encode(
        ds.data,
        options,
        kind=ds.kind,
        name=ds.name,
        axes=ds.axes,
        channel_names=ds.channel_names,
        extra=ds.extra,
        progress=progress,
    )


def _base_bytes(pyr: Pyramid, base_levels: int) -> int:
    return 4 * pyr.channels * sum(math.prod(pyr.level_shape(lv)) for lv in range(base_levels + 1))


def _base_fits(pyr: Pyramid, base_levels: int, max_width: int) -> bool:
    w, h, d = base_texture_size(pyr.level_shape(base_levels))
    limit = min(max_width, MAX_3D_TEXTURE) if pyr.dims == 3 else max_width
    return max(w, h, d) <= limit


def _assemble(
    pyr: Pyramid,
    tree: Tree,
    plan: _Plan,
    quant: Quant,
    color: ColorTransform,
    *,
    meta: _Meta,
    source_dtype: np.dtype,
    selection: dict[str, Any],
    transform: dict[str, Any] | None = None,
    nodata: dict[str, Any] | None = None,
) -> tuple[Manifest, dict[str, NDArray]]:
    """Quantize the packed tree and lay every blob out as its texture (with ``nodata``,
    the pyramid's last channel is the validity mask, named "valid")."""
    layout = tree.layout
    w = layout.width
    textures = texture_plan(pyr, color, len(layout.level_nodes), plan.chroma_cut)
    coeffs = tree.coeffs
    for first, comps, levels in textures:  # nothing beyond a texture's levels is kept
        coeffs[layout.nodes_through(levels) :, first : first + comps] = 0
    node_levels = len(layout.level_nodes)
    fine = plan.fine_levels
    coarse = node_levels - fine
    stored, scales = quantization.quantize(coeffs, layout.level_nodes, quant, fine)
    fine_start = layout.level_nodes[coarse][0] if fine else layout.node_count
    blobs: dict[str, NDArray] = {}
    specs: dict[str, BlobSpec] = {}

    base_parts = [to_base_texture(pyr.average(lv)) for lv in range(plan.base_levels + 1)]
    offsets = np.cumsum([0] + [p.nbytes for p in base_parts])
    blobs["base"] = np.concatenate([p.reshape(-1) for p in base_parts]).astype("<f4")
    bw, bh, bd = base_texture_size(pyr.level_shape(plan.base_levels))
    specs["base"] = _spec(
        dtype="<f4",
        components=pyr.channels,
        width=bw,
        height=bh,
        depth=bd,
        gl_internal_format=("R32F", "RG32F", "RGB32F", "RGBA32F")[pyr.channels - 1],
        level_ranges=tuple(zip(map(int, offsets[:-1]), map(int, offsets[1:]), strict=True)),
    )

    cw = layout.children_width
    words = np.zeros((cw * -(-layout.children_words // cw), 2), "<u4")
    words[: layout.children_words] = children_words(tree.has_children, layout.children_words)
    blobs["children"] = words.reshape(-1, cw, 2)
    inner_levels = layout.level_nodes[:-1]
    specs["children"] = _spec(
        **node_blob_spec(blobs["children"], [word_range(r) for r in inner_levels])
    )

    coeff_textures = []
    fine_parts: list[tuple[CoeffTexture, NDArray[np.uint8], list[tuple[int, int]]]] = []
    for t, (first, comps, class_levels) in enumerate(textures):
        levels = min(class_levels, coarse)  # version 5: the fine levels are in fine blobs
        rows = layout.nodes_through(levels)
        tex = np.zeros((w * layout.rows(rows), comps), stored.dtype.newbyteorder("<"))
        tex[:rows] = stored[:rows, first : first + comps]
        name = f"coeffs{t}"
        blobs[name] = tex.reshape(-1, w, comps)
        specs[name] = _spec(**node_blob_spec(blobs[name], layout.level_nodes[:levels]))
        texture = CoeffTexture(blob=name, first=first, components=comps, levels=levels)
        coeff_textures.append(texture)
        if class_levels > coarse:
            end = layout.nodes_through(class_levels)
            packed = pack_nibbles(stored[fine_start:end, first : first + comps], w)
            ranges = [(0, 0)] * coarse + [
                (max(a - fine_start, 0) >> 1, -(-(b - fine_start) // 2))
                for a, b in layout.level_nodes[coarse:class_levels]
            ]
            f = CoeffTexture(
                blob=f"fine{len(fine_parts)}",
                first=first,
                components=comps,
                levels=class_levels - coarse,
            )
            fine_parts.append((f, packed, ranges))
    for f, packed, ranges in fine_parts:
        blobs[f.blob] = packed
        specs[f.blob] = _spec(**node_blob_spec(packed, ranges))

    manifest = Manifest(
        kind=meta.kind,
        name=meta.name,
        shape=pyr.shape,
        channels=pyr.channels,
        axes=meta.axes,
        channel_names=(*meta.channel_names, "valid") if nodata is not None else meta.channel_names,
        source_dtype=np.dtype(source_dtype).name,
        levels=pyr.levels,
        base_levels=plan.base_levels,
        quant=quant,
        texture_width=w,
        node_count=layout.node_count,
        inner_node_count=layout.inner_node_count,
        level_nodes=layout.level_nodes,
        scales=tuple(tuple(float(v) for v in row) for row in scales),
        coeff_textures=tuple(coeff_textures),
        color_transform=color,
        blobs=specs,
        transform=dict(transform or IDENTITY),
        nodata=nodata,
        selection=selection,
        extra=meta.extra,
        fine_levels=fine,
        fine_textures=tuple(f for f, _, _ in fine_parts),
    )
    return manifest, blobs


def _spec(**fields: Any) -> BlobSpec:
    return BlobSpec(offset=0, nbytes=0, sha256="", **fields)
