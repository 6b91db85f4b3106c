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
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder import quantization
from wavetex.encoder.container import (
    QUANT_DTYPE,
    BlobSpec,
    Container,
    Manifest,
    base_texture_size,
    container_from_blobs,
    finalize_manifest,
    node_blob_spec,
    to_base_texture,
    write_container,
)
from wavetex.encoder.decoder import decode
from wavetex.encoder.errors import InputError, NonFiniteError, TargetError
from wavetex.encoder.haar import MAX_CHANNELS, check_shape
from wavetex.encoder.metrics import measure_error, peak_value
from wavetex.encoder.quantization import Quant
from wavetex.encoder.selection import Pyramid, Selector, build_pyramid, measure_significance
from wavetex.encoder.tree import DEFAULT_MAX_WIDTH, Layout, pack_tree, plan_layout

Progress = Callable[[float, str], None]
MAX_3D_TEXTURE = 2048  # GL_MAX_3D_TEXTURE_SIZE of common drivers (Mesa llvmpipe: 2048)


@dataclass(frozen=True, kw_only=True)
class EncodeOptions:
    """How to encode. Leave all targets unset for the default, ``target_psnr=40``."""

    lossless: bool = False
    threshold: float | None = None
    target_ratio: float | None = None
    target_psnr: float | None = None
    quant: Quant = "f16"
    base_levels: int | Literal["auto"] = "auto"
    max_width: int = DEFAULT_MAX_WIDTH
    nonfinite: float | None = None  # None: refuse NaN/Inf; a number: replace them with it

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
        mode, value = next(iter(chosen.items()), ("psnr", 40.0))
        if not math.isfinite(value) or value < 0 or (mode != "threshold" and value == 0):
            raise TargetError(f"{mode} target {value} is not a positive finite number")
        return mode, float(value)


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
    kind: str = "array"
    name: str = "array"
    axes: tuple[str, ...] = ()
    channel_names: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)


def _prepare(data: NDArray, options: EncodeOptions) -> tuple[NDArray[np.float32], dict[str, Any]]:
    """Validate ``data`` and convert it to float32, refusing or replacing NaN/Inf."""
    if data.ndim < 2:
        raise InputError(f"array of shape {data.shape}: expected (*spatial, channels)")
    check_shape(data.shape[:-1])
    if not 1 <= data.shape[-1] <= MAX_CHANNELS:
        raise InputError(f"{data.shape[-1]} channels: wavetex takes 1 to {MAX_CHANNELS}")
    if not (np.issubdtype(data.dtype, np.number) or data.dtype == np.bool_):
        raise InputError(f"unsupported dtype {data.dtype}")
    if np.issubdtype(data.dtype, np.complexfloating):
        raise InputError("complex data is not supported")
    notes: dict[str, Any] = {}
    values = np.asarray(data, dtype=np.float32)
    if np.issubdtype(data.dtype, np.floating):
        big = np.abs(data[np.isfinite(data)]) > np.finfo(np.float32).max
        if big.any():
            raise InputError(f"{int(big.sum())} values exceed the float32 range")
        bad = ~np.isfinite(values)
        count = int(bad.sum())
        if count:
            if options.nonfinite is None:
                *first, channel = (int(i) for i in np.argwhere(bad)[0])
                raise NonFiniteError(
                    f"{count} NaN/Inf values, the first at index {tuple(first)} channel "
                    f"{channel}; "
                    "replace them with --nonfinite VALUE"
                )
            values = values.copy() if values is data else values
            values[bad] = np.float32(options.nonfinite)
            notes["nonfinite_replaced"] = count
    return np.ascontiguousarray(values), notes


def _base_bytes(pyr: Pyramid, base_levels: int) -> int:
    return 4 * pyr.channels * sum(math.prod(pyr.level_shape(lv)) for lv in range(base_levels + 1))


def _gpu_bytes(layout: Layout, base: int, quant: Quant) -> int:
    itemsize = np.dtype(QUANT_DTYPE[quant]).itemsize
    w = layout.width
    return base + 4 * w * layout.index_height + w * layout.height * layout.coefficients * itemsize


def _base_fits(pyr: Pyramid, base_levels: int, max_width: int) -> bool:
    w, h, d = base_texture_size(pyr.level_shape(base_levels))
    limit = min(max_width, MAX_3D_TEXTURE) if pyr.dims == 3 else max_width
    return max(w, h, d) <= limit


class _Planner:
    """Bytes and predicted error of each (base level, threshold), before packing."""

    def __init__(
        self, pyr: Pyramid, selector: Selector, options: EncodeOptions, source_bytes: int
    ) -> None:
        self.pyr, self.selector, self.options = pyr, selector, options
        self.source_bytes = source_bytes
        self.k = ((1 << pyr.dims) - 1) * pyr.channels

    def bytes(self, b: int, t: float) -> int:
        pyr = self.pyr
        roots = math.prod(pyr.level_shape(b)) if b < pyr.levels else 0
        groups = self.selector.groups(b, t)
        layout = plan_layout(pyr.dims, self.k, roots, groups, self.options.max_width)
        return _gpu_bytes(layout, _base_bytes(pyr, b), self.options.quant)

    def thresholds(self, b: int) -> NDArray[np.float64]:
        """Candidate thresholds, ascending: 0 (keep every non-zero group), each key, inf."""
        keys = self.selector.candidates(b).astype(np.float64)
        return np.concatenate([[0.0], keys, [np.inf]])

    def for_budget(self, b: int, budget: float) -> float | None:
        """Smallest threshold whose bytes fit ``budget`` (bytes fall as T rises), or None."""
        cands = self.thresholds(b)
        lo, hi = 0, cands.size - 1
        if self.bytes(b, cands[hi]) > budget:
            return None
        while lo < hi:
            mid = (lo + hi) // 2
            if self.bytes(b, cands[mid]) <= budget:
                hi = mid
            else:
                lo = mid + 1
        return float(cands[lo])

    def for_error(self, b: int, allowed: float) -> float:
        """Largest threshold whose dropped energy stays within ``allowed`` (error rises with T)."""
        cands = self.thresholds(b)
        lo, hi = 0, cands.size - 1
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if self.selector.dropped(b, cands[mid]) <= allowed:
                lo = mid
            else:
                hi = mid - 1
        return float(cands[lo])


def _choose(
    planner: _Planner, mode: str, value: float, allowed_sq: float, candidates: list[int]
) -> tuple[int, float]:
    """Pick (base level, threshold): the fewest bytes for threshold/lossless/PSNR targets
    (the deepest base within 1% of the fewest, as it evaluates fastest), the least
    predicted error for a ratio target."""
    options: list[tuple[int, float, int, float]] = []
    for b in candidates:
        if mode == "ratio":
            t = planner.for_budget(b, planner.source_bytes / value)
            if t is None:
                continue
        elif mode == "psnr":
            t = planner.for_error(b, allowed_sq)
        else:
            t = value
        options.append((b, t, planner.bytes(b, t), planner.selector.dropped(b, t)))
    if not options:
        best = min(planner.bytes(b, math.inf) for b in candidates)
        raise TargetError(
            f"ratio {value:g} is not reachable: the smallest tree is {best} bytes "
            f"(ratio {planner.source_bytes / best:.3g})"
        )
    if mode == "ratio":
        least = min(o[3] for o in options)
        pick = max((o for o in options if o[3] <= least * 1.0001 + 1e-30), key=lambda o: o[0])
    else:
        fewest = min(o[2] for o in options)
        pick = max((o for o in options if o[2] <= fewest * 1.01), key=lambda o: o[0])
    return pick[0], pick[1]


def encode(
    data: NDArray,
    options: EncodeOptions | None = None,
    *,
    kind: str = "array",
    name: str = "array",
    axes: tuple[str, ...] | None = None,
    channel_names: tuple[str, ...] | None = None,
    extra: dict[str, Any] | None = None,
    progress: Progress | None = None,
) -> Encoded:
    """Encode ``data`` ``(*shape, C)`` (any numeric dtype; channels last, C in 1..4)."""
    started = time.perf_counter()
    options = options or EncodeOptions()
    mode, value = options.mode()
    quant: Quant = "f32" if mode == "lossless" else options.quant
    if quant not in quantization.QUANT_DTYPES:
        raise InputError(f"unknown quantization {quant!r}: use f32, f16 or u8")
    report = progress or (lambda fraction, stage: None)
    values, notes = _prepare(data, options)
    shape = values.shape[:-1]
    channels = values.shape[-1]
    dims = len(shape)
    source_dtype = np.dtype(np.uint8) if data.dtype == np.bool_ else data.dtype

    report(0.0, "transform")
    pyr = build_pyramid(values, lambda f: report(0.35 * f, "transform"))
    sig = measure_significance(pyr)
    selector = Selector(sig, pyr.levels)
    report(0.4, "select")
    opts = EncodeOptions(**{**options.__dict__, "quant": quant})
    planner = _Planner(pyr, selector, opts, values.size * source_dtype.itemsize)
    if options.base_levels == "auto":
        candidates = [b for b in range(pyr.levels + 1) if _base_fits(pyr, b, options.max_width)]
    else:
        b = int(options.base_levels)
        if not 0 <= b <= pyr.levels:
            raise InputError(f"base levels {b} outside 0..{pyr.levels} for shape {shape}")
        if not _base_fits(pyr, b, options.max_width):
            raise InputError(f"base level {b} of shape {shape} exceeds the texture size limit")
        candidates = [b]

    peak = peak_value(source_dtype, data if np.issubdtype(source_dtype, np.integer) else values)
    samples = values.size
    target_sq = 0.0
    if mode == "psnr":
        target_sq = (peak / 10 ** (value / 20)) ** 2 * samples
    allowed = target_sq
    for attempt in range(8):
        base_levels, threshold = _choose(planner, mode, value, allowed, candidates)
        report(0.5, "pack")
        tree = pack_tree(pyr, sig, base_levels, threshold, options.max_width)
        manifest, blobs = _assemble(
            pyr,
            tree,
            base_levels,
            quant,
            meta=_Meta(
                kind=kind,
                name=name,
                axes=tuple(axes) if axes else tuple(f"a{i}" for i in range(dims)),
                channel_names=tuple(channel_names)
                if channel_names
                else tuple(f"c{i}" for i in range(channels)),
                extra={**(extra or {}), **notes},
            ),
            source_dtype=source_dtype,
            # threshold null: no group below the base is stored
            selection={
                "mode": mode,
                "target": value,
                "threshold": threshold if math.isfinite(threshold) else None,
            },
        )
        report(0.7, "measure")
        decoded = decode(container_from_blobs(manifest, blobs))
        stats = measure_error(values, decoded, peak)
        if mode != "psnr" or stats["psnr"] is None or stats["psnr"] >= value:
            break
        # Quantization added error on top of what was dropped: drop less, by measurement;
        # when nothing is dropped any more, only a deeper (float32) base can help.
        dropped = selector.dropped(base_levels, threshold)
        if dropped == 0.0:
            candidates = [b for b in candidates if b > base_levels]
            allowed = target_sq
        else:
            quant_sq = max(stats["rms"] ** 2 * samples - dropped, 0.0)
            allowed = max((target_sq - quant_sq) * 0.97, 0.0) if attempt < 4 else 0.0
        if not candidates:
            break
    if mode == "psnr" and stats["psnr"] is not None and stats["psnr"] < value:
        raise TargetError(
            f"PSNR {value:g} dB is not reachable with --quant {quant} "
            f"(best {stats['psnr']:.2f} dB): use f16 or f32, or more base levels"
        )
    predicted = selector.dropped(base_levels, threshold) / samples
    gpu = sum(int(a.nbytes) for a in blobs.values())
    source_bytes = planner.source_bytes
    stats.update(
        gpu_bytes=gpu,
        source_bytes=source_bytes,
        ratio=source_bytes / gpu,
        bits_per_texel=8 * gpu / math.prod(shape),
        predicted_rms=math.sqrt(predicted),  # what the cut dropped, before quantization
        encode_seconds=time.perf_counter() - started,
    )
    manifest, _ = finalize_manifest(Manifest(**{**manifest.__dict__, "stats": stats}), blobs)
    report(1.0, "done")
    return Encoded(manifest, blobs)


def _assemble(
    pyr: Pyramid,
    tree: Any,
    base_levels: int,
    quant: Quant,
    *,
    meta: _Meta,
    source_dtype: np.dtype,
    selection: dict[str, Any],
) -> tuple[Manifest, dict[str, NDArray]]:
    """Quantize the packed tree and lay every blob out as its texture."""
    layout: Layout = tree.layout
    w, h, hi = layout.width, layout.height, layout.index_height
    stored, scales = quantization.quantize(tree.coeffs, layout.level_nodes, quant)
    blobs: dict[str, NDArray] = {}
    specs: dict[str, BlobSpec] = {}

    base_parts = [to_base_texture(pyr.averages[lv]) for lv in range(base_levels + 1)]
    offsets = np.cumsum([0] + [p.nbytes for p in base_parts])
    blobs["base"] = np.concatenate([p.reshape(-1) for p in base_parts]).astype("<f4")
    bw, bh, bd = base_texture_size(pyr.level_shape(base_levels))
    specs["base"] = _spec(
        dtype="<f4",
        components=pyr.channels,
        width=bw,
        height=bh,
        depth=bd,
        gl_internal_format=("R32F", "RG32F", "RGB32F", "RGBA32F")[pyr.channels - 1],
        level_ranges=tuple(
            (int(a), int(b)) for a, b in zip(offsets[:-1], offsets[1:], strict=True)
        ),
    )

    index = np.zeros(w * hi, "<u4")
    index[: tree.pointer.size] = tree.pointer
    blobs["index"] = index.reshape(hi, w, 1)
    specs["index"] = _spec(**node_blob_spec(blobs["index"], layout.level_nodes[:-1]))

    coeff_textures = []
    k = layout.coefficients
    for t, first in enumerate(range(0, k, 4)):
        comps = min(4, k - first)
        tex = np.zeros((w * h, comps), stored.dtype.newbyteorder("<"))
        tex[: layout.node_count] = stored[:, first : first + comps]
        name = f"coeffs{t}"
        blobs[name] = tex.reshape(h, w, comps)
        specs[name] = _spec(**node_blob_spec(blobs[name], layout.level_nodes))
        coeff_textures.append((name, first, comps))

    manifest = Manifest(
        kind=meta.kind,
        name=meta.name,
        shape=pyr.shape,
        channels=pyr.channels,
        axes=meta.axes,
        channel_names=meta.channel_names,
        source_dtype=np.dtype(source_dtype).name,
        levels=pyr.levels,
        base_levels=base_levels,
        quant=quant,
        texture_width=w,
        node_count=layout.node_count,
        inner_node_count=layout.inner_node_count,
        level_nodes=layout.level_nodes,
        scales=tuple(tuple(float(v) for v in row) for row in scales),
        coeff_textures=tuple(coeff_textures),
        blobs=specs,
        selection=selection,
        extra=meta.extra,
    )
    return manifest, blobs


def _spec(**fields: Any) -> BlobSpec:
    return BlobSpec(offset=0, nbytes=0, sha256="", **fields)
