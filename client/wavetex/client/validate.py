"""Cross-check the decoders of a container against a float64 walk and the error budget.

``wavetex validate FILE.wct [--points N] [--level L] [--filter F] [--render]`` samples N
random points with the numpy decoder, the ONNX decoder and (``--render``) the GLSL sampler
through a quad render, evaluates the same walk in float64 (:func:`reference_sample`, written
here from ``docs/format.md``), prints the max and mean absolute and relative difference of
every pair and against float64, and exits 1 when a decoder leaves the documented bound of
``docs/error_budget.md`` at any point (2 on a user error, one line on stderr).

The bound is per point and per channel (:attr:`Reference.bound`), accumulated along the
point's own walk: with ``u = 2**-24`` (float32 unit roundoff), ``Z = 2**n``,

    |err| <= 1.01 * (u * sum_levels [(Z-1) * (|v_l| + sum_j |d_j|) + q * sum_j |d_j|]
             + ops * 2**-126)

``v_l`` the partial sum before node level ``l``, ``d_j`` its dequantized coefficients,
``q`` = 1 for u8 (the dequantization product rounds), ``ops`` the float32 operations (an
absolute term for subnormals, flushed or not); then through linear weights and the color
inverse as in the budget. :func:`a_priori_bound` is the same with the maxima.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import product
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.container import Container, Manifest
from wavetex.encoder.errors import InputError

Filter = Literal["nearest", "linear"]
U32 = 2.0**-24  # float32 unit roundoff (eps32 / 2)
TINY = 2.0**-126  # smallest normal float32: what one flushed subnormal can lose
SAFETY = 1.01  # first-order bound: the neglected O(u^2) terms
OPPONENT_INVERSE = np.array([[1, 1, 0.5], [1, 0, -1], [1, -1, 0.5]], np.float64)


@dataclass(frozen=True)
class Reference:
    """A float64 walk: ``values`` and the per-point float32 error ``bound``, both ``(m, C)``;
    ``partial`` and ``coeff``: the largest |partial sum| and |coefficient| it met."""

    values: NDArray[np.float64]
    bound: NDArray[np.float64]
    partial: float
    coeff: float


class Float64Walk:
    """The walk of format.md in float64 over a container's blobs (dequantized exactly)."""

    def __init__(self, container: Container) -> None:
        self.c, self.m = container, container.manifest
        m = self.m
        self.scales = np.asarray(m.scales, np.float64).reshape(len(m.level_nodes), m.coefficients)
        self.textures = [
            (container.blob(name).reshape(-1, comps), first, comps, levels)
            for name, first, comps, levels in m.coeff_textures
        ]
        self.words = container.blob("children").reshape(-1, 2).astype(np.int64)
        self.base = [container.base_level(lv).astype(np.float64) for lv in range(m.base_levels + 1)]
        z = 1 << m.dims
        q = np.arange(z)[:, None] & np.arange(1, z)[None, :]
        self.signs = 1.0 - 2.0 * (np.bitwise_count(q) & 1)  # (Z, Z-1)

    def coefficients(self, node: NDArray[np.int64], lv: int) -> NDArray[np.float64]:
        """``(M, C, Z-1)`` float64 coefficients of ``node`` at node level ``b + lv``."""
        m = self.m
        out = np.zeros((node.size, m.coefficients), np.float64)
        for stored, first, comps, levels in self.textures:
            if lv < levels:
                out[:, first : first + comps] = stored[node].astype(np.float64)
        out *= self.scales[lv]
        return out.reshape(node.size, m.channels, (1 << m.dims) - 1)

    def texels(self, t: NDArray[np.int64], level: int) -> tuple[NDArray, NDArray, float, float]:
        """Values, bound, max |partial sum| and |coefficient| at texels ``(M, n)``."""
        m = self.m
        b, dims, z = m.base_levels, m.dims, 1 << m.dims
        if level <= b:
            v = self.base[level][tuple(t.T)]
            return v, np.zeros_like(v), float(np.abs(v).max(initial=0)), 0.0
        shift = level - b
        p = t >> shift
        value = self.base[b][tuple(p.T)]
        node = z + np.ravel_multi_index(tuple(p.T), m.level_shape(b))
        cond = np.zeros_like(value)
        partial, coeff = float(np.abs(value).max(initial=0)), 0.0
        first_group = m.level_nodes[1][0] if len(m.level_nodes) > 1 else 0
        rounds = 1.0 if m.quant == "u8" else 0.0
        for lv in range(shift):
            bits = (t >> (shift - 1 - lv)) & 1
            q = (bits << np.arange(dims - 1, -1, -1)).sum(axis=1)
            d = self.coefficients(node, lv)
            total = np.abs(d).sum(axis=2)
            cond += (z - 1) * (np.abs(value) + total) + rounds * total
            value = value + (d * self.signs[q][:, None, :]).sum(axis=2)
            partial = max(partial, float(np.abs(value).max(initial=0)))
            coeff = max(coeff, float(np.abs(d).max(initial=0)))
            if lv + 1 < shift:
                mask, rank = self.words[node >> 5].T
                bit = node & 31
                has = (mask >> bit) & 1
                below = np.bitwise_count(mask & ((1 << bit) - 1))
                node = has * (first_group + z * (rank + below)) + q
        ops = shift * 2 * z + 4
        return value, SAFETY * (U32 * cond + ops * TINY), partial, coeff


def reference_sample(
    container: Container | Float64Walk,
    points: NDArray[np.floating],
    level: int | None = None,
    filter: Filter = "nearest",
) -> Reference:
    """The float64 walk at normalized ``points`` ``(m, n)`` with its float32 error bound."""
    walk = container if isinstance(container, Float64Walk) else Float64Walk(container)
    m = walk.m
    level = m.levels if level is None else level
    pts = np.asarray(points, np.float64).reshape(-1, m.dims)
    size = np.array(m.level_shape(level), np.int64)
    t = pts * (np.array(m.shape, np.float64) / 2.0 ** (m.levels - level))
    if filter == "nearest":
        texels = np.clip(np.floor(t).astype(np.int64), 0, size - 1)
        values, bound, partial, coeff = walk.texels(texels, level)
    else:
        t = t - 0.5
        lo = np.floor(t)
        frac = t - lo
        values = np.zeros((pts.shape[0], m.channels))
        bound, mags, weighted = np.zeros_like(values), np.zeros_like(values), np.zeros_like(values)
        partial = coeff = 0.0
        for corner in product((0, 1), repeat=m.dims):
            c = np.array(corner)
            tap = np.clip(lo.astype(np.int64) + c, 0, size - 1)
            w = np.prod(np.where(c == 1, frac, 1 - frac), axis=1)[:, None]
            v, bd, pa, co = walk.texels(tap, level)
            values += w * v
            bound += w * bd
            mags += np.abs(v)
            weighted += w * np.abs(v)
            partial, coeff = max(partial, pa), max(coeff, co)
        z = 1 << m.dims
        # blend: Z roundings of the weighted sum; weights off by <= 3n u each (absolute)
        bound += SAFETY * U32 * (z * weighted + 3 * m.dims * mags)
    if m.color_transform == "opponent":
        inv = np.abs(OPPONENT_INVERSE)
        rgb = values[:, :3] @ OPPONENT_INVERSE.T
        extra = SAFETY * 2 * U32 * (np.abs(values[:, :3]) @ inv.T)
        bound = bound.copy()
        bound[:, :3] = bound[:, :3] @ inv.T + extra
        values = values.copy()
        values[:, :3] = rgb
    return Reference(values, bound, partial, coeff)


def a_priori_bound(
    m: Manifest, level: int, partial: float, coeff: float, filter: Filter = "nearest"
) -> float:
    """The budget's closed form: ``1.01 * u * s * (Z-1) * (V + (Z-1+q) * D)`` (times the
    filter and color factors) plus the subnormal term; ``V = partial``, ``D = coeff``."""
    z, s = 1 << m.dims, max(level - m.base_levels, 0)
    q = 1 if m.quant == "u8" else 0
    walk = SAFETY * (U32 * s * (z - 1) * (partial + (z - 1 + q) * coeff) + (s * 2 * z + 4) * TINY)
    if filter == "linear":
        walk += SAFETY * U32 * (z + 3 * m.dims * z) * partial
    if m.color_transform == "opponent":
        walk = 2.5 * walk + SAFETY * 2 * U32 * 2.5 * partial
    return walk


def differences(a: NDArray, b: NDArray) -> dict[str, float]:
    """Max and mean absolute and relative (to the larger magnitude) difference."""
    a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
    diff = np.abs(a64 - b64)
    scale = np.maximum(np.abs(a64), np.abs(b64))
    rel = np.divide(diff, scale, out=np.zeros_like(diff), where=scale > 0)
    return {
        "max_abs": float(diff.max(initial=0)),
        "mean_abs": float(diff.mean()) if diff.size else 0.0,
        "max_rel": float(rel.max(initial=0)),
        "mean_rel": float(rel.mean()) if rel.size else 0.0,
    }


@dataclass(frozen=True)
class Check:
    """Decoders' values at the same points and the float64 reference."""

    values: dict[str, NDArray[np.float32]]
    reference: Reference

    def worst(self, name: str) -> tuple[float, float]:
        """Worst |error| against float64 and the worst error / per-point bound."""
        err = np.abs(self.values[name].astype(np.float64) - self.reference.values)
        ratio = np.divide(
            err,
            self.reference.bound,
            out=np.where(err > 0, np.inf, 0.0),
            where=self.reference.bound > 0,
        )
        return float(err.max(initial=0)), float(ratio.max(initial=0))

    def passed(self, name: str) -> bool:
        return self.worst(name)[1] <= 1.0


def check_points(
    container: Container,
    points: NDArray,
    level: int | None = None,
    filter: Filter = "nearest",
    decoders: Sequence[str] = ("numpy", "onnx"),
) -> Check:
    """Sample ``points`` with each named decoder (``numpy``, ``onnx``) and in float64."""
    from wavetex.encoder.decoder import sample

    values: dict[str, NDArray[np.float32]] = {}
    if "numpy" in decoders:
        values["numpy"] = sample(container, points, level, filter)
    if "onnx" in decoders:
        from wavetex.encoder.onnx_decoder import OnnxDecoder

        values["onnx"] = OnnxDecoder(container).sample(points, level, filter)
    return Check(values, reference_sample(container, points, level, filter))


def render_size(shape: tuple[int, ...], cap: int = 512) -> tuple[int, int]:
    """A power-of-two (width, height), two pixels per texel up to ``cap``: every pixel
    centre's texel coordinate is then exact in float32."""
    w = min(cap, 1 << math.ceil(math.log2(2 * shape[-1])))
    return w, min(cap, 1 << math.ceil(math.log2(2 * shape[-2]))) if len(shape) > 1 else 1


def check_render(
    container: Container,
    level: int | None = None,
    filter: Filter = "nearest",
    leading: Sequence[float] | None = None,
    cap: int = 512,
) -> Check:
    """A quad render through GLSL (headless EGL) beside numpy, ONNX and float64 at its
    pixel centres (leading coordinates of 3D/4D default to 0.5), at most ``cap`` pixels
    per side (see :func:`render_size`)."""
    import wavetex.client  # noqa: F401  (selects EGL before any OpenGL import)
    from wavetex.client.context import GLUnavailable, HeadlessContext

    m = container.manifest
    lead = tuple(leading) if leading is not None else (0.5,) * max(m.dims - 2, 0)
    size = render_size(m.shape, cap)
    try:
        context = HeadlessContext()
    except (GLUnavailable, ModuleNotFoundError) as exc:
        raise InputError(f"--render needs an OpenGL (EGL) context: {exc}") from None
    with context:
        from wavetex.client.quad import QuadRenderer, pixel_points

        points = pixel_points(m.dims, size, lead).reshape(-1, m.dims)
        with QuadRenderer(container, filter) as renderer:
            glsl = renderer.render(size, level, lead).reshape(-1, m.channels)
    check = check_points(container, points, level, filter)
    return Check({**check.values, "glsl": glsl}, check.reference)


def report(check: Check, title: str) -> list[str]:
    """Lines: each pair of decoders and each against float64."""
    names = list(check.values)
    lines = [
        f"{title}: {check.reference.values.shape[0]} points",
        f"  {'pair':<18} "
        f"{'max abs':>10} {'mean abs':>10} {'max rel':>10} {'mean rel':>10}  err/bound",
    ]
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    rows = [(f"{a}-{b}", differences(check.values[a], check.values[b]), "") for a, b in pairs]
    for name in names:
        ratio = check.worst(name)[1]
        flag = f"{ratio:9.3g}" + ("" if ratio <= 1 else "  OVER THE BOUND")
        rows.append(
            (f"{name}-float64", differences(check.values[name], check.reference.values), flag)
        )
    for label, d, flag in rows:
        lines.append(
            f"  {label:<18} {d['max_abs']:10.3g} {d['mean_abs']:10.3g} "
            f"{d['max_rel']:10.3g} {d['mean_rel']:10.3g}  {flag}"
        )
    return lines


def validate_main(argv: Sequence[str]) -> int:
    """``wavetex validate FILE.wct [--points N] [--level L] [--filter F] [--render]``."""
    from wavetex.encoder.cli import run_command

    p = argparse.ArgumentParser(
        prog="wavetex validate", description="Cross-check the decoders against float64"
    )
    p.add_argument("file", type=Path)
    p.add_argument("--points", type=int, default=10000, help="random points (default 10000)")
    p.add_argument("--level", type=int, help="level to sample (default: finest)")
    p.add_argument("--filter", choices=["nearest", "linear"], default="nearest")
    p.add_argument("--render", action="store_true", help="also render the quad through GLSL")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    def body() -> int:
        if args.points < 1:
            raise InputError(f"--points {args.points}: need at least 1")
        container = Container.open(args.file)
        m = container.manifest
        if args.level is not None and not 0 <= args.level <= m.levels:
            raise InputError(f"--level {args.level} outside 0..{m.levels}")
        points = np.random.default_rng(args.seed).random((args.points, m.dims))
        checks = [("random points", check_points(container, points, args.level, args.filter))]
        if args.render:
            checks.append(("quad render", check_render(container, args.level, args.filter)))
        ok = True
        for title, check in checks:
            print("\n".join(report(check, f"{args.file} {title} ({args.filter})")))
            ok = ok and all(check.passed(name) for name in check.values)
        if not ok:
            print(
                "wavetex: error: a decoder exceeds the error bound of docs/error_budget.md",
                file=sys.stderr,
            )
        return 0 if ok else 1

    return run_command(body)
