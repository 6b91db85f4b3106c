"""``wavetex validate``: cross-check the decoders of a container against the float64 walk.

``wavetex validate FILE.wct [--points N] [--level L] [--filter F] [--render]`` samples N
random points with the numpy decoder, the ONNX decoder and (``--render``) the GLSL sampler
through a quad render (the nodata value put where its mask is below 0.5, as the numpy and
ONNX decoders return it), evaluates the same walk in float64
(:func:`wavetex.check.reference.reference_sample`, written from ``docs/format.md``), prints
the max and mean absolute and relative difference of every pair and against float64, and
exits 1 when a decoder leaves the documented bound of ``docs/error_budget.md`` at any point
(2 on a user error, one line on stderr).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from wavetex.check.reference import Reference, reference_sample
from wavetex.encoder.container import Container
from wavetex.encoder.errors import InputError
from wavetex.encoder.vocabulary import Filter


def _abs_error(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """``|a - b|`` in float64, 0 where both are NaN (nodata decoded as NaN) or equal, inf
    where only one is NaN."""
    a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
    with np.errstate(invalid="ignore"):
        diff = np.abs(a64 - b64)
    nan_a, nan_b = np.isnan(a64), np.isnan(b64)
    diff[nan_a & nan_b] = 0.0
    diff[nan_a ^ nan_b] = np.inf
    diff[a64 == b64] = 0.0  # equal infinities
    return diff


def differences(a: NDArray, b: NDArray) -> dict[str, float]:
    """Max and mean absolute and relative (to the larger magnitude) difference (NaN equals
    NaN: a void decoded alike)."""
    a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
    diff = _abs_error(a64, b64)
    a64, b64 = np.nan_to_num(a64), np.nan_to_num(b64)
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
        """Worst |error| against float64 and the worst error / per-point bound (a void point
        must decode to the nodata value exactly; an ambiguous one, either way)."""
        err = self.error(name)
        ratio = np.divide(
            err,
            self.reference.bound,
            out=np.where(err > 0, np.inf, 0.0),
            where=self.reference.bound > 0,
        )
        return float(err.max(initial=0)), float(ratio.max(initial=0))

    def error(self, a: str, b: str = "float64") -> NDArray[np.float64]:
        """``|a - b|`` per point and channel between two decoders (or one and the float64
        walk): NaN equals NaN, a NaN against a value is infinite, ambiguous points are 0."""
        values: dict[str, NDArray] = {**self.values, "float64": self.reference.values}
        err = _abs_error(values[a], values[b])
        if self.reference.ambiguous is not None:
            err[self.reference.ambiguous] = 0.0
        return err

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
    from wavetex.encoder.decoder import drop_mask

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
            glsl = drop_mask(m, renderer.render(size, level, lead).reshape(-1, m.channels))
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
