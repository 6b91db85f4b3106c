"""The format's vocabularies and limits, in one light module (no numpy), so that the option
table, the server's query model and the dispatcher can name them without importing the
encoder's machinery. :mod:`wavetex.encoder.container` re-exports them with the manifest."""

from __future__ import annotations

from typing import Literal, get_args

Kind = Literal["image", "volume", "brdf", "array"]
Quant = Literal["f32", "f16", "u8"]  # docs/format.md, "Quantization"
ColorTransform = Literal["none", "opponent"]  # docs/format.md, "Color"
Filter = Literal["nearest", "linear"]  # how a decoder samples (docs/format.md, coordinates)
KINDS: tuple[Kind, ...] = get_args(Kind)
QUANTS: tuple[Quant, ...] = get_args(Quant)
COLOR_TRANSFORMS: tuple[ColorTransform, ...] = get_args(ColorTransform)
FILTERS: tuple[Filter, ...] = get_args(Filter)

DEFAULT_MAX_WIDTH = 16384  # the widest node texture by default (GL_MAX_TEXTURE_SIZE of most GPUs)
