"""Round trips, levels, sampling and measured errors of encode + the reference decoder."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from tests.encoder.strategies import box_level, datasets, make_data, walk_tolerance
from wavetex.encoder.container import Container
from wavetex.encoder.decoder import TreeReader, decode, sample
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.errors import InputError, TargetError
from wavetex.encoder.haar import (
    MAX_ABS,
    forward_level,
    inverse_level,
    level_count,
    sign_matrix,
)


def _base(levels: int, draw_value: int) -> int:
    return draw_value % (levels + 1)


@given(data=datasets(), base=st.integers(0, 20))
def test_lossless_round_trip(data, base):
    levels = level_count(data.shape[:-1])
    enc = encode(data, EncodeOptions(lossless=True, base_levels=_base(levels, base)))
    decoded = decode(enc.container())
    assert decoded.shape == data.shape
    tol = walk_tolerance(data.ndim - 1, levels, float(np.abs(data).max()))
    assert np.abs(decoded.astype(np.float64) - data).max() <= tol


@given(data=datasets(), base=st.integers(0, 20), level=st.integers(0, 20))
def test_decode_at_level_is_box_filtered(data, base, level):
    levels = level_count(data.shape[:-1])
    level = level % (levels + 1)
    enc = encode(data, EncodeOptions(lossless=True, base_levels=_base(levels, base)))
    got = decode(enc.container(), level)
    want = box_level(data, levels, level)
    assert got.shape == want.shape
    tol = walk_tolerance(data.ndim - 1, levels, float(np.abs(data).max()))
    assert np.abs(got - want).max() <= tol


@given(
    data=datasets(),
    base=st.integers(0, 20),
    level=st.integers(0, 20),
    quant=st.sampled_from(["f32", "f16", "u8"]),
    drop=st.floats(0, 0.3),
    seed=st.integers(0, 2**31),
)
def test_sample_agrees_with_decode(data, base, level, quant, drop, seed):
    """Nearest samples are the decoded texels; linear samples blend them as documented."""
    levels = level_count(data.shape[:-1])
    level = level % (levels + 1)
    dims = data.ndim - 1
    threshold = drop * float(np.ptp(data))
    enc = encode(
        data, EncodeOptions(threshold=threshold, quant=quant, base_levels=_base(levels, base))
    )
    reader = TreeReader(enc.container())
    grid = decode(reader, level).astype(np.float64)
    rng = np.random.default_rng(seed)
    pts = np.concatenate([rng.random((200, dims)), np.zeros((1, dims)), np.ones((1, dims))])
    shape = np.array(data.shape[:-1])
    size = np.array(grid.shape[:-1])
    scale = shape / 2 ** (levels - level)
    tol = walk_tolerance(dims, levels, float(np.abs(grid).max()) + float(np.abs(data).max()))

    texel = np.clip(np.floor(pts * scale).astype(int), 0, size - 1)
    near = sample(reader, pts, level, "nearest")
    assert np.abs(near - grid[tuple(texel.T)]).max() <= tol

    t = pts * scale - 0.5
    lo = np.floor(t).astype(int)
    w = t - lo
    want = np.zeros((pts.shape[0], data.shape[-1]))
    for corner in np.ndindex(*([2] * dims)):
        c = np.array(corner)
        tap = np.clip(lo + c, 0, size - 1)
        weight = np.prod(np.where(c == 1, w, 1 - w), axis=1)
        want += weight[:, None] * grid[tuple(tap.T)]
    lin = sample(reader, pts, level, "linear")
    assert np.abs(lin - want).max() <= tol + 1e-6 * float(np.abs(grid).max())

    # a reader of the level's prefix only (the server's tiles): the same walk, bit for bit
    prefix = TreeReader(enc.container(), level)
    np.testing.assert_array_equal(sample(prefix, pts, level, "linear"), lin)
    assert prefix.pointer.shape == (prefix.inner_rows,)  # checked even with no node level
    assert prefix.memory() <= TreeReader(enc.container()).memory()
    m = enc.manifest
    if level > m.base_levels:  # it reads only node levels b .. level - 1
        assert prefix.coeffs.shape[0] == m.nodes_through(level - m.base_levels)


@given(
    data=datasets(),
    quant=st.sampled_from(["f32", "f16", "u8"]),
    mode=st.sampled_from(["threshold", "ratio", "psnr"]),
    value=st.floats(0.05, 1.0),
)
def test_reported_error_is_the_measured_one(tmp_path_factory, data, quant, mode, value):
    """The stats in the manifest are what decoding the written file gives, in float64."""
    options = {
        "threshold": EncodeOptions(threshold=value * float(np.ptp(data)) / 10, quant=quant),
        "ratio": EncodeOptions(target_ratio=1 + 4 * value, quant=quant),
        "psnr": EncodeOptions(target_psnr=20 + 40 * value, quant=quant),
    }[mode]
    try:
        enc = encode(data, options)
    except TargetError:
        assume(False)  # a target this tiny dataset cannot reach: refused (tested below)
    path = tmp_path_factory.mktemp("wct") / "x.wct"
    enc.write(str(path))
    container = Container.open(path)
    stats = container.manifest.stats
    diff = decode(container).astype(np.float64) - data
    rms = math.sqrt(float(np.mean(diff**2)))
    assert stats["rms"] == pytest.approx(rms, rel=1e-9, abs=1e-300)
    assert stats["max_abs_error"] == pytest.approx(float(np.abs(diff).max()), rel=1e-12)
    gpu = sum(s.nbytes for s in container.manifest.blobs.values())
    assert stats["gpu_bytes"] == gpu
    assert stats["ratio"] == pytest.approx(data.nbytes / gpu)
    if mode == "ratio":
        assert stats["ratio"] >= 1 + 4 * value
    if mode == "psnr" and stats["psnr"] is not None:
        assert stats["psnr"] >= 20 + 40 * value


def test_dropped_energy_is_the_squared_error():
    """Selection uses orthonormal magnitudes, so with f32 and no padded boundary the
    predicted squared error of a cut is the measured one, up to rounding."""
    data = (
        make_data((64, 32), 3, "float32", "smooth", 1)
        + make_data((64, 32), 3, "float32", "noise", 2) * 0.01
    )
    rounding = walk_tolerance(2, 6, float(np.abs(data).max()))
    for psnr in (25.0, 30.0, 40.0):
        options = EncodeOptions(target_psnr=psnr, quant="f32", base_levels=1)
        stats = encode(data, options).manifest.stats
        assert stats["psnr"] >= psnr
        assert stats["predicted_rms"] > 10 * rounding
        assert stats["predicted_rms"] == pytest.approx(stats["rms"], rel=1e-3, abs=rounding)


def test_target_ratio_meets_budget_and_prefers_detail():
    data = make_data((128, 96), 3, "uint8", "smooth", 3)
    for ratio in (4.0, 8.0, 16.0):
        enc = encode(data, EncodeOptions(target_ratio=ratio, quant="u8"))
        assert enc.manifest.stats["ratio"] >= ratio
    low = encode(data, EncodeOptions(target_ratio=4.0, quant="u8")).manifest.stats["psnr"]
    high = encode(data, EncodeOptions(target_ratio=16.0, quant="u8")).manifest.stats["psnr"]
    assert low > high


def test_impossible_targets_are_refused():
    data = make_data((20, 20), 1, "uint8", "noise", 4)
    with pytest.raises(TargetError, match="not reachable"):
        encode(data, EncodeOptions(target_ratio=10_000, base_levels=4))
    with pytest.raises(TargetError, match="not a positive"):
        encode(data, EncodeOptions(target_psnr=-3))
    with pytest.raises(TargetError, match="not reachable with --quant u8"):
        encode(
            make_data((20, 20), 1, "float32", "hdr", 5),
            EncodeOptions(target_psnr=150, quant="u8", base_levels=0),
        )
    with pytest.raises(InputError, match="at most one"):
        encode(data, EncodeOptions(target_psnr=30, target_ratio=3))


def test_nonfinite_are_nodata_by_default_or_replaced():
    """Issue 12 changes this: NaN/Inf are no longer refused but are nodata (a mask channel,
    decoded back as NaN); ``nonfinite=VALUE`` still replaces them with VALUE."""
    data = np.ones((6, 7, 2), np.float32)
    data[2, 3, 1] = np.nan
    data[4, 0, 0] = np.inf
    void = np.zeros((6, 7), bool)
    void[2, 3] = void[4, 0] = True
    enc = encode(data, EncodeOptions(lossless=True))
    m = enc.manifest
    assert m.nodata == {"value": None} and m.extra["void_samples"] == 2
    assert (m.channels, m.data_channels, m.channel_names[-1]) == (3, 2, "valid")
    out = decode(enc.container())
    assert out.shape == (6, 7, 2)
    assert np.isnan(out[void]).all() and np.array_equal(out[~void], data[~void])
    enc = encode(data, EncodeOptions(lossless=True, nonfinite=0.0))
    assert enc.manifest.extra["nonfinite_replaced"] == 2 and enc.manifest.nodata is None
    assert decode(enc.container())[2, 3, 1] == 0.0


def _voids(shape: tuple[int, ...], pattern: str, seed: int) -> np.ndarray:
    """``(*shape,)`` bool validity: random holes, one void block, all void, or a corner."""
    rng = np.random.default_rng(seed)
    if pattern == "holes":
        return rng.random(shape) > 0.3
    if pattern == "all-void":
        return np.zeros(shape, bool)
    valid = np.ones(shape, bool)
    lo = [int(rng.integers(0, s)) for s in shape]
    hi = [min(s, a + int(rng.integers(1, 9))) for a, s in zip(lo, shape, strict=True)]
    valid[tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))] = False
    return valid


@given(
    dims=st.integers(1, 4),
    sizes=st.lists(st.integers(1, 40), min_size=4, max_size=4),
    channels=st.integers(1, 3),
    quant=st.sampled_from(["u8", "f16", "f32"]),
    pattern=st.sampled_from(["holes", "block", "all-void"]),
    how=st.sampled_from(["threshold-0", "threshold-huge", "ratio", "psnr"]),
    transform=st.sampled_from(["none", "asinh"]),
    seed=st.integers(0, 2**16),
)
def test_decoded_mask_is_the_source_validity(
    dims, sizes, channels, quant, pattern, how, transform, seed
):
    """With voids, the decoded mask at 0.5 is the source's validity exactly, at every
    threshold and target (even one that stores no detail of the data) and quantization:
    decode and sample return the nodata value exactly at the voids and only there."""
    shape = tuple(min(s, {1: 300, 2: 40, 3: 13, 4: 7}[dims]) for s in sizes[:dims])
    data = make_data(shape, channels, "float32", "noise", seed)
    valid = _voids(shape, pattern, seed)
    assume(not valid.all())
    data[~valid] = -9999.0
    mode = {
        "threshold-0": {"threshold": 0.0},
        "threshold-huge": {"threshold": 1e30},
        "ratio": {"target_ratio": 3.0},
        "psnr": {"target_psnr": 30.0},
    }[how]
    options = EncodeOptions(quant=quant, nodata=-9999.0, transform=transform, **mode)
    try:
        enc = encode(data, options)
    except TargetError:
        assume(False)
        return
    m = enc.manifest
    assert m.nodata == {"value": -9999.0} and m.data_channels == channels
    c = enc.container()
    out = decode(c)
    assert out.shape == (*shape, channels)
    assert np.array_equal((out == -9999.0).all(axis=-1), ~valid)
    assert not (out[valid] == -9999.0).any()
    points = (np.argwhere(np.ones(shape, bool)) + 0.5) / np.array(shape)
    picked = sample(c, points).reshape(*shape, channels)
    assert np.array_equal(picked == -9999.0, out == -9999.0)


def test_four_channels_with_voids_are_refused_in_one_line():
    data = np.ones((8, 8, 4), np.float32)
    data[1, 1, 3] = np.nan
    with pytest.raises(InputError, match="1 void samples in 4-channel data") as info:
        encode(data)
    assert "\n" not in str(info.value)
    assert encode(data, EncodeOptions(nonfinite=0.0)).manifest.nodata is None


def test_nodata_without_voids_adds_no_channel_and_voids_cost_nothing():
    """A nodata value no sample has: no mask. An all-void tile: its groups are empty."""
    rng = np.random.default_rng(4)
    smooth = np.add.outer(np.arange(64.0), np.arange(64.0))[..., None].astype(np.float32)
    plain = encode(smooth, EncodeOptions(nodata=-32768.0, threshold=0.0))
    assert plain.manifest.nodata is None and plain.manifest.channels == 1
    noisy = smooth + rng.random(smooth.shape).astype(np.float32)
    holed = noisy.copy()
    holed[:32, :32] = -32768.0  # one void quadrant: filled, no detail inside it
    enc = encode(holed, EncodeOptions(nodata=-32768.0, threshold=0.0, quant="f32"))
    full = encode(noisy, EncodeOptions(threshold=0.0, quant="f32"))
    assert enc.manifest.nodata == {"value": -32768.0}
    assert enc.manifest.node_count < 0.8 * full.manifest.node_count
    out = decode(enc.container())
    assert (out[:32, :32] == -32768.0).all()
    assert np.abs(out[32:] - holed[32:]).max() < 1e-3


def test_nodata_outside_the_integer_type_marks_nothing():
    """uint8 data with nodata -1 (or 0.5): no sample can equal it, so none is void (a cast
    would have turned -1 into 255)."""
    data = np.full((8, 8, 1), 255, np.uint8)
    data[0, 0] = 0
    for nodata in (-1.0, 0.5, 256.0):
        assert encode(data, EncodeOptions(nodata=nodata)).manifest.nodata is None
    assert encode(data, EncodeOptions(nodata=255.0)).manifest.extra["void_samples"] == 63


def test_transform_auto_rule_and_asinh_round_trip():
    """auto: asinh for BRDFs and float images, none otherwise; asinh decodes in source
    units with a relative error (|x' - x| / (|x| + s)) set by the coded-domain error."""
    hdr = make_data((33, 40), 3, "float32", "hdr", 2)
    u8 = make_data((33, 40), 3, "uint8", "smooth", 2)
    for kind, data, expected in [
        ("image", hdr, "asinh"),
        ("brdf", hdr, "asinh"),
        ("array", hdr, "none"),
        ("image", u8, "none"),
    ]:
        m = encode(data, EncodeOptions(threshold=0.0), kind=kind).manifest
        assert m.transform["type"] == expected, (kind, data.dtype)
    m = encode(hdr, EncodeOptions(threshold=0.0, transform="none"), kind="image").manifest
    assert m.transform == {"type": "none"}
    enc = encode(hdr, EncodeOptions(lossless=True, transform="asinh"))
    s = enc.manifest.transform["scale"]
    assert s == 2.0 ** round(math.log2(s))  # a power of two
    out = decode(enc.container())
    rel = np.abs(out.astype(np.float64) - hdr) / (np.abs(hdr) + s)
    assert rel.max() < 1e-5  # lossless up to float32 rounding of the coded walk
    lossy = encode(hdr, EncodeOptions(threshold=0.0, quant="u8", transform="asinh"))
    rel = np.abs(decode(lossy.container()).astype(np.float64) - hdr) / (np.abs(hdr) + s)
    assert 1e-5 < float(np.median(rel)) < 0.05  # relative, in dark and bright regions alike
    dark = hdr < np.median(hdr)
    assert np.median(rel[dark]) < 4 * np.median(rel[~dark])


@pytest.mark.parametrize(
    ("shape", "message"),
    [
        ((0, 4, 1), "empty shape"),
        ((2, 2, 2, 2, 2, 1), "5 spatial dimensions"),
        ((4, 4, 5), "5 channels"),
        ((3,), "expected"),
    ],
)
def test_bad_shapes_are_refused(shape, message):
    with pytest.raises(InputError, match=message):
        encode(np.zeros(shape, np.float32))


def test_lossless_keeps_one_subnormal_detail():
    """A lone 2**-140 (its details: subnormals whose squares underflow float32) survives
    lossless and threshold 0 exactly; nothing else is stored."""
    data = np.zeros((8, 8, 1), np.float32)
    data[3, 5] = 2.0**-140
    for options in (
        EncodeOptions(lossless=True, base_levels=0),
        EncodeOptions(threshold=0.0, quant="f32", base_levels=0),
    ):
        enc = encode(data, options)
        np.testing.assert_array_equal(decode(enc.container()), data)
        assert enc.manifest.node_count == 4 + 1 + 2 * 4  # zero group, root, one path


@pytest.mark.parametrize("scale", [1e-39, 1e-30, 1e30])
def test_lossless_is_scale_free(scale):
    """Subnormal, tiny and huge data decode to the same relative error as data near 1."""
    data = make_data((37, 29), 2, "float32", "noise", 4)
    scaled = (data.astype(np.float64) * scale).astype(np.float32)
    got = decode(encode(scaled, EncodeOptions(lossless=True, base_levels=0)).container())
    peak = float(np.abs(scaled).max())
    tol = walk_tolerance(2, 6, peak) + 6 * 3 * 2.0**-149  # subnormal quanta per level
    assert np.abs(got.astype(np.float64) - scaled).max() <= tol


def test_range_limit():
    """|x| <= 2**123 is encoded and decodes finite; one float32 step beyond is refused
    with a one-line message naming the limit, as is float64 beyond float32's range."""
    data = np.random.default_rng(0).uniform(-1, 1, (16, 16, 3)).astype(np.float32) * MAX_ABS
    data[0, 0], data[1, 1] = MAX_ABS, -MAX_ABS
    for options in (
        EncodeOptions(lossless=True),
        EncodeOptions(threshold=0.0, quant="u8", color="opponent"),
        EncodeOptions(),
    ):
        enc = encode(data, options)
        assert np.isfinite(decode(enc.container())).all()
        assert math.isfinite(enc.manifest.stats["rms"])
    above = np.nextafter(np.float32(MAX_ABS), np.float32(np.inf))
    for bad in (np.full((4, 4, 1), -above, np.float32), np.full((4, 4, 1), 1e300)):
        with pytest.raises(InputError, match=r"2\*\*123") as info:
            encode(bad)
        assert "\n" not in str(info.value)
    nan = np.ones((4, 4, 1), np.float32)
    nan[1, 2] = np.nan
    with pytest.raises(InputError, match=r"2\*\*123"):
        encode(nan, EncodeOptions(nonfinite=1e38))


def test_f16_keeps_hdr_beyond_half_range():
    data = make_data((33, 17), 3, "float32", "hdr", 6) * 1e3  # up to 1e9, far past 65504
    enc = encode(data, EncodeOptions(threshold=0.0, quant="f16"))
    decoded = decode(enc.container())
    assert np.isfinite(decoded).all()
    # f16 keeps 11 significant bits per coefficient: relative to the peak the error is tiny.
    assert enc.manifest.stats["max_abs_error"] <= 2e-3 * float(data.max())


def test_haar_levels_are_an_inverse_pair_and_match_the_hadamard_form(rng):
    for dims in (1, 2, 3, 4):
        x = rng.random((*([2] * dims), 2))
        a, d = forward_level(x)
        signs = sign_matrix(dims)
        children = x.reshape(-1, 2)  # row-major over the block == child order q
        recon = a.reshape(1, 2) + signs @ d.reshape(2, -1).T
        assert np.allclose(recon, children)
        assert np.allclose(inverse_level(a, d, x.shape[:-1]), x)


@given(data=datasets(), quant=st.sampled_from(["f32", "f16", "u8"]), seed=st.integers(0, 2**31))
def test_compiled_walk_matches_the_numpy_walk(data, quant, seed):
    pytest.importorskip("numba")
    levels = level_count(data.shape[:-1])
    reader = TreeReader(
        encode(data, EncodeOptions(threshold=1.0, quant=quant, base_levels=0)).container()
    )
    pts = np.random.default_rng(seed).random((300, data.ndim - 1))
    for level in {0, levels // 2, levels}:
        fast = sample(reader, pts, level, fast=True)
        ref = sample(reader, pts, level, fast=False)
        tol = walk_tolerance(data.ndim - 1, levels, float(np.abs(ref).max()))
        assert np.abs(fast - ref).max() <= tol
