"""Format version 5: the finest node levels at 4 bits ("fine levels", docs/format.md).

The numpy decoder (dense decode, the point walk compiled and in numpy, a level prefix's
reader) is held to the float64 reference walk of ``wavetex.check.reference``, which
unpacks the nibbles on its own, within that walk's per-point float32 bound
(docs/error_budget.md); the bytes, the refusals of a bad manifest and the old versions are
checked beside."""

from __future__ import annotations

import hashlib
import json
import struct
from functools import cache

import numpy as np
import pytest

from tests.encoder.strategies import make_data
from wavetex.check.reference import reference_sample
from wavetex.encoder.container import (
    FORMAT_VERSION,
    HEADER,
    Container,
    ContainerError,
    container_from_blobs,
    parse_manifest,
)
from wavetex.encoder.decoder import TreeReader, decode, sample, unpack_nibbles
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.errors import InputError
from wavetex.encoder.packing import pack_nibbles
from wavetex.encoder.plan import level_prefix, region_plan
from wavetex.encoder.quantization import fine_step

# name: (shape, channels, pattern, options): u8 with a threshold, so that most groups are
# stored and every fine level has nodes
CASES = {
    "2d-rgb-opponent": ((61, 47), 3, "noise", {"threshold": 8.0}),
    "2d-rgb-chroma-cut": ((96, 80), 3, "smooth", {"threshold": 5.0}),
    "2d-one-channel": ((37, 53), 1, "noise", {"threshold": 4.0}),
    "2d-rgba": ((40, 33), 4, "noise", {"threshold": 6.0}),
    "3d-two-channels": ((13, 9, 7), 2, "noise", {"threshold": 4.0}),
    "4d-three-channels": ((7, 5, 6, 4), 3, "smooth", {"threshold": 2.0, "color": "none"}),
}


@cache
def _encoded(name: str, fine: int, base: int = 0):
    shape, channels, pattern, extra = CASES[name]
    data = make_data(shape, channels, "uint8", pattern, 3)
    options = EncodeOptions(quant="u8", base_levels=base, fine_levels=fine, **extra)
    return data, encode(data, options)


def _points(dims: int, count: int = 500, seed: int = 2) -> np.ndarray:
    pts = np.random.default_rng(seed).random((count, dims))
    pts[:4] = np.array([[0.0], [1.0], [0.5], [0.999]])
    return pts


@pytest.mark.parametrize("fine", [1, 2])
@pytest.mark.parametrize("name", CASES)
def test_numpy_decoder_is_the_reference_walk(name: str, fine: int):
    """At every level: the numpy walks (compiled and numpy), the dense decode and a level
    prefix's reader against the float64 walk, within its per-point float32 bound."""
    data, enc = _encoded(name, fine)
    m = enc.manifest
    assert m.version == FORMAT_VERSION == 5 and m.fine_levels == fine
    assert m.fine_textures and all(f.blob.startswith("fine") for f in m.fine_textures)
    c = enc.container()
    reader = TreeReader(c)
    pts = _points(m.dims)
    for level in range(m.levels + 1):
        ref = reference_sample(c, pts, level, "nearest")
        for fast in (False, True):
            got = sample(reader, pts, level, "nearest", fast=fast).astype(np.float64)
            assert (np.abs(got - ref.values) <= ref.bound).all(), (name, level, fast)
        lin = reference_sample(c, pts, level, "linear")
        got = sample(reader, pts, level, "linear").astype(np.float64)
        assert (np.abs(got - lin.values) <= lin.bound).all(), (name, level)
        grid = decode(reader, level)
        size = np.array(m.level_shape(level))
        t = np.clip(np.floor(pts * m.shape / 2 ** (m.levels - level)).astype(int), 0, size - 1)
        assert (np.abs(grid[tuple(t.T)] - ref.values) <= ref.bound).all(), (name, level)
        prefix = TreeReader(c, level)
        np.testing.assert_array_equal(sample(prefix, pts, level), sample(reader, pts, level))


def test_the_cases_cover_chroma_cuts_and_classes():
    """A chroma class that stops inside the fine part (a fine texture of fewer levels) and
    one that stops before it (no fine texture of its own)."""
    _, cut2 = _encoded("2d-rgb-chroma-cut", 2)
    m = cut2.manifest
    assert m.selection["chroma_cut"] == 1
    assert [f.levels for f in m.fine_textures] == [2, 1, 1]
    _, cut1 = _encoded("2d-rgb-chroma-cut", 1)
    assert cut1.manifest.selection["chroma_cut"] == 1
    assert [(f.first, f.levels) for f in cut1.manifest.fine_textures] == [(0, 1)]
    assert [t.levels for t in cut1.manifest.coeff_textures] == [m.coarse_levels + 1] * 3


@pytest.mark.parametrize("name", CASES)
def test_fine_levels_take_fewer_bytes_at_the_same_threshold(name: str):
    """Half a byte per fine coefficient instead of one: fewer GPU bytes with fine levels
    (the 4D case's two fine levels fill the same whole texture rows as one: equal)."""
    sizes = [_encoded(name, fine)[1].manifest.stats["gpu_bytes"] for fine in (0, 1, 2)]
    assert sizes[0] > sizes[1] >= sizes[2], sizes


def pink_noise(n: int, seed: int = 1, alpha: float = 1.2) -> np.ndarray:
    """``(n, n, 3)`` uint8 with the spectrum of a photograph (amplitude ~ 1/f**alpha, the
    channels correlated): detail at every scale, most of it fine and small."""
    rng = np.random.default_rng(seed)
    f = np.hypot(np.fft.fftfreq(n)[:, None], np.fft.rfftfreq(n)[None, :])
    f[0, 0] = 1.0

    def spectrum() -> np.ndarray:
        return rng.standard_normal(f.shape) + 1j * rng.standard_normal(f.shape)

    common = spectrum()
    x = np.stack(
        [np.fft.irfft2((common + 0.3 * spectrum()) / f**alpha, s=(n, n)) for _ in range(3)], -1
    )
    x = (x - x.mean()) / x.std()
    return np.clip(np.rint(128 + 40 * x), 0, 255).astype(np.uint8)


def test_at_a_target_ratio_fine_levels_are_more_accurate():
    """On a photo-like image at 3.56 bits per texel: the bytes the fine levels free buy
    more groups than their 4-bit rounding costs (measured here: 0 -> 1 -> 2 levels about
    +1 and +2.5 dB on 256**2; the aerial photos: docs/format.md "Version 5"). Not so on
    ``smooth_noise`` (band-limited: its finest levels hold little): 47.72 / 47.70 dB at
    512**2 for 0 / 1 fine levels."""
    img = pink_noise(256)
    psnr = {}
    for fine in (0, 1, 2):
        enc = encode(img, EncodeOptions(target_ratio=24 / 3.56, quant="u8", fine_levels=fine))
        assert enc.manifest.stats["ratio"] >= 24 / 3.56
        psnr[fine] = enc.manifest.stats["psnr"]
    assert psnr[2] > psnr[1] + 0.5 and psnr[1] > psnr[0] + 0.5, psnr


def test_nibbles_pack_two_a_byte_and_sign_extend():
    """Row 2m in the low nibble, 2m+1 in the high one, two's complement; a nibble 8 (never
    written) reads as -8; an odd count leaves a zero high nibble."""
    q = np.array([[-7, 7], [1, -1], [0, 3], [-3, 0], [5, -6]], np.int8)
    packed = pack_nibbles(q, 4)
    assert packed.shape == (1, 4, 2) and packed.dtype == np.uint8
    flat = packed.reshape(-1, 2)
    assert flat[0].tolist() == [(-7 & 15) | (1 << 4), 7 | ((-1 & 15) << 4)]
    assert flat[2].tolist() == [5, (-6 & 15)] and not flat[3:].any()
    np.testing.assert_array_equal(unpack_nibbles(flat, 5), q)
    np.testing.assert_array_equal(
        unpack_nibbles(np.array([[0x88, 0x7F]], np.uint8), 2).T, [[-8, -8], [-1, 7]]
    )


def test_a_nibble_of_minus_8_reads_alike_in_both_walks():
    """A fine blob byte rewritten to hold nibbles 8 (-8): the numpy decoder and the
    reference walk read it the same way (both within the bound of each other)."""
    _, enc = _encoded("2d-one-channel", 1)
    blobs = dict(enc.blobs)
    fine = blobs["fine0"].copy()
    fine.reshape(-1)[:64] = 0x88
    blobs["fine0"] = fine
    c = container_from_blobs(enc.manifest, blobs)
    m = c.manifest
    pts = _points(m.dims)
    ref = reference_sample(c, pts)
    got = sample(c, pts, fast=False).astype(np.float64)
    assert (np.abs(got - ref.values) <= ref.bound).all()
    assert not np.array_equal(decode(c), decode(enc.container()))


def test_fine_step_minimises_the_squared_error():
    """The 4-bit step beats peak / 7 on peaked (Laplacian) values, and no step of a fine
    grid does better by more than a little (the search's grid and refinement)."""
    x = np.random.default_rng(0).laplace(0, 1, 20000).astype(np.float32)
    x[0] = 40.0  # one outlier: peak / 7 would waste the levels

    def err(step: float) -> float:
        q = np.clip(np.rint(x / np.float32(step)), -7, 7)
        return float(((x - q * np.float32(step)) ** 2).sum())

    step = fine_step(x)
    assert err(step) < 0.5 * err(40.0 / 7)
    best = min(err(s) for s in np.geomspace(40 / 7 / 64, 40 / 7, 2000))
    assert err(step) <= best * 1.01
    assert fine_step(np.zeros(10, np.float32)) == 0.0


def _manifest_json(raw: bytes) -> dict:
    _, _, _, m_off, m_size, _ = HEADER.unpack_from(raw, 0)
    return json.loads(raw[m_off : m_off + m_size])


def _with_manifest(raw: bytes, manifest: dict, version: int) -> bytes:
    """``raw`` with ``manifest`` (same length after padding with spaces) and ``version``."""
    _, _, _, m_off, m_size, _ = HEADER.unpack_from(raw, 0)
    text = json.dumps(manifest, separators=(",", ":")).encode()
    assert len(text) <= m_size
    text = text + b" " * (m_size - len(text))
    out = bytearray(raw)
    out[m_off : m_off + m_size] = text
    struct.pack_into("<I", out, 8, version)
    out[32:64] = hashlib.sha256(text).digest()
    return bytes(out)


def _bytes(enc) -> bytes:
    from wavetex.encoder.container import serialize_container

    return b"".join(bytes(c) for c in serialize_container(enc.manifest, enc.blobs))


def test_bad_fine_levels_or_textures_are_refused():
    """Each in one line (ContainerError): more fine levels than node levels, fine levels
    with another quantization, the fine levels changed (the coefficient textures then
    reach into them, or the blobs do not fit), a fine texture that names another blob,
    covers other coefficients, no level or more than the fine levels, or is missing."""
    _, enc = _encoded("2d-rgb-chroma-cut", 2)
    raw = enc.manifest.to_json()
    parse_manifest(raw)  # as written: fine
    nodes = len(raw["level_nodes"])
    fine = raw["fine_textures"]
    bad = {
        "fine_levels": [
            {"fine_levels": nodes + 1},
            {"fine_levels": -1},
            {"fine_levels": 1},
            {"fine_levels": 3},
            {"quant": "f16"},
            {"fine_levels": "2"},
        ],
        "fine texture": [
            {"fine_textures": [["fine9", *fine[0][1:]], *fine[1:]]},
            {"fine_textures": [["fine0", 1, 3, 2], *fine[1:]]},
            {"fine_textures": [["fine0", 0, 3, 0], *fine[1:]]},
            {"fine_textures": [["fine0", 0, 3, 3], *fine[1:]]},
            {"fine_textures": [fine[1], fine[0], fine[2]]},
            {"fine_textures": fine[:1]},
        ],
        "without fine textures": [{"fine_textures": []}],
    }
    for words, changes in bad.items():
        for change in changes:
            with pytest.raises(ContainerError) as info:
                parse_manifest({**raw, **change})
            message = str(info.value)
            assert "\n" not in message
            assert any(w in message for w in (words, "coefficient texture", "fine", "blob")), (
                change,
                message,
            )
    # a whole file with a changed fine_levels: refused on open
    data = _bytes(enc)
    manifest = _manifest_json(data)
    with pytest.raises(ContainerError):
        Container.from_buffer(_with_manifest(data, {**manifest, "fine_levels": 1}, 5))


def test_version_4_containers_still_read_and_decode():
    """A container without fine levels written as version 4 (no fine fields) reads and
    decodes as before; a version 4 manifest's fine fields are ignored (they did not
    exist), so the version 5 decode of the same file is the same."""
    _, enc = _encoded("2d-rgb-opponent", 0)
    data = _bytes(enc)
    manifest = _manifest_json(data)
    old = {k: v for k, v in manifest.items() if k not in ("fine_levels", "fine_textures")}
    c = Container.from_buffer(_with_manifest(data, {**old, "version": 4}, 4))
    assert c.manifest.version == 4 and c.manifest.fine_levels == 0
    assert "fine_levels" not in c.manifest.to_json()
    np.testing.assert_array_equal(decode(c), decode(enc.container()))
    with pytest.raises(ContainerError, match="fine_levels"):  # version 5 needs the field
        parse_manifest({**old, "version": 5})


def test_plans_fetch_what_the_walk_reads():
    """A level prefix holds the fine blobs only from the first fine level on; a region plan
    of a fine container lies inside the prefix, and its coefficient and fine bytes alone
    (the rest zeroed; the child words kept whole, as the numpy walk checks them all)
    decode the region as the whole container does."""
    _, enc = _encoded("2d-rgb-opponent", 2)
    c = enc.container()
    m = c.manifest
    coarse = m.base_levels + m.coarse_levels
    for level in range(m.levels + 1):
        prefix = level_prefix(m, level)
        for f in m.fine_textures:
            assert (prefix.blobs[f.blob] > 0) == (level > coarse), (level, f.blob)
    level = m.levels
    box = [(0.25, 0.5), (0.5, 0.75)]
    plan = region_plan(c, level, box, gap=0)
    blobs = {}
    for name, array in enc.blobs.items():
        raw = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
        kept = raw.copy() if name in ("base", "children") else np.zeros_like(raw)
        for s, e in plan.ranges.get(name, []):
            assert 0 <= s < e <= plan.prefix.blobs[name]
            kept[s:e] = raw[s:e]
        blobs[name] = kept.view(array.dtype).reshape(array.shape)
    assert any(plan.ranges[f.blob] for f in m.fine_textures)
    partial = TreeReader(_Unchecked(m, blobs))
    pts = np.random.default_rng(4).random((300, 2)) * [0.25, 0.25] + [0.25, 0.5]
    np.testing.assert_array_equal(sample(partial, pts, level), sample(c, pts, level))


class _Unchecked:
    """A blob source of arrays, with no hash checks (a partial fetch's bytes)."""

    def __init__(self, manifest, blobs) -> None:
        self.manifest, self.path, self._blobs = manifest, "<partial>", blobs

    def require(self, level, view=None) -> None:
        pass

    def blob(self, name: str):
        return self._blobs[name]

    def base_level(self, level: int):
        return Container.base_level(self, level)  # type: ignore[arg-type]

    def blob_bytes(self, name: str):
        return memoryview(np.ascontiguousarray(self._blobs[name]).view(np.uint8).reshape(-1))


def test_fine_levels_are_refused_where_not_written():
    """One line each: with f16, lossless or nodata; by the tiled encoder."""
    img = make_data((32, 32), 3, "uint8", "noise", 1)
    img[3, 4] = 0  # a void with nodata 0
    for options, words in (
        (EncodeOptions(quant="f16", threshold=1.0, fine_levels=1), "u8"),
        (EncodeOptions(lossless=True, fine_levels=1), "u8"),
        (EncodeOptions(quant="u8", threshold=1.0, nodata=0.0, fine_levels=1), "nodata"),
        (EncodeOptions(quant="u8", threshold=1.0, fine_levels=-1), "fine levels"),
    ):
        with pytest.raises(InputError, match=words) as info:
            encode(img, options)
        assert "\n" not in str(info.value)
    from wavetex.encoder.tiled import encode_tiled

    with pytest.raises(InputError, match="tiled encoder") as info:
        encode_tiled(img, EncodeOptions(quant="u8", threshold=1.0, fine_levels=1), tile=16)
    assert "\n" not in str(info.value)


def test_more_fine_levels_than_node_levels_are_clipped():
    """A deep base leaves fewer node levels: fine levels are at most those."""
    data = make_data((16, 16), 1, "uint8", "noise", 1)
    enc = encode(data, EncodeOptions(quant="u8", threshold=1.0, base_levels=3, fine_levels=9))
    m = enc.manifest
    assert m.fine_levels == len(m.level_nodes) == 1 and m.coarse_levels == 0
    pts = _points(2)
    ref = reference_sample(enc.container(), pts)
    assert (np.abs(sample(enc.container(), pts) - ref.values) <= ref.bound).all()


def test_auto_picks_the_count_of_least_error_at_a_ratio():
    """``fine_levels="auto"`` at a target ratio: the PSNR of the best fixed count (0, 1 or
    2) to within 0.1 dB, at 8, 3.56 and 2 bits per texel; measured here it is the best
    one each time (the estimate need only rank them)."""
    img = pink_noise(256)
    for ratio in (3.0, 24 / 3.56, 12.0):
        fixed = [
            encode(img, EncodeOptions(target_ratio=ratio, quant="u8", fine_levels=f)).manifest
            for f in (0, 1, 2)
        ]
        auto = encode(img, EncodeOptions(target_ratio=ratio, quant="u8", fine_levels="auto"))
        best = max(m.stats["psnr"] for m in fixed)
        assert auto.manifest.stats["psnr"] >= best - 0.1, (ratio, best, auto.manifest.stats)
        assert auto.manifest.stats["ratio"] >= ratio


def test_auto_at_a_psnr_target_reaches_it_in_fewer_bytes():
    """At a PSNR target, auto reaches it (measured) with fewer bytes than no fine level."""
    img = pink_noise(256)
    plain = encode(img, EncodeOptions(target_psnr=36.0, quant="u8")).manifest.stats
    auto = encode(img, EncodeOptions(target_psnr=36.0, quant="u8", fine_levels="auto"))
    assert auto.manifest.stats["psnr"] >= 36.0 and auto.manifest.fine_levels > 0
    assert auto.manifest.stats["gpu_bytes"] < plain["gpu_bytes"] * 0.9


def test_auto_needs_a_target():
    img = make_data((16, 16), 1, "uint8", "noise", 1)
    with pytest.raises(InputError, match="needs a target"):
        encode(img, EncodeOptions(threshold=1.0, quant="u8", fine_levels="auto"))


def test_export_reads_fine_levels(tmp_path):
    """``wavetex export`` decodes with the numpy decoder, so a fine container exports as
    it decodes (OME-Zarr's finest level: the decode, channels first)."""
    zarr = pytest.importorskip("zarr")
    from wavetex.encoder.export import export_ome_zarr

    _, enc = _encoded("2d-rgb-opponent", 1)
    c = enc.container()
    export_ome_zarr(c, tmp_path / "out.ome.zarr")
    finest = np.asarray(zarr.open_group(str(tmp_path / "out.ome.zarr"), mode="r")["0"])
    np.testing.assert_array_equal(np.moveaxis(finest, 0, -1), decode(c))
