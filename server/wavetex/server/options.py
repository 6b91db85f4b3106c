"""The encode options of an upload: the options of ``wavetex encode``, checked before any
byte is uploaded, stored with the job as JSON and read back by the encoder process.

:data:`EncodeQuery` is the query model of ``POST /v1/datasets``, generated from the one
table :data:`wavetex.encoder.options.ENCODE_OPTIONS` (names, types, defaults, help, the
constraints the schema states); :func:`encode_request` is the route's dependency that
turns it into an :class:`EncodeRequest` (titiler-style: swap it to change the options).

What a JSON schema can state beyond the table is stated here too: per option
(:data:`SCHEMA_RULES`: a power-of-two ``max_width``, a ``shape`` of positive axes), and for
the whole query (:func:`encode_query_schema`: at most one selection mode, ``shape`` and
``dtype`` together), the rules :meth:`EncodeRequest.check` enforces, so that a client or a
fuzzer that keeps to the API document sends no query the server refuses.

Light on purpose (the encoder is imported on first use), so the server starts fast.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from fastapi import Request
from fastapi.exceptions import RequestValidationError
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    create_model,
    model_validator,
)

from wavetex.encoder.errors import InputError
from wavetex.encoder.options import (
    ENCODE_OPTIONS,
    EXCLUSIVE,
    MAX_TEXTURE_WIDTH,
    OptionSpec,
    check_exclusive,
)
from wavetex.encoder.vocabulary import DEFAULT_MAX_WIDTH, KINDS, Quant
from wavetex.server.errors import ParameterError, PayloadTooLarge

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
    quant: Quant | Literal["auto"] = "auto"
    base_levels: int | Literal["auto"] = "auto"
    fine_levels: int | Literal["auto"] = 0
    max_width: int = DEFAULT_MAX_WIDTH
    nonfinite: float | None = None
    nodata: float | None = None
    transform: Literal["auto", "none", "asinh"] = "auto"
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


class _QueryBase(BaseModel):
    """The rules of the whole query: at most one selection mode (``EXCLUSIVE``)."""

    model_config = ConfigDict(extra="ignore")

    @model_validator(mode="after")
    def _one_mode(self) -> _QueryBase:
        try:
            check_exclusive(self.__dict__)
        except InputError as exc:
            raise ValueError(str(exc)) from None
        return self


# What the table does not state of an option, as pydantic Field keywords (so both the
# schema and the query's validation state it): the rules EncodeRequest.check enforces too
SHAPE_PATTERN = r"^[1-9][0-9]{0,4}([,xX][1-9][0-9]{0,4}){0,4}$"  # positive axes, at most 5
# the raw dtypes the readers take (wavetex.encoder.readers.ALLOWED_DTYPES, a test holds the
# two equal), by name or by code with a byte order
DTYPE_PATTERN = r"^([<>=|]?([ui][124]|f[48])|u?int(8|16|32)|float(32|64))$"
POSITIVE = {"gt": 0, "allow_inf_nan": False}
SCHEMA_RULES: dict[str, dict[str, Any]] = {
    "threshold": {"ge": 0, "allow_inf_nan": False},
    "target_ratio": POSITIVE,
    "target_psnr": POSITIVE,
    # a power of two (documented; the check refuses others with its own message)
    "max_width": {
        "json_schema_extra": {"enum": [1 << i for i in range(MAX_TEXTURE_WIDTH.bit_length())]}
    },
    "shape": {"pattern": SHAPE_PATTERN},
    "dtype": {"pattern": DTYPE_PATTERN},
}
TOGETHER = ("shape", "dtype")  # raw input needs both
# with ``channels_last`` the last axis of ``shape`` is the channels: a spatial axis more
SPATIAL_SHAPE_PATTERN = r"^[1-9][0-9]{0,4}([,xX][1-9][0-9]{0,4}){1,4}$"


def _query_field(spec: OptionSpec) -> tuple[Any, Any]:
    """The (annotation, Field) of one option as a query parameter: its text form where
    that is not the value's own type (shape, base levels), else the value type."""
    if spec.choices is not None:
        kind: Any = Literal[spec.choices]
    elif spec.parse is not None:
        kind = str
    else:
        kind = spec.type
    if spec.default is None:
        kind = kind | None
    default = spec.to_text(spec.default) if spec.parse and spec.default is not None else None
    rules: dict[str, Any] = {
        "ge": spec.minimum,
        "le": spec.maximum,
        "max_length": spec.max_length,
        "pattern": spec.pattern,
        **SCHEMA_RULES.get(spec.name, {}),
    }
    field = Field(default if default is not None else spec.default, description=spec.help, **rules)
    return kind, field


EncodeQuery: type[BaseModel] = create_model(  # type: ignore[call-overload]
    "EncodeQuery",
    __base__=_QueryBase,
    __doc__="The options of ``wavetex encode`` as query parameters (names with underscores).",
    **{spec.name: _query_field(spec) for spec in ENCODE_OPTIONS},
)


def _given(schema: dict[str, Any]) -> dict[str, Any]:
    """The schema of an option's value when given (the query form: absent is None)."""
    branches = [b for b in schema.get("anyOf", [schema]) if b.get("type") != "null"]
    return branches[0] if len(branches) == 1 else {"anyOf": branches}


def encode_query_schema() -> dict[str, Any]:
    """The JSON schema of the whole encode query, as an object of its options (absent: not
    given; OpenAPI: one ``in: query`` parameter, ``style: form``, ``explode: true``), with
    the rules between options that separate parameters cannot state: at most one of
    :data:`~wavetex.encoder.options.EXCLUSIVE` given (``lossless``: given when true), and
    :data:`TOGETHER` both or neither, and a ``shape`` with a spatial axis beside the
    channels when ``channels_last``."""
    model = EncodeQuery.model_json_schema()
    properties = {
        name: {k: v for k, v in _given(prop).items() if k != "title"}
        | {k: prop[k] for k in ("description", "default") if prop.get(k) is not None}
        for name, prop in model["properties"].items()
    }

    def given(name: str) -> dict[str, Any]:
        return {"const": True} if properties[name].get("type") == "boolean" else {}

    pairs = [(a, b) for i, a in enumerate(EXCLUSIVE) for b in EXCLUSIVE[i + 1 :]]
    return {
        "type": "object",
        "properties": properties,
        "dependentRequired": {a: [b for b in TOGETHER if b != a] for a in TOGETHER},
        # channels last: the shape has an axis beyond the channels (no channels_last, no
        # shape, or such a shape)
        "anyOf": [
            {
                "not": {
                    "required": ["channels_last"],
                    "properties": {"channels_last": given("channels_last")},
                }
            },
            {"not": {"required": ["shape"]}},
            {"properties": {"shape": {"pattern": SPATIAL_SHAPE_PATTERN}}},
        ],
        "not": {
            "anyOf": [
                {"required": [a, b], "properties": {a: given(a), b: given(b)}} for a, b in pairs
            ]
        },
    }


def encode_query_openapi() -> dict[str, Any]:
    """The OpenAPI parameter of the encode options: :func:`encode_query_schema` as one
    exploded form object (each option its own ``name=value`` in the query)."""
    return {
        "name": "options",
        "in": "query",
        "style": "form",
        "explode": True,
        "required": False,
        "description": "the options of ``wavetex encode`` (names with underscores)",
        "schema": encode_query_schema(),
    }


def request_from_query(query: BaseModel) -> EncodeRequest:
    """The :class:`EncodeRequest` of a validated :data:`EncodeQuery`."""
    values: dict[str, Any] = {}
    for spec in ENCODE_OPTIONS:
        value = getattr(query, spec.name)
        if spec.parse is not None and isinstance(value, str):
            try:
                value = spec.from_text(value)
            except ValueError as exc:
                raise ParameterError(f"{spec.name}: {exc}") from None
        values[spec.name] = value
    return EncodeRequest(**values)


def encode_request(request: Request) -> EncodeRequest:
    """The route dependency: the upload's encode options from its query, validated by
    :data:`EncodeQuery` (a bad one: the 422 of any query parameter). It reads the query
    itself, so FastAPI documents no parameter per option: the route documents them as one
    object with the rules between them (:func:`encode_query_openapi`)."""
    try:
        query = EncodeQuery.model_validate(dict(request.query_params))
    except ValidationError as exc:
        raise RequestValidationError(
            [{**e, "loc": ("query", *e.get("loc", ()))} for e in exc.errors()]
        ) from None
    return request_from_query(query)


def check_limits(shape: tuple[int, ...], max_axis: int, max_samples: int) -> None:
    """Refuse a spatial ``shape`` beyond the server's limits (``WAVETEX_MAX_*``): too large
    for this server (:class:`PayloadTooLarge`, 413, as a body beyond its byte limit), not a
    bad option; an empty axis is one (:class:`InputError`)."""
    if not shape or any(s < 1 for s in shape):
        raise InputError(f"shape {shape} has an empty axis")
    if max(shape) > max_axis:
        raise PayloadTooLarge(f"shape {shape}: an axis exceeds this server's limit of {max_axis}")
    samples = 1
    for s in shape:
        samples *= s
    if samples > max_samples:
        raise PayloadTooLarge(f"shape {shape}: {samples} texels exceed this server's {max_samples}")
