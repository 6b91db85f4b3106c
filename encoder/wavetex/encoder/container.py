"""The ``.wct`` container: a versioned JSON manifest and GPU-ready blobs in one file.

File layout (little-endian)::

    offset 0      header, 64 bytes
                    magic            8s   b"WAVETEX\\0"
                    version          u32  FORMAT_VERSION
                    header_size      u32  64
                    manifest_offset  u64  64
                    manifest_size    u64
                    manifest_sha256  32s  sha256 of the manifest bytes
    offset 64     manifest: UTF-8 JSON (see :class:`Manifest`)
    then          blobs, each at a multiple of 4096 (mmap- and page-aligned), in the order
                  base, children, coeffs0, coeffs1, ...; their offset, size and sha256 in
                  the manifest. The file ends with the last blob; padding is zero.

A blob's bytes are exactly what glTexImage2D/3D consumes: sized internal format, rows of
``width`` texels, no row padding, row 0 first. Coefficient blobs (``coeffsI``) hold node
``i`` at texel ``(i mod width, i div width)``, for the nodes of their first ``levels``
node levels (a prefix; later nodes have zero coefficients there). ``children`` (RG32UI)
holds, per ``WORD_BITS`` = 32 nodes, the child mask and the rank (see
:mod:`wavetex.encoder.tree`) at texel ``(w mod width, w div width)``. Per-level byte
ranges are in the manifest, and levels ``b..d`` are a byte prefix of every node blob. The
``base`` blob holds the pyramid levels ``0..b`` coarsest first, each a texture of its own:

    dims 1: width S0, height 1          dims 2: width S1, height S0
    dims 3: width S2, height S1, depth S0
    dims 4: a 2D atlas, width S1*S3, height S0*S2: sample (i0, i1, i2, i3) at
            x = i1*S3 + i3, y = i0*S2 + i2 (tiles of (i2, i3), hardware-filterable)

Reading checks the magic, version, manifest hash, every size and offset, each blob's
``level_ranges`` (:func:`expected_level_ranges`), the child words (:func:`check_children`:
ranks, masks, children within the next level) and each blob's sha256 before its first
use; anything off raises :class:`ContainerError`.
``write_container`` and :meth:`Container.open` are an inverse pair.

This module is the typed form of the format's facts: the vocabularies (:data:`Kind`,
:data:`Quant`, :data:`ColorTransform`, :data:`Filter`), the manifest and its records
(:class:`Manifest`, :class:`BlobSpec`, :class:`CoeffTexture`) and what every readable
container offers (:class:`BlobSource`). The node layout is :mod:`wavetex.encoder.tree`,
the opponent colors :mod:`wavetex.encoder.color`, the byte ranges of levels and views
:mod:`wavetex.encoder.plan`.
"""

from __future__ import annotations

import hashlib
import json
import math
import mmap
import os
import re
import struct
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, cast

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder import tree
from wavetex.encoder.errors import ContainerError, UnsupportedVersion
from wavetex.encoder.haar import MAX_CHANNELS, MAX_DIMS, level_count, level_shape
from wavetex.encoder.transform import parse_transform
from wavetex.encoder.vocabulary import (
    COLOR_TRANSFORMS,
    KINDS,
    QUANTS,
    ColorTransform,
    Kind,
    Quant,
)

if TYPE_CHECKING:
    from wavetex.encoder.plan import View

MAGIC = b"WAVETEX\0"
FORMAT_VERSION = 5
# 2: no value transform, no nodata; 3: no page digests; 4: no fine levels (docs/format.md)
READ_VERSIONS = (2, 3, 4, 5)
HEADER = struct.Struct("<8sIIQQ32s")
ALIGN = 4096
# numpy dtype, GL internal format per component count
_GL_FORMATS = {
    "<f4": ("R32F", "RG32F", "RGB32F", "RGBA32F"),
    "<f2": ("R16F", "RG16F", "RGB16F", "RGBA16F"),
    "|i1": ("R8I", "RG8I", "RGB8I", "RGBA8I"),
    "|u1": ("R8UI", "RG8UI", "RGB8UI", "RGBA8UI"),  # version 5: fine blobs, two nibbles a byte
    "<u4": ("R32UI", "RG32UI", "RGB32UI", "RGBA32UI"),
}
QUANT_DTYPE: dict[str, str] = {"f32": "<f4", "f16": "<f2", "u8": "|i1"}  # Quant -> stored
FINE_DTYPE = "|u1"  # version 5: a fine blob's bytes, node 2m low nibble, 2m+1 high
FINE_MAX = 7  # a fine coefficient's nibble is two's complement in [-7, 7] (-8 never written)
PAGE_SIZES = (1 << 9, 1 << 24)  # the page sizes a reader accepts: powers of two in this range
PAGE_DIGESTS_FLOOR = 64 << 10  # the writer's page digests may take this much (page_size_for)
SMALL_CONTAINER = 128 << 20  # blob bytes up to which the writer's pages are at most 4 KiB
PAGE_DIGEST_BYTES = 16  # sha256 truncated: 128 bits against a second preimage
MAX_MANIFEST_BYTES = 32 << 20  # a manifest's JSON (a 12 GiB container's: 24 MiB of digests)
MAX_EXTRA_BYTES = 1 << 20  # the manifest's ``extra`` (reader metadata), as compact JSON
_HEX64 = re.compile(r"[0-9a-f]{64}")
_HEX = re.compile(r"[0-9a-f]*")


def page_digests(data: Any, page_size: int) -> str:
    """The page digests of blob bytes ``data``: per ``page_size`` bytes (the last page
    shorter), sha256 truncated to :data:`PAGE_DIGEST_BYTES`, as lower-case hex, concatenated
    (:meth:`BlobSpec.page_digest` reads one back)."""
    view = memoryview(data).cast("B")
    return "".join(
        hashlib.sha256(view[lo : lo + page_size]).digest()[:PAGE_DIGEST_BYTES].hex()
        for lo in range(0, len(view), page_size)
    )


def page_size_for(nbytes: int) -> int:
    """The page size the writer uses for ``nbytes`` of blobs: the smallest power of two
    from 512 whose digests fit in 1/128 of the blob bytes (4 KiB pages) but at least
    64 KiB, and beyond :data:`SMALL_CONTAINER` in 1/512 (16 KiB pages): 512 B pages for
    up to 1 MiB of blobs, 4 KiB from 8 MiB to 128 MiB, 16 KiB beyond (docs/format.md
    "Version 4" has the measurements)."""
    if nbytes <= SMALL_CONTAINER:
        budget = max(PAGE_DIGESTS_FLOOR, nbytes // 128)
    else:
        budget = nbytes // 512
    size = PAGE_SIZES[0]
    while -(-nbytes // size) * 2 * PAGE_DIGEST_BYTES > budget and size < PAGE_SIZES[1]:
        size *= 2
    return size


def page_span(start: int, end: int, page_size: int, nbytes: int) -> tuple[int, int]:
    """Byte range ``[start, end)`` of a blob of ``nbytes`` widened to whole pages."""
    return start - start % page_size, min(-(-end // page_size) * page_size, nbytes)


@dataclass(frozen=True, kw_only=True)
class BlobSpec:
    """Where a blob lives in the file and how to upload it."""

    offset: int
    nbytes: int
    sha256: str
    dtype: str  # numpy dtype string, little-endian
    components: int
    width: int
    height: int
    depth: int = 1
    gl_internal_format: str = ""
    level_ranges: tuple[tuple[int, int], ...] = ()  # byte [start, end) per level
    pages: str = ""  # version 4: the page digests (:func:`page_digests`); "" before

    def page_digest(self, page: int) -> str:
        """The hex digest of page ``page`` (version 4)."""
        width = 2 * PAGE_DIGEST_BYTES
        return self.pages[page * width : (page + 1) * width]

    def check_pages(self, first: int, data: Any, page_size: int) -> int | None:
        """The first page of ``data`` (whole pages of this blob from page ``first``; the
        blob's last page may end it) whose digest differs, or None when all match."""
        view = memoryview(data).cast("B")
        for i, lo in enumerate(range(0, len(view), page_size)):
            digest = hashlib.sha256(view[lo : lo + page_size]).digest()[:PAGE_DIGEST_BYTES]
            if digest.hex() != self.page_digest(first + i):
                return first + i
        return None

    @property
    def row_bytes(self) -> int:
        """Bytes of one texture row (``width`` texels; a node blob's upload unit)."""
        return self.nbytes // self.height


@dataclass(frozen=True, kw_only=True)
class CoeffTexture:
    """One coefficient texture: blob ``blob`` holds coefficients ``first .. first +
    components - 1`` of the nodes of node levels ``b .. b + levels - 1`` (zero beyond).

    In the manifest's JSON it is the list ``[blob, first, components, levels]``
    (:meth:`to_json` and :meth:`from_json` are an inverse pair)."""

    blob: str
    first: int
    components: int
    levels: int

    def to_json(self) -> list[str | int]:
        return [self.blob, self.first, self.components, self.levels]

    @classmethod
    def from_json(cls, raw: Any) -> CoeffTexture:
        """From ``[blob, first, components, levels]``; TypeError/ValueError if malformed."""
        blob, first, components, levels = raw
        return cls(blob=str(blob), first=int(first), components=int(components), levels=int(levels))


@dataclass(frozen=True, kw_only=True)
class Manifest:
    """Everything a sampler needs, and what the encoder measured.

    shape       : valid extent per spatial axis, array order
    levels      : h, the finest level (level L has ``ceil(shape / 2**(h-L))`` texels)
    base_levels : b; the tree holds node levels b..h-1, ``level_nodes`` one [start, end) each
    scales      : (h-b, K) dequantization scales, value = float32(stored) * scale
    coeff_textures : one :class:`CoeffTexture` per coefficient texture
    color_transform : "none", or "opponent": channels 0-2 are Y, C1, C2 of an RGB(A)
                  source, decoders return RGB(A) (:mod:`wavetex.encoder.color`)
    transform   : the value transform of the data channels, ``{"type": "none"}`` or
                  ``{"type": "asinh", "scale": s}`` (:mod:`wavetex.encoder.transform`)
    nodata      : None (every sample valid), or ``{"value": V}``: the last stored channel
                  ("valid") is the validity mask, decoders return V (None: NaN) where it
                  is below 0.5 and drop it (:attr:`data_channels` are returned)
    fine_levels : version 5: the last ``fine_levels`` node levels hold their coefficients
                  at 4 bits in ``fine_textures`` (same ``first``/``components`` as the
                  coefficient texture of their class; ``levels`` counted from the first
                  fine level); rows from :attr:`fine_start` on, two nodes a texel
                  (:func:`fine_texel_range`); the coefficient textures stop before them
    """

    kind: Kind
    name: str
    shape: tuple[int, ...]
    channels: int
    axes: tuple[str, ...]
    channel_names: tuple[str, ...]
    source_dtype: str
    levels: int
    base_levels: int
    quant: Quant
    texture_width: int
    node_count: int
    inner_node_count: int
    level_nodes: tuple[tuple[int, int], ...]
    scales: tuple[tuple[float, ...], ...]
    coeff_textures: tuple[CoeffTexture, ...]
    color_transform: ColorTransform
    blobs: dict[str, BlobSpec]
    transform: dict[str, Any] = field(default_factory=lambda: {"type": "none"})
    nodata: dict[str, Any] | None = None
    selection: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    version: int = FORMAT_VERSION
    page_size: int = 0  # version 4: bytes per page digest (the writer: page_size_for)
    fine_levels: int = 0  # version 5: the finest node levels stored at 4 bits (0: none)
    fine_textures: tuple[CoeffTexture, ...] = ()  # version 5: their blobs ("fine0", ...)

    @property
    def dims(self) -> int:
        return len(self.shape)

    @property
    def data_channels(self) -> int:
        """The channels decoders return: all but the validity mask (the last) with nodata."""
        return self.channels - (1 if self.nodata is not None else 0)

    @property
    def mask_channel(self) -> int | None:
        """The stored channel holding the validity mask, or None without nodata."""
        return self.channels - 1 if self.nodata is not None else None

    @property
    def nodata_value(self) -> float:
        """What decoders return at void samples (NaN when the manifest's value is null)."""
        value = None if self.nodata is None else self.nodata.get("value")
        return math.nan if value is None else float(value)

    @property
    def coefficients(self) -> int:
        """K: detail coefficients per node, (2**n - 1) * C."""
        return ((1 << self.dims) - 1) * self.channels

    @property
    def zero_nodes(self) -> int:
        """Z = 2**n: the rows of the zero group, and the nodes of a group."""
        return 1 << self.dims

    @property
    def first_group(self) -> int:
        """Row of the first stored group (Z + R; 0 without node level b+1): the first
        child of inner node ``i`` is ``first_group + Z * rank(i)`` (docs/format.md)."""
        return tree.first_group(self.level_nodes)

    def nodes_through(self, levels: int) -> int:
        """Rows of node levels b .. b+levels-1, with the zero group."""
        return tree.nodes_through(self.level_nodes, self.dims, levels)

    @property
    def coarse_levels(self) -> int:
        """Node levels whose coefficients are in the 8-bit (or float) coefficient textures:
        all but the last :attr:`fine_levels`."""
        return len(self.level_nodes) - self.fine_levels

    @property
    def fine_start(self) -> int:
        """Version 5: the first node row of the fine levels (node level h - fine_levels);
        the node count when there are none. Fine row ``i`` is nibble ``(i - fine_start)
        & 1`` of texel ``(i - fine_start) >> 1`` of a fine blob."""
        if self.fine_levels == 0:
            return self.node_count
        return self.level_nodes[self.coarse_levels][0]

    def fine_texels(self, levels: int) -> int:
        """Texels of a fine blob holding fine levels ``0 .. levels-1`` (two rows a texel)."""
        end = self.level_nodes[self.coarse_levels + levels - 1][1] if levels > 0 else 0
        return -(-max(end - self.fine_start, 0) // 2)

    def level_shape(self, level: int) -> tuple[int, ...]:
        return level_shape(self.shape, self.levels, level)

    def scale_array(self) -> NDArray[np.float32]:
        return np.asarray(self.scales, np.float32).reshape(len(self.level_nodes), self.coefficients)

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["coeff_textures"] = [t.to_json() for t in self.coeff_textures]
        out["fine_textures"] = [t.to_json() for t in self.fine_textures]
        out["format"] = "wavetex"
        if self.version < 5:  # the fields of version 5
            del out["fine_levels"], out["fine_textures"]
        if self.version < 4:  # the fields of version 4 do not exist in earlier versions
            del out["page_size"]
            for spec in out["blobs"].values():
                del spec["pages"]
        return out


def base_texture_size(shape: tuple[int, ...]) -> tuple[int, int, int]:
    """(width, height, depth) of the base texture of one pyramid level of ``shape``."""
    if len(shape) == 1:
        return shape[0], 1, 1
    if len(shape) == 2:
        return shape[1], shape[0], 1
    if len(shape) == 3:
        return shape[2], shape[1], shape[0]
    return shape[1] * shape[3], shape[0] * shape[2], 1


def to_base_texture(level: NDArray[np.float32]) -> NDArray[np.float32]:
    """(*S, C) -> texel order of :func:`base_texture_size` (the 4D atlas; others as is)."""
    if level.ndim - 1 == 4:
        s0, s1, s2, s3, c = level.shape
        return level.transpose(0, 2, 1, 3, 4).reshape(s0 * s2, s1 * s3, c)
    return level


def from_base_texture(texels: NDArray, shape: tuple[int, ...]) -> NDArray:
    """Inverse of :func:`to_base_texture`: texture texels -> (*shape, C)."""
    c = texels.shape[-1]
    if len(shape) == 4:
        s0, s1, s2, s3 = shape
        return texels.reshape(s0, s2, s1, s3, c).transpose(0, 2, 1, 3, 4)
    return texels.reshape(*shape, c)


def _fail(path: object, message: str) -> ContainerError:
    return ContainerError(f"{path}: {message}")


def _as_int(value: Any, what: str, path: object, lo: int = 0) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < lo:
        raise _fail(path, f"manifest field {what} must be an integer >= {lo}, got {value!r}")
    return value


def _unsupported(path: object, version: object) -> UnsupportedVersion:
    return UnsupportedVersion(
        f"{path}: container format version {version!r}; this build reads {FORMAT_VERSION}"
        f" (and {', '.join(map(str, READ_VERSIONS[:-1]))})"
    )


def parse_nodata(raw: Any) -> dict[str, Any] | None:
    """Validate a manifest's ``nodata``: null, or ``{"value": V}`` with V finite or null
    (NaN); ValueError otherwise."""
    if raw is None:
        return None
    if not isinstance(raw, dict) or set(raw) != {"value"}:
        raise ValueError(f"nodata must be null or {{'value': V}}, got {raw!r}")
    value = raw["value"]
    if value is None:
        return {"value": None}
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"nodata value must be a finite number or null, got {value!r}")
    return {"value": float(value)}


MANIFEST_HEADER = "X-Wavetex-Manifest-Sha256"  # a server's dataset answer: the manifest's sha256


def manifest_sha256(raw: dict[str, Any]) -> str:
    """The sha256 (hex) of a manifest's JSON form in canonical form (keys sorted, compact,
    ASCII): what binds a manifest received from a server to the one a file holds
    (``manifest_sha256(Container.open(p).manifest.to_json())``)."""
    text = json.dumps(raw, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _non_finite(raw: Any, where: str = "manifest") -> str | None:
    """Where in decoded JSON ``raw`` a NaN or infinity is (the writer never writes one)."""
    if isinstance(raw, float) and not math.isfinite(raw):
        return where
    items = (
        raw.items() if isinstance(raw, dict) else enumerate(raw) if isinstance(raw, list) else ()
    )
    for key, value in items:
        found = _non_finite(
            value, f"{where}[{key!r}]" if isinstance(key, str) else f"{where}[{key}]"
        )
        if found:
            return found
    return None


def parse_manifest(raw: Any, path: object = "<container>") -> Manifest:
    """Validate a decoded JSON manifest and build the in-memory :class:`Manifest`.

    Version 2 manifests read as transform none, nodata null; version 3 ones as page size 0
    and no page digests; versions before 5 as no fine levels. A NaN or infinity anywhere,
    or an ``extra`` of more than :data:`MAX_EXTRA_BYTES`, is refused."""
    if not isinstance(raw, dict) or raw.get("format") != "wavetex":
        raise _fail(path, "not a wavetex manifest")
    version = raw.get("version")
    if version not in READ_VERSIONS or isinstance(version, bool):
        raise _unsupported(path, version)
    if where := _non_finite(raw):
        raise _fail(path, f"manifest holds a NaN or infinity at {where[:80]}")
    extra_bytes = len(json.dumps(raw.get("extra", {}), separators=(",", ":")))
    if extra_bytes > MAX_EXTRA_BYTES:
        raise _fail(path, f"manifest extra is {extra_bytes} bytes, more than {MAX_EXTRA_BYTES}")
    try:
        if version >= 3:
            transform, nodata = parse_transform(raw["transform"]), parse_nodata(raw["nodata"])
        else:
            transform, nodata = parse_transform(None), None
        blobs = {
            name: BlobSpec(
                **{**spec, "level_ranges": tuple(tuple(r) for r in spec.get("level_ranges", ()))}
            )
            for name, spec in raw["blobs"].items()
        }
        m = Manifest(
            # the words are checked against KINDS, QUANTS, ... by check_manifest below
            kind=cast(Kind, str(raw["kind"])),
            name=str(raw["name"]),
            shape=tuple(_as_int(s, "shape", path, 1) for s in raw["shape"]),
            channels=_as_int(raw["channels"], "channels", path, 1),
            axes=tuple(str(a) for a in raw["axes"]),
            channel_names=tuple(str(c) for c in raw["channel_names"]),
            source_dtype=str(raw["source_dtype"]),
            levels=_as_int(raw["levels"], "levels", path),
            base_levels=_as_int(raw["base_levels"], "base_levels", path),
            quant=cast(Quant, str(raw["quant"])),
            texture_width=_as_int(raw["texture_width"], "texture_width", path, 1),
            node_count=_as_int(raw["node_count"], "node_count", path, 1),
            inner_node_count=_as_int(raw["inner_node_count"], "inner_node_count", path, 1),
            level_nodes=tuple((int(a), int(b)) for a, b in raw["level_nodes"]),
            scales=tuple(tuple(float(v) for v in row) for row in raw["scales"]),
            coeff_textures=tuple(CoeffTexture.from_json(t) for t in raw["coeff_textures"]),
            color_transform=cast(ColorTransform, str(raw["color_transform"])),
            blobs=blobs,
            transform=transform,
            nodata=nodata,
            selection=dict(raw.get("selection", {})),
            stats=dict(raw.get("stats", {})),
            extra=dict(raw.get("extra", {})),
            version=version,
            page_size=_as_int(raw["page_size"], "page_size", path, 1) if version >= 4 else 0,
            fine_levels=_as_int(raw["fine_levels"], "fine_levels", path) if version >= 5 else 0,
            fine_textures=tuple(CoeffTexture.from_json(t) for t in raw["fine_textures"])
            if version >= 5
            else (),
        )
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, ContainerError):
            raise
        raise _fail(path, f"malformed manifest ({type(exc).__name__}: {exc})") from None
    check_manifest(m, path)
    return m


def check_manifest(m: Manifest, path: object = "<container>") -> None:
    """Check that the manifest describes a tree this module's readers can walk safely."""
    dims = m.dims
    if not 1 <= dims <= MAX_DIMS or not 1 <= m.channels <= MAX_CHANNELS:
        raise _fail(path, f"unsupported shape {m.shape} x {m.channels} channels")
    if m.kind not in KINDS or m.quant not in QUANTS:
        raise _fail(path, f"unknown kind {m.kind!r} or quantization {m.quant!r}")
    if len(m.axes) != dims or len(m.channel_names) != m.channels:
        raise _fail(path, "axes / channel_names do not match shape / channels")
    if m.levels != level_count(m.shape) or not 0 <= m.base_levels <= m.levels:
        raise _fail(path, f"levels {m.levels} / base_levels {m.base_levels} do not fit {m.shape}")
    z = m.zero_nodes
    expected_start = z
    if len(m.level_nodes) != m.levels - m.base_levels:
        raise _fail(path, "level_nodes does not list one range per node level")
    for i, (start, end) in enumerate(m.level_nodes):
        if start != expected_start or end < start or (i == 0 and end - start != _roots(m)):
            raise _fail(path, f"node level {m.base_levels + i} range [{start}, {end}) is invalid")
        if i > 0 and (end - start) % z:
            raise _fail(path, f"node level {m.base_levels + i} is not a whole number of groups")
        expected_start = end
    if m.node_count != expected_start:
        raise _fail(path, f"node_count {m.node_count} != {expected_start}")
    inner = m.level_nodes[-1][0] if m.level_nodes else z
    if m.inner_node_count != inner:
        raise _fail(path, f"inner_node_count {m.inner_node_count} != {inner}")
    w = m.texture_width
    if w & (w - 1):
        raise _fail(path, f"texture_width {w} is not a power of two")
    if m.color_transform not in COLOR_TRANSFORMS or (
        m.color_transform == "opponent" and m.channels < 3
    ):
        raise _fail(path, f"color transform {m.color_transform!r} does not fit the channels")
    if m.nodata is not None and (
        m.channels < 2
        or m.channel_names[-1] != "valid"
        or (m.color_transform == "opponent" and m.data_channels < 3)
    ):
        raise _fail(path, "nodata needs a last channel 'valid' beside the data channels")
    if len(m.scales) != len(m.level_nodes) or any(len(r) != m.coefficients for r in m.scales):
        raise _fail(path, "scales must be one row of K values per node level")
    if not 0 <= m.fine_levels <= len(m.level_nodes) or (m.fine_levels and m.quant != "u8"):
        raise _fail(
            path,
            f"fine_levels {m.fine_levels} needs quant u8 and at most"
            f" {len(m.level_nodes)} node levels (quant {m.quant})",
        )
    covered = 0
    for t in m.coeff_textures:
        if t.first != covered or not 1 <= t.components <= 4 or not 0 <= t.levels <= m.coarse_levels:
            raise _fail(path, f"coefficient texture {t.blob!r} is invalid")
        rows = -(-m.nodes_through(t.levels) // w)
        _check_node_blob(m, t.blob, QUANT_DTYPE[m.quant], t.components, w, rows, path)
        covered += t.components
    if covered != m.coefficients:
        raise _fail(path, "coefficient textures do not cover the K coefficients")
    check_fine_textures(m, path)
    words = tree.word_count(m.inner_node_count)
    cw = m.blobs["children"].width if "children" in m.blobs else 0
    if cw < 1 or cw & (cw - 1):
        raise _fail(path, "children blob missing or of bad width")
    _check_node_blob(m, "children", "<u4", 2, cw, -(-words // cw), path)
    if "base" not in m.blobs:
        raise _fail(path, "no base blob")
    base = m.blobs["base"]
    sizes = [
        4 * m.channels * int(np.prod(base_texture_size(m.level_shape(lv))))
        for lv in range(m.base_levels + 1)
    ]
    if base.dtype != "<f4" or base.nbytes != sum(sizes) or len(base.level_ranges) != len(sizes):
        raise _fail(path, "base blob does not hold the base pyramid")
    for name, expected in expected_level_ranges(m).items():
        if m.blobs[name].level_ranges != expected:
            raise _fail(path, f"blob {name}: level_ranges do not match the levels it holds")
    spans = sorted((s.offset, s.offset + s.nbytes, n) for n, s in m.blobs.items())
    for (_, a1, n0), (b0, _, n1) in zip(spans, spans[1:], strict=False):
        if a1 > b0:
            raise _fail(path, f"blobs {n0} and {n1} overlap")
    for name, spec in m.blobs.items():
        if spec.offset % ALIGN or spec.nbytes < 0:
            raise _fail(path, f"blob {name} is not aligned")
    check_pages_shape(m, path)


def check_fine_textures(m: Manifest, path: object = "<container>") -> None:
    """Version 5: the fine textures are ``fine0, fine1, ...``, each beside the coefficient
    texture of its class (same ``first`` and ``components``, which covers every coarse
    level), in the order of those, for 1 .. ``fine_levels`` levels, and each blob is an
    unsigned 8-bit texture of ``texture_width`` holding its rows two a texel."""
    w = m.texture_width
    by_first = {t.first: t for t in m.coeff_textures}
    last = -1
    for i, f in enumerate(m.fine_textures):
        t = by_first.get(f.first)
        if (
            f.blob != f"fine{i}"
            or t is None
            or f.first <= last
            or f.components != t.components
            or t.levels != m.coarse_levels
            or not 1 <= f.levels <= m.fine_levels
        ):
            raise _fail(path, f"fine texture {f.blob!r} does not match the coefficient textures")
        last = f.first
        rows = max(-(-m.fine_texels(f.levels) // w), 1)
        _check_node_blob(m, f.blob, FINE_DTYPE, f.components, w, rows, path)
    if m.fine_levels and not m.fine_textures:
        raise _fail(path, f"fine_levels {m.fine_levels} without fine textures")
    named = {f.blob for f in m.fine_textures}
    if any(n.startswith("fine") and n not in named for n in m.blobs):
        raise _fail(path, "a fine blob that no fine texture names")


def fine_texel_range(m: Manifest, nodes: tuple[int, int]) -> tuple[int, int]:
    """The texels ``[start, end)`` of a fine blob holding node rows ``nodes`` (rows at or
    after :attr:`Manifest.fine_start`)."""
    start, end = nodes
    s = m.fine_start
    return (max(start - s, 0) >> 1, -(-max(end - s, 0) // 2))


def check_pages_shape(m: Manifest, path: object = "<container>") -> None:
    """Version 4: ``page_size`` a power of two in :data:`PAGE_SIZES`, and per blob one
    digest of :data:`PAGE_DIGEST_BYTES` (lower-case hex) per page; before version 4 none.
    Every blob's ``sha256`` is 64 lower-case hex digits."""
    lo, hi = PAGE_SIZES
    ps = m.page_size
    if m.version >= 4 and (not lo <= ps <= hi or ps & (ps - 1)):
        raise _fail(path, f"page_size {ps} is not a power of two in {lo}..{hi}")
    for name, spec in m.blobs.items():
        if not isinstance(spec.sha256, str) or not _HEX64.fullmatch(spec.sha256):
            raise _fail(path, f"blob {name}: sha256 is not 64 hex digits")
        pages = -(-spec.nbytes // ps) if m.version >= 4 else 0
        if (
            not isinstance(spec.pages, str)
            or len(spec.pages) != 2 * PAGE_DIGEST_BYTES * pages
            or not _HEX.fullmatch(spec.pages)
        ):
            raise _fail(
                path,
                f"blob {name}: page digests must be {pages} x {2 * PAGE_DIGEST_BYTES} hex digits",
            )


def expected_level_ranges(m: Manifest) -> dict[str, tuple[tuple[int, int], ...]]:
    """The byte ``[start, end)`` per level of every blob, as the format defines them from
    the node counts and base level sizes (so a manifest's ``level_ranges`` lie within the
    blob, ascend, and hold exactly the levels they name)."""
    sizes = [
        4 * m.channels * int(np.prod(base_texture_size(m.level_shape(lv))))
        for lv in range(m.base_levels + 1)
    ]
    offsets = np.cumsum([0, *sizes]).tolist()
    out = {"base": tuple(zip(offsets[:-1], offsets[1:], strict=True))}
    words = [tree.word_range(r) for r in m.level_nodes[:-1]]
    out["children"] = tuple((a * tree.WORD_BYTES, b * tree.WORD_BYTES) for a, b in words)
    for t in m.coeff_textures:
        texel = t.components * np.dtype(QUANT_DTYPE[m.quant]).itemsize
        out[t.blob] = tuple((a * texel, b * texel) for a, b in m.level_nodes[: t.levels])
    for f in m.fine_textures:  # version 5: every node level up to its last, coarse ones empty
        spans = [(0, 0)] * m.coarse_levels
        for r in m.level_nodes[m.coarse_levels : m.coarse_levels + f.levels]:
            a, b = fine_texel_range(m, r)
            spans.append((a * f.components, b * f.components))
        out[f.blob] = tuple(spans)
    return out


def check_children(m: Manifest, children: NDArray[Any], path: object = "<container>") -> None:
    """Check the child words (the ``children`` blob, any shape of ``(..., 2)`` uint32)
    against the manifest: each rank is the running popcount of the masks before it, the
    zero group and the last node level have no children, padding is zero, and the
    children of node level ``i`` are exactly the groups of level ``i + 1`` (so every
    child row a reader computes lies in the next level). Vectorised over the words."""
    flat = np.asarray(children).reshape(-1, 2)
    n = tree.word_count(m.inner_node_count)
    if flat.shape[0] < n:
        raise _fail(path, "corrupt children texture (too few child words)")
    mask = flat[:n, 0].astype(np.uint32)
    rank = flat[:n, 1].astype(np.int64)
    if flat[n:].any():
        raise _fail(path, "corrupt children texture (padding is not zero)")
    z = m.zero_nodes
    tail = m.inner_node_count - (n - 1) * tree.WORD_BITS  # valid bits of the last word
    if n and (int(mask[0]) & ((1 << z) - 1) or (tail < tree.WORD_BITS and int(mask[-1]) >> tail)):
        raise _fail(path, "corrupt children texture (children outside the inner nodes)")
    counts = np.bitwise_count(mask).astype(np.int64)
    running = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=running[1:])
    if not np.array_equal(rank, running[:-1]):
        raise _fail(path, "corrupt children texture (ranks are not the running popcount)")

    def groups_before(node: int) -> int:
        w, b = divmod(node, tree.WORD_BITS)
        if w >= n:
            return int(running[n])
        return int(running[w]) + (int(mask[w]) & ((1 << b) - 1)).bit_count()

    first = m.first_group
    for i in range(len(m.level_nodes) - 1):
        stored = (m.level_nodes[i + 1][1] - first) // z
        if groups_before(m.level_nodes[i][1]) != stored:
            raise _fail(
                path,
                f"corrupt children texture (node level {m.base_levels + i} has children"
                f" outside node level {m.base_levels + i + 1})",
            )


def _roots(m: Manifest) -> int:
    return int(np.prod(m.level_shape(m.base_levels)))


def _check_node_blob(
    m: Manifest, name: str, dtype: str, comps: int, width: int, height: int, path: object
) -> None:
    spec = m.blobs.get(name)
    if spec is None:
        raise _fail(path, f"no {name} blob")
    itemsize = np.dtype(dtype).itemsize
    if (
        spec.dtype != dtype
        or spec.components != comps
        or spec.width != width
        or spec.height != height
        or spec.nbytes != width * height * comps * itemsize
    ):
        raise _fail(path, f"blob {name} does not match the node layout")


class BlobSource(Protocol):
    """What the decoders and the renderer read: a manifest, its blobs, and ``require``.

    :class:`Container` (a file or buffer, every byte present) and the render client's
    ``RemoteContainer`` (bytes fetched as views need them) implement it."""

    @property
    def manifest(self) -> Manifest: ...

    @property
    def path(self) -> object: ...

    def require(self, level: int, view: View | None = None) -> None:
        """Make the bytes that render ``level`` (of ``view`` only, when given) readable."""

    def blob_bytes(self, name: str) -> memoryview:
        """The raw bytes of blob ``name``."""
        ...

    def blob(self, name: str) -> NDArray[Any]:
        """Blob ``name`` as an array (see :meth:`Container.blob`)."""
        ...

    def base_level(self, level: int) -> NDArray[np.float32]:
        """Base pyramid level ``level`` as ``(*S[level], C)`` float32."""
        ...


class Container:
    """A readable container: a manifest plus its blobs (from a file or from memory); a
    :class:`BlobSource`.

    Blobs are checked against the manifest's sha256 on first access.
    """

    def __init__(self, manifest: Manifest, buffer: Any, path: object = "<memory>") -> None:
        self.manifest = manifest
        self.path = path
        self._buffer = buffer
        self._verified: set[str] = set()

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> Container:
        """Open and validate a ``.wct`` file (memory-mapped, read-only)."""
        p = Path(path)
        try:
            with open(p, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                if size < HEADER.size:
                    raise _fail(p, f"truncated: {size} bytes is shorter than the header")
                buffer = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except OSError as exc:
            raise ContainerError(f"{p}: cannot read ({exc.strerror or exc})") from None
        return cls.from_buffer(buffer, p)

    @classmethod
    def from_buffer(cls, buffer: Any, path: object = "<memory>") -> Container:
        """Validate a whole container held in ``buffer`` (bytes, mmap or memoryview)."""
        view = memoryview(buffer)
        if len(view) < HEADER.size:
            raise _fail(path, "truncated: shorter than the header")
        magic, version, header_size, m_off, m_size, m_sha = HEADER.unpack_from(view, 0)
        if magic != MAGIC:
            raise _fail(path, "not a wavetex container (bad magic)")
        if version not in READ_VERSIONS:
            raise _unsupported(path, version)
        if header_size != HEADER.size or m_off != HEADER.size or m_off + m_size > len(view):
            raise _fail(path, "truncated or corrupt header")
        if m_size > MAX_MANIFEST_BYTES:
            raise _fail(path, f"manifest of {m_size} bytes, more than {MAX_MANIFEST_BYTES}")
        raw = bytes(view[m_off : m_off + m_size])
        if hashlib.sha256(raw).digest() != m_sha:
            raise _fail(path, "corrupt manifest (sha256 mismatch)")
        try:
            decoded = json.loads(raw)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise _fail(path, f"corrupt manifest ({exc})") from None
        manifest = parse_manifest(decoded, path)
        if manifest.version != version:
            raise _fail(path, f"header version {version} != manifest version {manifest.version}")
        spans = sorted((s.offset, s.offset + s.nbytes) for s in manifest.blobs.values())
        if spans[-1][1] != len(view):
            raise _fail(path, f"truncated or padded: {len(view)} bytes, expected {spans[-1][1]}")
        # Padding is zero by definition, so no byte of the file goes unchecked.
        gaps = zip(
            [m_off + m_size] + [e for _, e in spans[:-1]], [o for o, _ in spans], strict=True
        )
        for lo, hi in gaps:
            if lo > hi or any(view[lo:hi]):
                raise _fail(path, "corrupt container (bytes between blobs)")
        container = cls(manifest, buffer, path)
        check_children(manifest, container.blob("children"), path)
        return container

    def require(self, level: int, view: View | None = None) -> None:
        """Make the bytes that render ``level`` (of ``view``: a region, where the container
        knows one) readable. Every byte of a file or buffer already is; a container that
        streams its bytes (the render client's remote container) fetches them here."""

    def blob_bytes(self, name: str) -> memoryview:
        """The raw bytes of blob ``name``, checked on first access against its sha256 and
        (version 4) its page digests."""
        spec = self.manifest.blobs.get(name)
        if spec is None:
            raise KeyError(name)
        data = memoryview(self._buffer)[spec.offset : spec.offset + spec.nbytes]
        if name not in self._verified:
            if hashlib.sha256(data).hexdigest() != spec.sha256:
                raise _fail(self.path, f"blob {name} is corrupt (sha256 mismatch)")
            ps = self.manifest.page_size
            if ps and page_digests(data, ps) != spec.pages:  # so partial readers agree
                raise _fail(self.path, f"blob {name}: its page digests do not match its bytes")
            self._verified.add(name)
        return data

    def blob(self, name: str) -> NDArray:
        """Node blobs as ``(height, width, components)``; ``base`` (a pyramid of textures,
        see :meth:`base_level`) as ``(texels, components)``."""
        spec = self.manifest.blobs[name]
        flat = np.frombuffer(self.blob_bytes(name), dtype=np.dtype(spec.dtype))
        if name == "base":
            return flat.reshape(-1, spec.components)
        shape = (spec.height, spec.width, spec.components)
        return flat.reshape((spec.depth, *shape) if spec.depth > 1 else shape)

    def base_level(self, level: int) -> NDArray[np.float32]:
        """The base pyramid level ``level`` (0..b) as ``(*S[level], C)`` float32."""
        m = self.manifest
        start, end = m.blobs["base"].level_ranges[level]
        texels = np.frombuffer(self.blob_bytes("base")[start:end], dtype="<f4")
        return from_base_texture(texels.reshape(-1, m.channels), m.level_shape(level))


def node_blob_spec(array: NDArray, texel_ranges: Sequence[tuple[int, int]]) -> dict[str, Any]:
    """Upload facts of a texture ``(height, width, comps)``, with per-level byte ranges from
    texel ranges ``[start, end)`` (clipped to the texture)."""
    height, width, comps = array.shape
    texel = comps * array.dtype.itemsize
    limit = height * width
    ranges = tuple((min(a, limit) * texel, min(b, limit) * texel) for a, b in texel_ranges)
    dtype = array.dtype.newbyteorder("<").str if array.dtype.itemsize > 1 else array.dtype.str
    return {
        "dtype": dtype,
        "components": comps,
        "width": width,
        "height": height,
        "gl_internal_format": _GL_FORMATS[dtype][comps - 1],
        "level_ranges": ranges,
    }


def new_file_mode() -> int:
    """The mode a new file gets from ``open()`` under the current umask (mkstemp's temporary
    files are 0600, and a user's outputs should not be)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def write_container(
    path: str | os.PathLike[str], manifest: Manifest, blobs: dict[str, NDArray]
) -> None:
    """Write ``manifest`` and ``blobs`` atomically (temporary file, fsync, rename).

    The blob offsets and hashes in ``manifest`` are recomputed here.
    """
    data = serialize_container(manifest, blobs)
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=p.parent or ".")
    os.chmod(tmp, new_file_mode())
    try:
        with os.fdopen(fd, "wb") as f:
            for chunk in data:
                f.write(chunk)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def finalize_manifest(manifest: Manifest, blobs: dict[str, NDArray]) -> tuple[Manifest, bytes]:
    """Fill in blob offsets, sizes and hashes; return the manifest and its JSON bytes."""
    if manifest.version >= 4 and not manifest.page_size:
        total = sum(int(np.asarray(a).nbytes) for a in blobs.values())
        manifest = Manifest(**{**manifest.__dict__, "page_size": page_size_for(total)})
    facts: dict[
        str, dict[str, Any]
    ] = {}  # hashed once: only the offsets depend on the manifest's length
    for name, array in blobs.items():
        buf = np.ascontiguousarray(array).view(np.uint8)
        facts[name] = {
            "nbytes": int(buf.size),
            "sha256": hashlib.sha256(buf.data).hexdigest(),
            "pages": page_digests(buf.data, manifest.page_size) if manifest.version >= 4 else "",
        }
    return _place_blobs(manifest, facts)


def _place_blobs(manifest: Manifest, facts: dict[str, dict[str, Any]]) -> tuple[Manifest, bytes]:
    """The manifest with each blob's ``facts`` (nbytes, sha256, pages) and its offset, in
    the order of ``facts``; and its JSON bytes."""
    specs = dict(manifest.blobs)
    raw = b""
    for _ in range(3):  # offsets depend on the manifest's length; converges in two rounds
        offset = _align(HEADER.size + len(raw))
        for name in facts:
            specs[name] = BlobSpec(**{**asdict(specs[name]), **facts[name], "offset": offset})
            offset = _align(offset + facts[name]["nbytes"])
        manifest = Manifest(**{**manifest.__dict__, "blobs": specs})
        new_raw = json.dumps(manifest.to_json(), separators=(",", ":"), allow_nan=False).encode()
        if new_raw == raw:
            break
        raw = new_raw
    return manifest, raw


def serialize_container(manifest: Manifest, blobs: dict[str, NDArray]) -> list[bytes | memoryview]:
    """The container's bytes as a list of chunks (header, manifest, padding, blobs)."""
    manifest, raw = finalize_manifest(manifest, blobs)
    header = HEADER.pack(
        MAGIC, manifest.version, HEADER.size, HEADER.size, len(raw), hashlib.sha256(raw).digest()
    )
    chunks: list[bytes | memoryview] = [header, raw]
    pos = HEADER.size + len(raw)
    for name, array in blobs.items():
        spec = manifest.blobs[name]
        chunks.append(b"\0" * (spec.offset - pos))
        chunks.append(np.ascontiguousarray(array).view(np.uint8).data.cast("B"))
        pos = spec.offset + spec.nbytes
    return chunks


STREAM_CHUNK = 16 << 20  # bytes the streamed writer reads at a time: whole pages of any size


def blob_file_facts(path: str | os.PathLike[str], page_size: int) -> dict[str, Any]:
    """The nbytes, sha256 and page digests (``page_size`` 0: none) of the blob whose bytes
    are file ``path``, read :data:`STREAM_CHUNK` bytes at a time (every page size divides
    it, so the digests are :func:`page_digests` of the whole)."""
    sha = hashlib.sha256()
    pages = []
    buf = bytearray(STREAM_CHUNK)
    nbytes = 0
    with open(path, "rb", buffering=0) as f:
        while n := f.readinto(buf):
            view = memoryview(buf)[:n]
            sha.update(view)
            if page_size:
                pages.append(page_digests(view, page_size))
            nbytes += n
    return {"nbytes": nbytes, "sha256": sha.hexdigest(), "pages": "".join(pages)}


def write_container_files(
    path: str | os.PathLike[str],
    manifest: Manifest,
    blob_files: Mapping[str, str | os.PathLike[str]],
) -> Manifest:
    """Write the container of ``manifest`` whose blobs are files (``blob_files``: name ->
    a file of exactly the blob's bytes, in the container's blob order) atomically, as
    :func:`write_container` does (temporary file beside ``path``, fsync, rename; nothing
    left on failure), with the same bytes as ``write_container`` of those blobs as arrays;
    the client holds no blob: hashes and page digests are computed reading the files a
    chunk at a time, and the bytes are copied file to file. Returns the written manifest
    (offsets, sizes, hashes filled in)."""
    if manifest.version >= 4 and not manifest.page_size:
        total = sum(os.stat(f).st_size for f in blob_files.values())
        manifest = Manifest(**{**manifest.__dict__, "page_size": page_size_for(total)})
    page_size = manifest.page_size if manifest.version >= 4 else 0
    facts = {name: blob_file_facts(f, page_size) for name, f in blob_files.items()}
    if page_size == 0:
        for fact in facts.values():
            fact["pages"] = ""
    manifest, raw = _place_blobs(manifest, facts)
    header = HEADER.pack(
        MAGIC, manifest.version, HEADER.size, HEADER.size, len(raw), hashlib.sha256(raw).digest()
    )
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=p.parent or ".")
    os.chmod(tmp, new_file_mode())
    try:
        with os.fdopen(fd, "wb", buffering=0) as out:  # unbuffered: the copies move its position
            _write_all(out.fileno(), header + raw)
            pos = HEADER.size + len(raw)
            for name, f in blob_files.items():
                spec = manifest.blobs[name]
                _write_all(out.fileno(), b"\0" * (spec.offset - pos))
                with open(f, "rb", buffering=0) as src:
                    _copy_file(src.fileno(), out.fileno(), spec.nbytes)
                pos = spec.offset + spec.nbytes
            os.fsync(out.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return manifest


def _copy_file(src: int, dst: int, nbytes: int) -> None:
    """``nbytes`` from file descriptor ``src`` to ``dst`` (each at its position), in the
    kernel where it can (no user-space buffer), else a chunk at a time."""
    left = nbytes
    kernel = hasattr(os, "copy_file_range")
    while left:
        n = 0
        if kernel:
            try:
                n = os.copy_file_range(src, dst, min(left, 1 << 30))
            except OSError:  # not between these files: copy through a buffer
                kernel = False
                continue
        else:
            chunk = os.read(src, min(left, STREAM_CHUNK))
            _write_all(dst, chunk)
            n = len(chunk)
        if n == 0:
            raise OSError(f"blob file ended {left} bytes short")
        left -= n


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def container_from_blobs(manifest: Manifest, blobs: dict[str, NDArray]) -> Container:
    """An in-memory :class:`Container` with exactly the bytes a file would hold."""
    return Container.from_buffer(b"".join(serialize_container(manifest, blobs)))


def _align(n: int) -> int:
    return -(-n // ALIGN) * ALIGN
