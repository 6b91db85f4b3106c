"""The encode options, spelled once: every front end is generated from :data:`ENCODE_OPTIONS`.

* ``wavetex encode``: flags from :func:`add_encode_arguments` (``--target-ratio 6``);
* ``wavetex upload``: the same flags, sent as query parameters by :func:`query_params`;
* ``POST /v1/datasets``: the query model ``wavetex.server.options.EncodeQuery``, a pydantic
  model generated from the table (``?target_ratio=6``);
* Python: :class:`~wavetex.encoder.encoding.EncodeOptions` and the keywords of
  :func:`~wavetex.encoder.readers.read_dataset` (``target_ratio=6``).

A spec's ``name`` is the Python keyword and the query parameter; the flag is the name with
dashes. ``reader`` options go to :func:`~wavetex.encoder.readers.read_dataset`, the others
to ``EncodeOptions`` (tests hold both records to this table). The constraints a schema can
state live here too: ``choices``, ``minimum``/``maximum``, ``max_length`` of the text form,
and :data:`EXCLUSIVE` (at most one selection mode: lossless excludes the targets).

:data:`RUN_OPTIONS` are the other kind: how ``wavetex encode`` runs here (tiles, workers,
a Dask scheduler, the memory budget), not what it makes (a tiled encode's container is
the whole-array encode's: tests/encoder/test_tiled.py). They are flags of ``wavetex
encode`` only: upload does not send them and the server's query model does not take
them. The server's jobs run under its own settings by the same rule
(:func:`wavetex.encoder.cli.encode_input`), never on a scheduler an uploader names:
``WAVETEX_JOB_TILE``, ``WAVETEX_DASK_SCHEDULER``, ``WAVETEX_JOB_WORKERS``,
``WAVETEX_JOB_PROCESSES`` and ``WAVETEX_JOB_MEMORY_BYTES``.

Light on purpose: no encoder machinery is imported, so the server and the dispatcher
stay fast to start.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from wavetex.encoder.errors import InputError
from wavetex.encoder.vocabulary import DEFAULT_MAX_WIDTH, KINDS, QUANTS

QUANT_CHOICES = ("auto", *QUANTS)
TILED_SAMPLES = 1 << 28  # --tile auto: inputs of more samples (texels x channels) go tiled
MAX_TEXTURE_WIDTH = 1 << 16

__all__ = [
    "ENCODE_OPTIONS",
    "EXCLUSIVE",
    "RUN_OPTIONS",
    "TILED_SAMPLES",
    "OptionSpec",
    "add_encode_arguments",
    "add_run_arguments",
    "check_exclusive",
    "option_values",
    "parse_base_levels",
    "parse_fine_levels",
    "parse_byte_count",
    "parse_scheduler",
    "parse_shape",
    "parse_tile",
    "query_params",
    "run_values",
    "spec_named",
]


def _auto_or_count(text: str, what: str) -> int | str:
    """``auto`` or a count >= 0 of ``what`` (ValueError otherwise)."""
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"expected 'auto' or an integer, got {text!r}") from None
    if value < 0:
        raise ValueError(f"{what} must be >= 0")
    return value


def parse_base_levels(text: str) -> int | str:
    """``auto`` or a count of base levels >= 0 (ValueError otherwise)."""
    return _auto_or_count(text, "base levels")


def parse_fine_levels(text: str) -> int | str:
    """``auto`` or a count of fine levels (4-bit finest node levels) >= 0."""
    return _auto_or_count(text, "fine levels")


def parse_shape(text: str) -> tuple[int, ...]:
    """``512,512,140`` or ``512x512x140`` -> ``(512, 512, 140)`` (ValueError otherwise)."""
    try:
        return tuple(int(v) for v in text.lower().replace("x", ",").split(",") if v)
    except ValueError:
        raise ValueError(f"expected a shape like 512,512,140, got {text!r}") from None


def parse_tile(text: str) -> int | str:
    """``auto``, ``none`` (no tiles: the whole array at once) or texels per tile axis, a
    power of two >= 2 (``1024`` or ``2^10``; ValueError otherwise)."""
    if text in ("auto", "none"):
        return text
    try:
        base, caret, exponent = text.partition("^")
        value = 1 << int(exponent) if caret and base.strip() == "2" else int(text)
    except ValueError:
        value = 0
    if value < 2 or value & (value - 1) or value > 1 << 30:
        raise ValueError(f"expected auto, none or a power of two >= 2, got {text!r}")
    return value


BYTE_UNITS = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def parse_byte_count(text: str) -> int:
    """``"512M"`` -> ``536870912``: a positive byte count, with an optional binary unit
    K, M, G or T (KiB, MiB, ...; ``B``, ``iB`` accepted after it); ValueError otherwise."""
    raw = text.strip().upper().removesuffix("B").removesuffix("I")
    unit = raw[-1:] if raw[-1:] in BYTE_UNITS else ""
    number = raw[: len(raw) - len(unit)].strip()
    try:
        value = float(number) * BYTE_UNITS[unit]
    except ValueError:
        value = float("nan")
    if not (value >= 1 and value < 2.0**63):
        raise ValueError(f"{text!r} is not a byte count (e.g. 512M, 4G, 1000000)")
    return int(value)


SCHEDULER_PATTERN = r"^(tcp|tls)://[A-Za-z0-9.\-\[\]:]+:[0-9]{1,5}$"


def parse_scheduler(text: str) -> str:
    """A dask.distributed scheduler's address, ``tcp://HOST:PORT`` (or ``tls://``)."""
    if not re.match(SCHEDULER_PATTERN, text.strip()):
        raise ValueError(f"expected a scheduler address like tcp://HOST:PORT, got {text!r}")
    return text.strip()


def format_shape(value: tuple[int, ...]) -> str:
    return ",".join(map(str, value))


@dataclass(frozen=True, kw_only=True)
class OptionSpec:
    """One encode option. ``type`` is the value's type (``bool`` options are switches);
    ``parse``/``format`` convert a text form that is not ``type(text)`` (shape, base
    levels), ``pattern`` is a regular expression that text form matches."""

    name: str
    type: type
    default: Any = None
    help: str
    choices: tuple[str, ...] | None = None
    metavar: str | None = None
    minimum: int | None = None
    maximum: int | None = None
    max_length: int | None = None
    pattern: str | None = None
    parse: Callable[[str], Any] | None = None
    format: Callable[[Any], str] | None = None
    reader: bool = False  # a read_dataset keyword, not an EncodeOptions field
    aliases: tuple[str, ...] = ()  # other flags of the same option (older names)

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def from_text(self, text: str) -> Any:
        """The value of the text form (ValueError when it is not one)."""
        value = self.parse(text) if self.parse else self.type(text)
        if self.choices is not None and value not in self.choices:
            raise ValueError(f"{text!r} is not one of {', '.join(self.choices)}")
        if self.minimum is not None and value < self.minimum:
            raise ValueError(f"{value} is below {self.minimum}")
        if self.maximum is not None and value > self.maximum:
            raise ValueError(f"{value} is above {self.maximum}")
        return value

    def to_text(self, value: Any) -> str:
        """The text form of ``value`` (a query parameter)."""
        if self.type is bool:
            return "true" if value else "false"
        return self.format(value) if self.format else str(value)


ENCODE_OPTIONS: tuple[OptionSpec, ...] = (
    OptionSpec(
        name="kind",
        type=str,
        choices=KINDS,
        help="what the data is (default: from the file's extension)",
        reader=True,
    ),
    OptionSpec(name="threshold", type=float, metavar="T", help="drop details below T (data units)"),
    OptionSpec(name="target_ratio", type=float, metavar="R", help="source bytes / GPU bytes"),
    OptionSpec(
        name="target_psnr",
        type=float,
        metavar="DB",
        help="dB in the data's own metric, measured (default: a target per kind of data)",
    ),
    OptionSpec(name="lossless", type=bool, default=False, help="drop nothing, f32"),
    OptionSpec(
        name="quant",
        type=str,
        default="auto",
        choices=QUANT_CHOICES,
        help="coefficients (auto: u8 for integer sources, f16 for float)",
    ),
    OptionSpec(
        name="base_levels",
        type=int,
        default="auto",
        metavar="auto|N",
        help="levels stored whole in the base texture (auto: the fewest bytes)",
        pattern=r"^(auto|[0-9]{1,2})$",
        parse=parse_base_levels,
    ),
    OptionSpec(
        name="fine_levels",
        type=int,
        default=0,
        metavar="N|auto",
        help="the N finest node levels at 4 bits per coefficient (u8 only; format version 5;"
        " auto: 0, 1 or 2 by the predicted error at the target)",
        pattern=r"^(auto|[0-9]{1,2})$",
        parse=parse_fine_levels,
    ),
    OptionSpec(
        name="max_width",
        type=int,
        default=DEFAULT_MAX_WIDTH,
        metavar="W",
        minimum=1,
        maximum=MAX_TEXTURE_WIDTH,
        help="max texture width (a power of two)",
    ),
    OptionSpec(
        name="nonfinite",
        type=float,
        metavar="VALUE",
        help="replace NaN/Inf with VALUE (default: they are nodata, decoded as NaN)",
    ),
    OptionSpec(
        name="nodata",
        type=float,
        metavar="V",
        help="samples equal to V carry no value: not in the error, filled, decoded as V",
        reader=True,  # the Dataset's nodata (SRTM: -32768), which encode_dataset applies
    ),
    OptionSpec(
        name="transform",
        type=str,
        default="auto",
        choices=("auto", "none", "asinh"),
        help="value domain (auto: asinh for BRDFs and float images, relative error)",
    ),
    OptionSpec(
        name="shape",
        type=tuple,
        metavar="N,N,...",
        help="raw input: shape in array order, e.g. 512,512,140",
        max_length=64,
        parse=parse_shape,
        format=format_shape,
        reader=True,
    ),
    OptionSpec(
        name="dtype",
        type=str,
        max_length=16,
        help="raw input: numpy dtype, e.g. uint16 or >i2",
        reader=True,
    ),
    OptionSpec(
        name="channels_last",
        type=bool,
        default=False,
        help=".npy and raw input: the last axis is channels",
        reader=True,
    ),
    OptionSpec(
        name="material",
        type=str,
        max_length=128,
        help="BRDF zip: material name (or INPUT.zip#NAME)",
        reader=True,
    ),
)

RUN_OPTIONS: tuple[OptionSpec, ...] = (  # module docstring: encode's flags only
    OptionSpec(
        name="tile",
        type=str,
        default="auto",
        metavar="auto|none|N",
        help="texels per tile axis, a power of two (e.g. 1024 or 2^10); none: the whole array"
        " at once; auto: tiles of about 4M values for inputs of more than"
        f" 2^{TILED_SAMPLES.bit_length() - 1} samples or whose whole-array encode exceeds"
        " --memory-limit, the whole array otherwise",
        parse=parse_tile,
    ),
    OptionSpec(
        name="workers",
        type=int,
        metavar="N",
        minimum=1,
        maximum=1024,
        help="tiled encode: N threads of a local Dask cluster (default: the CPU count)",
    ),
    OptionSpec(
        name="processes",
        type=bool,
        default=False,
        help="tiled encode: the local cluster's workers are processes, not threads",
    ),
    OptionSpec(
        name="scheduler",
        type=str,
        metavar="tcp://HOST:PORT",
        max_length=256,
        pattern=SCHEDULER_PATTERN,
        parse=parse_scheduler,
        help="encode in tiles on this running dask.distributed scheduler (without it, a"
        " tiled encode runs on $WAVETEX_DASK_SCHEDULER where set, else on a local cluster)",
    ),
    OptionSpec(
        name="memory_limit",
        type=int,
        metavar="BYTES",
        parse=parse_byte_count,
        aliases=("--max-memory",),
        help="the encode's memory budget (all its processes; e.g. 512M, 4G; default: half"
        " the RAM): auto tiles when the whole-array encode exceeds it, and an encode whose"
        " computed need exceeds it is refused up front, naming the need (the server's"
        " per-job budget: WAVETEX_JOB_MEMORY_BYTES)",
    ),
)

EXCLUSIVE = ("threshold", "target_ratio", "target_psnr", "lossless")  # at most one of these


def spec_named(name: str) -> OptionSpec:
    return next(s for s in ENCODE_OPTIONS if s.name == name)


def check_exclusive(values: Mapping[str, Any]) -> None:
    """Refuse more than one selection mode among ``values`` (None and False: not given)."""
    given = [n for n in EXCLUSIVE if values.get(n) not in (None, False)]
    if len(given) > 1:
        if "lossless" in given:
            raise InputError("lossless mode takes no threshold or target")
        raise InputError("give at most one of threshold, target ratio, target PSNR")


def add_encode_arguments(parser: Any) -> None:
    """Add a flag for each of :data:`ENCODE_OPTIONS` to an ``argparse`` parser (the
    selection modes mutually exclusive)."""
    import argparse

    def argtype(spec: OptionSpec) -> Callable[[str], Any]:
        def convert(text: str) -> Any:
            try:
                return spec.from_text(text)
            except ValueError as exc:
                raise argparse.ArgumentTypeError(str(exc)) from None

        convert.__name__ = spec.name  # argparse names it in "invalid NAME value"
        return convert

    group = parser.add_argument_group("encode options")
    modes = group.add_mutually_exclusive_group()
    for spec in ENCODE_OPTIONS:
        into = modes if spec.name in EXCLUSIVE else group
        if spec.type is bool:
            into.add_argument(spec.flag, action="store_true", help=spec.help)
            continue
        extra: dict[str, Any] = {"metavar": spec.metavar} if spec.metavar else {}
        if spec.choices and not spec.metavar:
            extra["choices"] = spec.choices
            convert: Callable[[str], Any] = str
        else:
            convert = argtype(spec)
        default = f" (default {spec.default})" if spec.default is not None else ""
        into.add_argument(
            spec.flag, type=convert, default=spec.default, help=spec.help + default, **extra
        )


def add_run_arguments(parser: Any) -> None:
    """Add a flag for each of :data:`RUN_OPTIONS` to an ``argparse`` parser."""
    import argparse

    group = parser.add_argument_group("how the encode runs (the container is the same)")
    for spec in RUN_OPTIONS:
        if spec.type is bool:
            group.add_argument(spec.flag, action="store_true", help=spec.help)
            continue

        def convert(text: str, spec: OptionSpec = spec) -> Any:
            try:
                return spec.from_text(text)
            except ValueError as exc:
                raise argparse.ArgumentTypeError(str(exc)) from None

        convert.__name__ = spec.name
        default = f" (default {spec.default})" if spec.default is not None else ""
        group.add_argument(
            spec.flag,
            *spec.aliases,
            dest=spec.name,
            type=convert,
            default=spec.default,
            metavar=spec.metavar,
            help=spec.help + default,
        )


def run_values(args: Any) -> dict[str, Any]:
    """The :data:`RUN_OPTIONS` values of parsed flags, by name."""
    return {s.name: getattr(args, s.name) for s in RUN_OPTIONS}


def option_values(args: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(reader keywords, EncodeOptions keywords)`` from parsed flags (any object with an
    attribute per option, e.g. an ``argparse.Namespace``)."""
    reader = {s.name: getattr(args, s.name) for s in ENCODE_OPTIONS if s.reader}
    options = {s.name: getattr(args, s.name) for s in ENCODE_OPTIONS if not s.reader}
    return reader, options


def query_params(args: Any) -> dict[str, str]:
    """The query parameters of ``POST /v1/datasets`` for the options in ``args`` that
    differ from their defaults."""
    out = {}
    for spec in ENCODE_OPTIONS:
        value = getattr(args, spec.name)
        if value is not None and value != spec.default:
            out[spec.name] = spec.to_text(value)
    return out
