"""The ONNX decoder and ``wavetex validate``: numpy, ONNX and GLSL against the float64 walk,
each within the per-point bound of docs/error_budget.md."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from tests.encoder.strategies import make_data
from wavetex.check.reference import a_priori_bound, reference_sample
from wavetex.check.validate import check_points, check_render, validate_main
from wavetex.encoder.container import Container
from wavetex.encoder.decoder import sample
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.errors import InputError

pytest.importorskip("onnxruntime")
from wavetex.encoder.onnx_decoder import OnnxDecoder  # noqa: E402


def _opts(quant: str, base: int, color: str = "none", threshold: float = 0.02) -> EncodeOptions:
    if quant == "lossless":
        return EncodeOptions(lossless=True, base_levels=base)
    return EncodeOptions(threshold=threshold, quant=quant, base_levels=base, color=color)


# name: (shape, channels, dtype, pattern, options)
CASES = {
    "1d-u8-b0": ((300,), 2, "float32", "smooth", _opts("u8", 0)),
    "1d-lossless-b3": ((257,), 1, "uint16", "noise", _opts("lossless", 3)),
    "2d-f32-b2": ((37, 53), 3, "float32", "noise", _opts("f32", 2)),
    "2d-f16-opponent": ((37, 53), 3, "float32", "smooth", _opts("f16", 0, "opponent")),
    "2d-u8-rgba-opponent": ((40, 33), 4, "uint8", "noise", _opts("u8", 1, "opponent", 5.0)),
    "2d-all-base": ((37, 53), 1, "float32", "hdr", _opts("lossless", 6)),
    "3d-f16-b1": ((9, 10, 11), 1, "float32", "noise", _opts("f16", 1)),
    "3d-u8-checker": ((13, 8, 7), 2, "float32", "checkerboard", _opts("u8", 0)),
    "4d-f32-b0": ((5, 6, 7, 4), 3, "float32", "smooth", _opts("f32", 0)),
    "4d-u8-opponent": ((7, 5, 6, 4), 3, "float32", "noise", _opts("u8", 0, "opponent", 50.0)),
}


@cache
def _container(name: str) -> Container:
    shape, channels, dtype, pattern, options = CASES[name]
    return encode(make_data(shape, channels, dtype, pattern, 3), options).container()


def _points(dims: int, count: int = 600, seed: int = 1) -> np.ndarray:
    pts = np.random.default_rng(seed).random((count, dims))
    pts[:8] = np.array([[-0.1], [1.2], [0.0], [1.0]] * 2)  # the edges and outside: clamped
    return pts


def test_cases_cover_the_format():
    ms = [_container(n).manifest for n in CASES]
    assert {m.dims for m in ms} == {1, 2, 3, 4}
    assert {m.quant for m in ms} == {"f32", "f16", "u8"}
    assert {m.channels for m in ms} == {1, 2, 3, 4}
    assert {m.color_transform for m in ms} == {"none", "opponent"}
    assert any(m.base_levels == 0 for m in ms) and any(m.base_levels == m.levels for m in ms)
    assert any(0 < m.base_levels < m.levels for m in ms)


@pytest.mark.parametrize("filter", ["nearest", "linear"])
@pytest.mark.parametrize("name", CASES)
def test_decoders_within_the_bound(name: str, filter: str):
    """numpy and ONNX at every level within the per-point float64 bound, and the per-point
    bound within the a-priori one."""
    c = _container(name)
    m = c.manifest
    pts = _points(m.dims)
    for level in sorted({0, m.base_levels, (m.levels + m.base_levels) // 2, m.levels}):
        check = check_points(c, pts, level, filter)
        ref = check.reference
        prior = a_priori_bound(m, level, ref.partial, ref.coeff, filter)
        assert ref.bound.max() <= prior * (1 + 1e-9)
        for decoder in ("numpy", "onnx"):
            worst, ratio = check.worst(decoder)
            assert ratio <= 1.0, f"{name} {decoder} level {level}: {worst:.3g} ({ratio:.3g})"
        gap = np.abs(check.values["onnx"].astype(np.float64) - check.values["numpy"])
        assert (gap <= 2 * ref.bound).all()


def _v3_data(shape: tuple[int, ...], channels: int, voids: float, seed: int = 5) -> np.ndarray:
    """HDR-like data (10**U(-4, 4)) with a share ``voids`` of NaN samples."""
    rng = np.random.default_rng(seed)
    data = (10.0 ** rng.uniform(-4, 4, (*shape, channels))).astype(np.float32)
    data[rng.random(shape) < voids] = np.nan
    return data


# format version 3: asinh and nodata containers, name: (shape, channels, voids, options)
V3_CASES = {
    "2d-asinh-u8": ((37, 53), 1, 0.0, EncodeOptions(threshold=0.0, quant="u8", transform="asinh")),
    "2d-asinh-voids-f16-opponent": (
        (37, 53),
        3,
        0.2,
        EncodeOptions(threshold=0.0, quant="f16", color="opponent", transform="asinh"),
    ),
    "2d-voids-lossy": ((40, 33), 2, 0.3, EncodeOptions(target_psnr=30.0, transform="none")),
    "3d-asinh-voids-lossless": ((9, 10, 11), 1, 0.25, EncodeOptions(lossless=True, base_levels=0)),
    "4d-asinh-voids-u8": (
        (5, 6, 7, 4),
        2,
        0.1,
        EncodeOptions(threshold=0.0, quant="u8", transform="asinh"),
    ),
    "1d-all-void": ((100,), 1, 1.0, EncodeOptions(threshold=0.0, quant="u8", transform="none")),
}


@cache
def _v3_container(name: str) -> Container:
    shape, channels, voids, options = V3_CASES[name]
    return encode(_v3_data(shape, channels, voids), options, kind="image").container()


def test_v3_cases_cover_the_transform_and_nodata():
    ms = {n: _v3_container(n).manifest for n in V3_CASES}
    assert {m.dims for m in ms.values()} == {1, 2, 3, 4}
    assert {m.quant for m in ms.values()} == {"f32", "f16", "u8"}
    assert {m.transform["type"] for m in ms.values()} == {"none", "asinh"}
    assert ms["2d-asinh-u8"].nodata is None
    assert all(m.nodata == {"value": None} for n, m in ms.items() if n != "2d-asinh-u8")
    assert ms["3d-asinh-voids-lossless"].transform["type"] == "asinh"  # auto: a float image


@pytest.mark.parametrize("filter", ["nearest", "linear"])
@pytest.mark.parametrize("name", V3_CASES)
def test_v3_decoders_within_the_bound(name: str, filter: str):
    """numpy and ONNX on asinh and nodata containers against the float64 walk within the
    relative per-point bound (docs/error_budget.md), voids back as NaN alike, at every level."""
    c = _v3_container(name)
    m = c.manifest
    pts = _points(m.dims)
    for level in sorted({0, m.base_levels, (m.levels + m.base_levels) // 2, m.levels}):
        check = check_points(c, pts, level, filter)
        ref = check.reference
        assert ref.values.shape == (pts.shape[0], m.data_channels)
        assert ref.bound.max() <= a_priori_bound(m, level, ref.partial, ref.coeff, filter) * (
            1 + 1e-9
        )
        for decoder in ("numpy", "onnx"):
            worst, ratio = check.worst(decoder)
            assert ratio <= 1.0, f"{name} {decoder} level {level}: {worst:.3g} ({ratio:.3g})"
            assert check.values[decoder].shape == ref.values.shape
        if ref.void is not None:
            sure = ~ref.ambiguous
            for decoder in ("numpy", "onnx"):
                voided = np.isnan(check.values[decoder]).all(axis=1)
                assert np.array_equal(voided[sure], ref.void[sure]), decoder


def test_bound_catches_a_wrong_inverse_or_a_lost_void():
    """The relative bound sees a 1e-4 relative error of the inverse, and a void decoded as
    a value (or a value decoded as void) fails outright."""
    c = _v3_container("2d-asinh-voids-f16-opponent")
    pts = _points(2)
    check = check_points(c, pts, decoders=("numpy",))
    assert check.passed("numpy")
    values = check.values["numpy"]
    valid = np.flatnonzero(~check.reference.void)
    wrong = values.copy()
    wrong[valid[:5]] *= 1 + 1e-4
    check.values["numpy"] = wrong
    assert not check.passed("numpy")
    for index in (np.flatnonzero(check.reference.void)[0], valid[0]):
        lost = values.copy()
        lost[index] = 1.0 if np.isnan(lost[index]).all() else np.nan
        check.values["numpy"] = lost
        assert not check.passed("numpy")


def test_texels_and_points_agree():
    c = _container("3d-f16-b1")
    m = c.manifest
    dec = OnnxDecoder(c)
    for level in range(m.levels + 1):
        size = np.array(m.level_shape(level))
        texels = np.random.default_rng(level).integers(0, size, (200, m.dims))
        pts = (texels + 0.5) / size * (size * 2 ** (m.levels - level) / np.array(m.shape))
        np.testing.assert_array_equal(dec.sample_texels(texels, level), dec.sample(pts, level))
        np.testing.assert_allclose(dec.sample(pts, level), sample(c, pts, level), atol=1e-4)


def test_saved_model_runs_alone(tmp_path: Path):
    import onnx
    import onnxruntime as ort

    c = _container("2d-f16-opponent")
    path = tmp_path / "model.onnx"
    OnnxDecoder(c).save(path, filter="linear")
    onnx.checker.check_model(onnx.load(str(path)), full_check=True)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["points"]
    pts = _points(2)
    got = session.run(None, {"points": pts})[0]
    np.testing.assert_array_equal(got, OnnxDecoder(c).sample(pts, filter="linear"))


def test_bad_arguments():
    dec = OnnxDecoder(_container("1d-u8-b0"))
    with pytest.raises(ValueError, match="level"):
        dec.sample(np.zeros((1, 1)), level=99)
    with pytest.raises(ValueError, match="filter"):
        dec.sample(np.zeros((1, 1)), filter="cubic")  # type: ignore[arg-type]
    assert dec.sample(np.zeros((0, 1))).shape == (0, 2)


def test_missing_packages(monkeypatch: pytest.MonkeyPatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "onnx" else real(name, *a)
    )
    with pytest.raises(InputError, match=r"pip install 'wavetex\[onnx\]'") as info:
        OnnxDecoder(_container("1d-u8-b0"))
    assert "\n" not in str(info.value)


def test_reference_is_exact_on_dyadic_data():
    """Integer data, lossless: the float64 walk gives the source back exactly."""
    data = make_data((16, 16), 1, "uint8", "noise", 5)
    c = encode(data, EncodeOptions(lossless=True, base_levels=0)).container()
    idx = np.indices((16, 16)).reshape(2, -1).T
    ref = reference_sample(c, (idx + 0.5) / 16)
    np.testing.assert_array_equal(ref.values, data.reshape(-1, 1))


@pytest.fixture(scope="module")
def wct(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("validate") / "a.wct"
    data = make_data((40, 33), 3, "float32", "noise", 2)
    encode(data, EncodeOptions(threshold=1.0, quant="u8", base_levels=1)).write(str(path))
    return path


def test_validate_passes(wct: Path, capsys: pytest.CaptureFixture[str]):
    assert validate_main([str(wct), "--points", "300"]) == 0
    out = capsys.readouterr().out
    for pair in ("numpy-onnx", "numpy-float64", "onnx-float64"):
        assert pair in out
    assert validate_main([str(wct), "--points", "300", "--filter", "linear", "--level", "2"]) == 0


def test_validate_fails_beyond_the_bound(
    wct: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
):
    real = OnnxDecoder.sample
    monkeypatch.setattr(OnnxDecoder, "sample", lambda self, *a: real(self, *a) + 1e-3)
    assert validate_main([str(wct), "--points", "300"]) == 1
    captured = capsys.readouterr()
    assert "OVER THE BOUND" in captured.out and "error bound" in captured.err


@pytest.mark.parametrize(
    "args",
    [
        ["{tmp}/missing.wct"],
        ["{wct}", "--points", "0"],
        ["{wct}", "--level", "99"],
        ["{tmp}/bad.wct"],
    ],
)
def test_validate_user_errors(
    wct: Path, tmp_path: Path, args: list[str], capsys: pytest.CaptureFixture[str]
):
    (tmp_path / "bad.wct").write_bytes(wct.read_bytes()[:-1])  # truncated
    assert validate_main([a.format(wct=wct, tmp=tmp_path) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("wavetex: error: ") and err.count("\n") == 1


def test_validate_command(wct: Path):
    """Through the ``wavetex`` dispatcher, once the entry point is registered."""
    from importlib.metadata import entry_points

    if "validate" not in {ep.name for ep in entry_points(group="wavetex.commands")}:
        pytest.skip("the validate entry point is not registered (pyproject.toml)")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    cmd = [sys.executable, "-m", "wavetex.encoder", "validate", str(wct), "--points", "50"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    assert "onnx-float64" in r.stdout


def test_validate_without_onnx(
    wct: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n == "onnxruntime" else real(n, *a)
    )
    assert validate_main([str(wct), "--points", "10"]) == 2
    assert "wavetex[onnx]" in capsys.readouterr().err


@pytest.fixture(scope="module")
def egl() -> None:
    import wavetex.client  # noqa: F401
    from wavetex.client.context import GLUnavailable, HeadlessContext

    try:
        HeadlessContext().close()
    except (GLUnavailable, ModuleNotFoundError) as exc:
        pytest.skip(f"no EGL context: {exc}")


@pytest.mark.gl
@pytest.mark.parametrize("filter", ["nearest", "linear"])
@pytest.mark.parametrize("name", ["1d-u8-b0", "2d-u8-rgba-opponent", "3d-f16-b1", "4d-f32-b0"])
def test_glsl_within_the_bound(egl: None, name: str, filter: str):
    c = _container(name)
    m = c.manifest
    for level in (m.base_levels, m.levels):
        check = check_render(c, level, filter)
        for decoder in ("numpy", "onnx", "glsl"):
            assert check.passed(decoder), f"{name} {decoder} {level}: {check.worst(decoder)}"


@pytest.mark.gl
@pytest.mark.parametrize("filter", ["nearest", "linear"])
@pytest.mark.parametrize("name", ["2d-asinh-u8", "2d-asinh-voids-f16-opponent", "1d-all-void"])
def test_v3_glsl_within_the_bound(egl: None, name: str, filter: str):
    """The GLSL sampler's inverse (wt_sample) and mask (WT_MASK_CHANNEL) against float64."""
    c = _v3_container(name)
    m = c.manifest
    for level in (m.base_levels, m.levels):
        check = check_render(c, level, filter)
        for decoder in ("numpy", "onnx", "glsl"):
            assert check.passed(decoder), f"{name} {decoder} {level}: {check.worst(decoder)}"


@pytest.mark.gl
def test_validate_render(egl: None, wct: Path, capsys: pytest.CaptureFixture[str]):
    assert validate_main([str(wct), "--points", "100", "--render"]) == 0
    assert "glsl-float64" in capsys.readouterr().out


@pytest.mark.data
def test_validate_shared_script(shared_data: Path, tmp_path: Path):
    """wavetex.bench.validate_shared on one real dataset writes its table and passes."""
    import json

    cmd = [
        sys.executable,
        "-m",
        "wavetex.bench.validate_shared",
        "--no-gl",
        "--points",
        "300",
        "--out",
        str(tmp_path),
    ]
    cmd += ["--data", str(shared_data), "--dataset", "dem/N37W118.hgt"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    record = json.loads((tmp_path / "validate_shared.json").read_text())
    assert record["passed"] == 1 and not record["failed"]
    pairs = {x["pair"] for x in record["datasets"][0]["rows"]}
    assert pairs == {"numpy-float64", "onnx-float64", "numpy-onnx"}
    assert "| dem/N37W118.hgt |" in (tmp_path / "validate_shared.md").read_text()
