"""What a view needs: the finest level it can show, and the byte prefix of each blob that
renders every level up to that one (docs/format.md).

**Level of a quad view.** A ``(width, height)`` view of the region ``(x0, y0, x1, y1)``
(normalized, texture order: x = the last array axis, y = the one before) spans
``t_x = (x1 - x0) * shape[-1]`` finest-level texels over ``width`` pixels, so
``r = max(t_x / width, t_y / height)`` texels per pixel along the worst axis (1D data: x
only). Level ``L`` has ``2**(h - L)`` times fewer texels, and the view shows

    L = h - max(0, ceil(log2 r)),   clamped to [0, h],

the finest level with at most one texel per pixel on both axes: any finer level would put
more than one texel under some pixel, and a pixel-centre sample would skip texels. (A zoom
in, ``r <= 1``, shows the finest level.) Leading axes of 3D/4D slices do not count.

**Prefix of a level.** Rendering any level ``<= L`` (base levels ``b``) reads:

- ``base``: the pyramid levels ``0 .. min(L, b)`` (each a whole texture, coarsest first,
  so a byte prefix of the blob);
- ``coeffs{t}``: the nodes of node levels ``b .. L-1`` (of the texture's own first
  ``levels``), i.e. rows ``[0, level_nodes[m-1][1])``, ``m = min(levels, L - b)``;
- ``children``: the child words of node levels ``b .. L-2`` (their children lie at node
  levels up to ``L-1``; the walk takes no child step from level ``L-1``).

Levels ``b..d`` are a byte prefix of every node blob, so each need is the end of one entry
of the blob's ``level_ranges``, rounded up to whole texture rows (the upload unit; capped at
the blob). A texture with no need is not uploaded at all, even at ``L = h`` (a coefficient
texture whose ``levels`` is 0, the children of a one-level tree).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from wavetex.encoder.container import Manifest

Region = tuple[float, float, float, float]
FULL_REGION: Region = (0.0, 0.0, 1.0, 1.0)


def texels_per_pixel(m: Manifest, size: tuple[int, int], region: Region = FULL_REGION) -> float:
    """Finest-level texels per pixel along the worst displayed axis of a ``(width, height)``
    view of ``region`` ``(x0, y0, x1, y1)``."""
    x0, y0, x1, y1 = region
    ratios = [(x1 - x0) * m.shape[-1] / size[0]]
    if m.dims > 1:
        ratios.append((y1 - y0) * m.shape[-2] / size[1])
    return max(ratios)


def quad_level(m: Manifest, size: tuple[int, int], region: Region = FULL_REGION) -> int:
    """The finest level a ``(width, height)`` view of ``region`` shows (module docstring)."""
    mantissa, exponent = math.frexp(texels_per_pixel(m, size, region))  # r = mantissa * 2**e
    steps = exponent - 1 if mantissa == 0.5 else exponent  # ceil(log2 r), exactly
    return min(max(m.levels - max(steps, 0), 0), m.levels)


def texel_size(m: Manifest, level: int, region: Region = FULL_REGION) -> tuple[int, int]:
    """``(width, height)`` of a view of ``region`` with one texel of ``level`` per pixel
    (rounded up; at least 1; height 1 for 1D data)."""
    x0, y0, x1, y1 = region
    scale = 2.0 ** (level - m.levels)

    def count(extent: float, texels: int) -> int:  # the 1e-9 absorbs float rounding
        return max(1, math.ceil(extent * texels * scale - 1e-9))

    return count(x1 - x0, m.shape[-1]), count(y1 - y0, m.shape[-2]) if m.dims > 1 else 1


def _rows_bytes(m: Manifest, blob: str, end: int) -> int:
    """``end`` bytes of a node blob rounded up to whole texture rows (capped at the blob)."""
    spec = m.blobs[blob]
    row = spec.nbytes // spec.height
    return min(-(-end // row) * row, spec.nbytes)


def _ranges_end(ranges: Sequence[tuple[int, int]], levels: int) -> int:
    return ranges[levels - 1][1] if levels > 0 else 0


@dataclass(frozen=True)
class Prefix:
    """The bytes of each blob that render every level ``0 .. level``.

    ``base_levels``: how many base pyramid textures (levels ``0 .. base_levels-1``);
    ``blobs``: blob name -> byte count (whole textures for ``base``, whole rows for node
    blobs; 0: not needed)."""

    level: int
    base_levels: int
    blobs: dict[str, int]

    @property
    def nbytes(self) -> int:
        return sum(self.blobs.values())

    def rows(self, m: Manifest, blob: str) -> int:
        """Texture rows of node blob ``blob`` in the prefix."""
        spec = m.blobs[blob]
        return self.blobs[blob] // (spec.nbytes // spec.height)


def level_prefix(m: Manifest, level: int) -> Prefix:
    """The :class:`Prefix` of ``level`` (0..h; module docstring)."""
    if not 0 <= level <= m.levels:
        raise ValueError(f"level {level} outside 0..{m.levels}")
    b = m.base_levels
    walked = max(level - b, 0)  # node levels b .. level-1
    base = min(level, b) + 1
    blobs = {"base": m.blobs["base"].level_ranges[base - 1][1]}
    steps = max(walked - 1, 0)  # inner node levels with a child step
    blobs["children"] = _rows_bytes(
        m, "children", _ranges_end(m.blobs["children"].level_ranges, steps)
    )
    for name, _, _, levels in m.coeff_textures:
        end = _ranges_end(m.blobs[name].level_ranges, min(levels, walked))
        blobs[name] = _rows_bytes(m, name, end)
    return Prefix(level, base, blobs)


def full_bytes(m: Manifest) -> int:
    """Bytes of a full upload: every blob whole."""
    return sum(spec.nbytes for spec in m.blobs.values())
