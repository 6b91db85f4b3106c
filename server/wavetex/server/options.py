"""The encode options of an upload: the options of ``wavetex encode``, checked before any
byte is uploaded, stored with the job as JSON and read back by the encoder process.

Light on purpose (the encoder is imported on first use), so the server starts fast.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from wavetex.encoder.container import KINDS
from wavetex.encoder.errors import InputError

if TYPE_CHECKING:
    from wavetex.encoder.encoding import EncodeOptions


@dataclass(frozen=True, kw_only=True)
class EncodeRequest:
    """The options of ``wavetex encode``, as an upload's query parameters carry them."""

    kind: str | None = None
    threshold: float | None = None
    target_ratio: float | None = None
    target_psnr: float | None = None
    lossless: bool = False
    quant: Literal["auto", "f32", "f16", "u8"] = "auto"
    base_levels: int | Literal["auto"] = "auto"
    max_width: int = 16384
    nonfinite: float | None = None
    shape: tuple[int, ...] | None = None
    dtype: str | None = None
    channels_last: bool = False
    material: str | None = None

    def options(self) -> EncodeOptions:
        from wavetex.encoder.encoding import EncodeOptions

        given = asdict(self)  # the fields the two share, by name
        return EncodeOptions(
            **{f.name: given[f.name] for f in fields(EncodeOptions) if f.name in given}
        )

    def check(self, max_axis: int, max_samples: int) -> None:
        """Refuse what the encoder would refuse, before any byte is uploaded."""
        self.options().mode()
        if self.kind is not None and self.kind not in KINDS:
            raise InputError(f"unknown kind {self.kind!r} (expected one of {', '.join(KINDS)})")
        w = self.max_width
        if w < 1 or w & (w - 1):
            raise InputError(f"max_width {w} is not a power of two")
        if (self.shape is None) != (self.dtype is None):
            raise InputError("raw input needs both shape and dtype")
        if self.dtype is not None:
            try:
                np.dtype(self.dtype)
            except TypeError:
                raise InputError(f"unknown dtype {self.dtype!r}") from None
        if self.shape is not None:
            spatial = self.shape[:-1] if self.channels_last else self.shape
            check_limits(spatial, max_axis, max_samples)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, raw: dict[str, Any]) -> EncodeRequest:
        shape = raw.get("shape")
        return cls(**{**raw, "shape": None if shape is None else tuple(shape)})


def check_limits(shape: tuple[int, ...], max_axis: int, max_samples: int) -> None:
    """Refuse a spatial ``shape`` beyond the server's limits (``WAVETEX_MAX_*``)."""
    if not shape or any(s < 1 for s in shape):
        raise InputError(f"shape {shape} has an empty axis")
    if max(shape) > max_axis:
        raise InputError(f"shape {shape}: an axis exceeds this server's limit of {max_axis}")
    samples = 1
    for s in shape:
        samples *= s
    if samples > max_samples:
        raise InputError(f"shape {shape}: {samples} texels exceed this server's {max_samples}")
