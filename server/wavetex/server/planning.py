"""``GET /v1/datasets/{id}/plan``: which byte ranges of each blob a view needs.

The route parses nothing beyond its query types; this module checks the query against the
dataset and calls the format layer's planners (:func:`wavetex.encoder.plan.level_prefix`
for a whole level prefix, :func:`~wavetex.encoder.plan.region_plan` for a region).

**Bounded work.** A region plan walks the nodes under the region at every node level up
to the asked one, and its memory grows with them (about 70 bytes a node: a full-region plan
of a 16-megatexel image walks 5.5 million nodes and peaks near 400 MB). Before walking,
:func:`walk_bound` bounds that count from the region's geometry alone; beyond
``max_nodes`` (``WAVETEX_MAX_PLAN_NODES``) the answer is the whole level prefix (every
range a plan may name, so always a right answer, and what a region that large nearly
needs anyway), got without a walk, with ``full_level`` = ``level``. :class:`PlanSlots`
bounds the plans computed at once (``WAVETEX_MAX_PLANS``; the route answers 503 with
``Retry-After`` when all are taken), and the last plan out hands the freed heap back to
the system (:func:`release_heap`).

**Levels beyond the tree.** The document bounds ``level`` and ``full`` by 64 (no tree is
higher); the dataset's own height is known here only, so a larger ``level`` is clamped to
it (levels ``0..d`` for ``d`` at or beyond the height: every level, the same answer), and
``full`` to ``level`` (every level below it whole: the level prefix's ranges).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from wavetex.encoder.container import Manifest
from wavetex.encoder.plan import Box, Plan, level_prefix, quad_box, region_plan
from wavetex.server.blobs import Served, blob_etag
from wavetex.server.errors import ParameterError

# What the API's document says of ``region`` and ``leading`` (``leading``: one number or
# two, 3D or 4D): numbers in [0, 1] as Python prints a float (a subset of what
# parse_unit_numbers takes): decimals below 1, 1, a negative exponent of one digit's
# mantissa (always below 1), and negative zero
UNIT = r"(0*\.[0-9]+|0+\.?|0*1(\.0*)?|[0-9](\.[0-9]*)?[eE]-0*[1-9][0-9]{0,2}|-0+(\.0*)?)"
REGION_PATTERN = rf"^{UNIT}(,{UNIT}){{3}}$"
LEADING_PATTERN = rf"^{UNIT}(,{UNIT})?$"


def parse_unit_numbers(text: str, what: str, count: int) -> list[float]:
    """``count`` comma-separated numbers in [0, 1] (ParameterError otherwise)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != count or not all(0.0 <= v <= 1.0 for v in values):
        raise ParameterError(f"{what}: expected {count} comma-separated numbers in [0, 1]")
    return values


def walk_bound(m: Manifest, level: int, box: Box) -> int:
    """An upper bound of the nodes :func:`~wavetex.encoder.plan.region_plan` walks for
    ``box`` at ``level``: per node level ``b .. level-1``, the positions the box covers at
    that level (two more per axis: the widening by a texel, the rounding), at most the
    level's nodes."""
    total = 0
    for lv in range(m.base_levels, level):
        shape = m.level_shape(lv)
        positions = math.prod(
            min(n, math.ceil(hi * n) - math.floor(lo * n) + 2)
            for n, (lo, hi) in zip(shape, box, strict=True)
        )
        start, end = m.level_nodes[lv - m.base_levels]
        total += min(positions, end - start)
    return total


def plan_for(
    dataset: Served,
    level: int,
    region: str | None,
    leading: str | None,
    full: int | None,
    gap: int,
    max_nodes: int | None = None,
) -> Plan:
    """The plan of levels ``0..level``: the whole level prefix, or with ``region``
    (``x0,y0,x1,y1``, normalized, texture order; 3D/4D: ``leading`` coordinates of the
    slice) only the nodes under it below level ``full``; ranges closer than ``gap``
    bytes merged. A region whose walk would pass ``max_nodes`` nodes gets the whole
    prefix (module docstring)."""
    m = dataset.manifest
    level = min(level, m.levels)  # beyond the tree's height: every level (clamped)
    if full is not None:
        full = min(full, level)  # every level below ``level`` whole: the level prefix
    if region is None:
        if leading is not None or full is not None:
            raise ParameterError("leading and full need a region")
        prefix = level_prefix(m, level)
        return Plan(level, level, prefix, prefix.ranges())
    x0, y0, x1, y1 = parse_unit_numbers(region, "region", 4)
    if not (x0 <= x1 and y0 <= y1):
        raise ParameterError("region: needs x0 <= x1 and y0 <= y1")
    if leading is not None and m.dims < 3:
        raise ParameterError(f"{m.dims}D data takes no leading coordinates")
    points = parse_unit_numbers(leading, "leading", m.dims - 2) if leading is not None else ()
    box = quad_box(m.dims, (x0, y0, x1, y1), points)
    if max_nodes is not None and walk_bound(m, level, box) > max_nodes:
        prefix = level_prefix(m, level)
        return Plan(level, level, prefix, prefix.ranges())
    return region_plan(dataset.container, level, box, full, gap)


class PlanSlots:
    """At most ``size`` plans computed at once (thread-safe): :meth:`acquire` takes a
    slot or says False when every one is taken (the caller answers "busy"), :meth:`held`
    gives it back. When the last plan in flight ends, :func:`release_heap` returns the
    memory the plans freed to the system."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._busy = 0
        self._lock = threading.Lock()

    @property
    def busy(self) -> int:
        return self._busy

    def acquire(self) -> bool:
        with self._lock:
            if self._busy >= self.size:
                return False
            self._busy += 1
            return True

    def release(self) -> None:
        with self._lock:
            self._busy -= 1
            last = self._busy == 0
        if last:
            release_heap()

    @contextmanager
    def held(self) -> Iterator[None]:
        """The body holds a slot taken by :meth:`acquire` and gives it back at its end."""
        try:
            yield
        finally:
            self.release()


def _libc_trim() -> Any:
    name = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(name), "malloc_trim", None) if name else None
    except OSError:
        return None


_MALLOC_TRIM = _libc_trim()


def release_heap() -> None:
    """Return the C heap's free pages to the system (glibc's ``malloc_trim``; a no-op
    elsewhere): a plan's arrays are freed, but glibc keeps their pages in its arenas."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


def plan_json(dataset: Served, plan: Plan) -> dict[str, Any]:
    """The plan's JSON answer: :meth:`Plan.to_json`, the container's full blob bytes, and
    each blob's ETag (that of the whole blob, which every range request names)."""
    m = dataset.manifest
    out: dict[str, Any] = plan.to_json()
    out["full_bytes"] = sum(spec.nbytes for spec in m.blobs.values())
    blobs: dict[str, dict[str, Any]] = out["blobs"]
    for name, blob in blobs.items():
        blob["etag"] = blob_etag(m.blobs[name].sha256, None)
    return out
