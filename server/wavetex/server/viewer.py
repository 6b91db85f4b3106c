"""The browser viewer: a WebGL2 page per dataset, served by the server itself (no CDN).

``GET /v1/datasets/{id}/view`` is a page running ``client/wavetex/client/web/viewer.js``
(an ES module, ``GET /v1/viewer/viewer.js``); ``GET /v1/viewer/`` lists the datasets with
links to their pages. The page asks ``GET /v1/datasets/{id}/viewer.json`` for what it
compiles and uploads: the GLSL ES 3.00 sampler of the dataset from the one generator the
Python client uses (:func:`wavetex.shaders.sampler_source`, with ``viewer_fragment.glsl``
appended where the quad appends ``quad_fragment.glsl``), ``wt_scales``
(:func:`wavetex.shaders.scale_uniform`), the base textures' sizes, the display mapping of
the CLI (:func:`wavetex.encoder.display.display_for`; ``?window=`` and ``?exposure=`` as
in ``wavetex render``) and, per level, the bytes of each blob's prefix
(:func:`wavetex.encoder.plan.level_prefix`: what ``?levels=L`` answers), and the finest
level whose textures fit WebGL's :data:`WEBGL_MAX_TEXTURE` (a view of a finer level shows
that one, and the page says so). The page then
fetches those prefixes, coarse levels first, through the browser's HTTP cache (strong
ETags, immutable), and draws each level as it arrives.

Format version 5's 4-bit fine levels are uploaded as the sampler's ``wt_fine`` textures
(R8UI..RGBA8UI), their prefixes listed with the other blobs'.
"""

from __future__ import annotations

import math
from importlib.resources import files
from typing import Any

from wavetex.encoder.container import Manifest, base_texture_size
from wavetex.encoder.display import display_for
from wavetex.encoder.plan import level_prefix
from wavetex.encoder.vocabulary import FILTERS
from wavetex.server.errors import NotFound, ParameterError
from wavetex.shaders import quad_vertex_source, sampler_source, scale_uniform

GLSL_ES = "300 es"
STATIC = {"viewer.js": "text/javascript; charset=utf-8"}  # the files /v1/viewer/ serves
WEBGL_MAX_TEXTURE = 8192  # what every WebGL2 here offers (SwiftShader; most GPUs more)


def web_file(name: str) -> bytes:
    """A file of ``client/wavetex/client/web`` by name (only those in :data:`STATIC`)."""
    if name not in STATIC:
        raise NotFound(f"no viewer file {name!r}")
    return files("wavetex.client").joinpath("web", name).read_bytes()


def page(name: str, **values: str) -> str:
    """An HTML page of ``client/wavetex/client/web`` with ``{{KEY}}`` filled in."""
    text = files("wavetex.client").joinpath("web", name).read_text(encoding="utf-8")
    for key, value in values.items():
        text = text.replace("{{" + key + "}}", value)
    return text


def fragment_source(m: Manifest, filter: str) -> str:
    """The viewer's fragment shader: the sampler for ``m`` and ``viewer_fragment.glsl``."""
    text = files("wavetex.shaders").joinpath("viewer_fragment.glsl").read_text(encoding="utf-8")
    return sampler_source(m, filter, GLSL_ES) + text  # type: ignore[arg-type]


def viewer_document(
    m: Manifest,
    filter: str,
    window: tuple[float, float] | None,
    exposure: float | None,
) -> dict[str, Any]:
    """What the page needs to draw ``m`` (module docstring)."""
    if filter not in FILTERS:
        raise ParameterError(f"unknown filter {filter!r}: use nearest or linear")
    base = [list(base_texture_size(m.level_shape(lv))) for lv in range(m.base_levels + 1)]
    too_wide = [name for name, spec in m.blobs.items() if spec.width > WEBGL_MAX_TEXTURE]
    if max(max(s) for s in base) > WEBGL_MAX_TEXTURE:
        too_wide.append("base")
    prefixes = [level_prefix(m, lv).blobs for lv in range(m.levels + 1)]
    # the finest level whose prefix textures fit WebGL's limit (the page shows no finer)
    max_level = m.levels
    while max_level > 0 and any(
        n // m.blobs[name].row_bytes > WEBGL_MAX_TEXTURE
        for name, n in prefixes[max_level].items()
        if name != "base"
    ):
        max_level -= 1
    display = display_for(
        m.kind, m.source_dtype, m.stats, window=window, exposure=exposure, transform=m.transform
    )
    scales = scale_uniform(m)
    return {
        "vertex": quad_vertex_source(GLSL_ES),
        "fragment": fragment_source(m, filter),
        "scales": [float(v) for v in scales.reshape(-1)],
        "base_textures": base,
        "display": {
            "lo": display.lo,
            "hi": display.hi,
            "exposure": display.exposure,
            "srgb": display.srgb,
            "alpha_peak": display.alpha_peak,
            "log_scale": display.log_scale or 1.0,
            "log": display.log_scale is not None,
            "mapping": display.mapping,
        },
        "prefix": prefixes,
        "max_level": max_level,
        "too_wide": too_wide,
        "filter": filter,
        "max_texture": WEBGL_MAX_TEXTURE,
        "pixels": math.prod(m.shape),
    }
