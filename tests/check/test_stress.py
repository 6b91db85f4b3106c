"""The reduced stress set: every case at CI size through numpy and ONNX (GLSL on a few,
where EGL exists), each decoder within the documented bound and the encoder within its
own budget; NaN, Inf and data beyond the encoder's limit are refused clearly."""

from __future__ import annotations

import json
import subprocess
import sys
from functools import cache
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
from wavetex.check.stress import (  # noqa: E402
    CASES,
    Result,
    refused_rows,
    run_case,
)
from wavetex.check.validate import check_points  # noqa: E402

pytestmark = pytest.mark.stress


@cache
def _result(name: str) -> Result:
    return run_case(CASES[name], points=500)


@pytest.mark.parametrize("name", CASES)
def test_decoders_within_the_bound(name: str):
    rows = [r for r in _result(name).rows if not r.decoder.startswith(("encode", "numpy decode"))]
    assert {r.decoder for r in rows} >= {"numpy nearest", "onnx nearest", "onnx linear"}
    for r in rows:
        assert r.passed, f"{name} {r.decoder}: {r.worst:.3g} (bound {r.bound:.3g}, {r.ratio:.3g})"


@pytest.mark.parametrize("name", CASES)
def test_encoder_budget(name: str):
    rows = [r for r in _result(name).rows if r.decoder.startswith(("encode", "numpy decode"))]
    failed = [(r.decoder, r.note) for r in rows if not r.passed]
    assert rows or CASES[name].options.color == "opponent"  # no encode row in opponent colors
    assert not failed, f"{name}: {failed}"


def test_refused_inputs():
    rows = refused_rows()
    assert {"nan-nodata", "beyond-limit-refused", "limit-next-float-refused"} <= {
        r.case for r in rows
    }
    assert all(r.passed for r in rows), [r.case for r in rows if not r.passed]


def test_bound_catches_a_wrong_coefficient():
    """The bound is tight enough to see one coefficient's worth of error (1e-3 of the data)."""
    from wavetex.encoder.encoding import EncodeOptions, encode

    data = np.random.default_rng(0).random((64, 64, 1)).astype(np.float32)
    c = encode(data, EncodeOptions(lossless=True)).container()
    check = check_points(c, np.random.default_rng(1).random((200, 2)), decoders=("numpy",))
    check.values["numpy"][7] += 1e-3
    assert not check.passed("numpy")


@pytest.mark.gl
@pytest.mark.parametrize(
    "name",
    [
        "hdr-1e-8..1e8-f32",
        "offset-1e6-f32",
        "growth-4d-f32",
        "spike-f16",
        "subnormal-f16",
        "asinh-limit-u8",
        "asinh-tiny-scale-f32",
        "voids-tile-u8",
    ],
)
def test_glsl_within_the_bound(name: str):
    import wavetex.client  # noqa: F401
    from wavetex.client.context import GLUnavailable, HeadlessContext

    try:
        HeadlessContext().close()
    except (GLUnavailable, ModuleNotFoundError) as exc:
        pytest.skip(f"no EGL context: {exc}")
    result = run_case(CASES[name], points=200, gl=True, filters=("nearest",))
    rows = [r for r in result.rows if r.decoder.startswith("glsl")]
    assert rows and all(r.passed for r in rows), rows


def test_script_writes_the_table(tmp_path: Path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "wavetex.bench.stress",
            "--quick",
            "--no-gl",
            "--points",
            "100",
            "--case",
            "deep-1d-u8",
            "--case",
            "subnormal-f32",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    text = (tmp_path / "stress.md").read_text()
    assert "| deep-1d-u8 |" in text and "| onnx linear |" in text and "**NO**" not in text
    assert "wavetex.bench.stress --quick --no-gl" in text and "Commit: " in text
    record = json.loads((tmp_path / "stress.json").read_text())
    assert {r["case"] for r in record["rows"]} >= {"deep-1d-u8", "subnormal-f32"}
