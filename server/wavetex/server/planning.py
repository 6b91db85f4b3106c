"""``GET /v1/datasets/{id}/plan``: which byte ranges of each blob a view needs.

The route parses nothing beyond its query types; this module checks the query against the
dataset and calls the format layer's planners (:func:`wavetex.encoder.plan.level_prefix`
for a whole level prefix, :func:`~wavetex.encoder.plan.region_plan` for a region).
"""

from __future__ import annotations

from typing import Any

from wavetex.encoder.plan import Plan, level_prefix, quad_box, region_plan
from wavetex.server.blobs import Served, blob_etag
from wavetex.server.errors import ParameterError


def parse_unit_numbers(text: str, what: str, count: int) -> list[float]:
    """``count`` comma-separated numbers in [0, 1] (ParameterError otherwise)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != count or not all(0.0 <= v <= 1.0 for v in values):
        raise ParameterError(f"{what}: expected {count} comma-separated numbers in [0, 1]")
    return values


def plan_for(
    dataset: Served,
    level: int,
    region: str | None,
    leading: str | None,
    full: int | None,
    gap: int,
) -> Plan:
    """The plan of levels ``0..level``: the whole level prefix, or with ``region``
    (``x0,y0,x1,y1``, normalized, texture order; 3D/4D: ``leading`` coordinates of the
    slice) only the nodes under it below level ``full``; ranges closer than ``gap``
    bytes merged."""
    m = dataset.manifest
    if level > m.levels or (full is not None and full > level):
        raise ParameterError(f"need 0 <= full <= level <= {m.levels}")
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
    return region_plan(dataset.container, level, box, full, gap)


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
