"""``python -m wavetex.bench.encode --quick`` runs and writes a complete, well-formed
encode.json / .md."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from tests.conftest import SHARED_DATA


def _finite(*values: object) -> bool:
    return all(isinstance(v, int | float) and math.isfinite(v) for v in values)


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("bench")
    r = subprocess.run(
        [sys.executable, "-m", "wavetex.bench.encode", "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "## Targets" in (out / "encode.md").read_text()
    return json.loads((out / "encode.json").read_text())


def test_sections_and_meta(result: dict) -> None:
    assert {"meta", "quality", "speed", "decoder", "targets"} <= result.keys()
    meta = result["meta"]
    assert meta["mode"] == "quick" and meta["machine"] and meta["versions"]["numpy"]
    assert meta["data_present"] == SHARED_DATA.is_dir()
    for t in result["targets"]:
        assert t["line"].startswith("target: ") and " measured: " in t["line"]
        assert t["status"].split()[0] in ("met", "MISSED", "n/a", "reported")


def test_quality_rows(result: dict) -> None:
    rows = result["quality"]
    methods = {(r["synthetic"], r["method"]) for r in rows}
    for m in ("wavetex", "bilinear", "BC1", "BC7", "ZFP", "trilinear"):
        assert (True, m) in methods  # the synthetic parts always run
    for r in rows:
        assert _finite(r["gpu_bytes"], r["bits_per_texel"], r["ratio"], r["psnr"])
        assert _finite(r["max_abs_error"], r["encode_seconds"]) and r["gpu_bytes"] > 0
        if r["method"] == "wavetex":
            assert r["psnr_agrees_with_stats"]
            assert r["ratio"] >= r["target_ratio"] * (1 - 1e-9)
        if r["method"] in ("BC1", "BC7"):
            assert r["bits_per_texel"] == (4.0 if r["method"] == "BC1" else 8.0)
            assert 25 < r["psnr"] < 60, r  # channel order right (a swap gives ~14 dB)
        if r["method"] in ("bilinear", "trilinear", "ZFP"):
            wt = next(
                w
                for w in rows
                if w["dataset"] == r["dataset"]
                and w["method"] == "wavetex"
                and w["target_ratio"] == r["target_ratio"]
            )
            assert r["gpu_bytes"] <= wt["gpu_bytes"]  # never more bytes than wavetex
    photos = [r for r in rows if not r["synthetic"] and r["method"] == "BC1"]
    assert len(photos) == (1 if SHARED_DATA.is_dir() else 0)
    for r in photos:
        assert 28 < r["psnr"] < 45


def test_speed_and_decoder_rows(result: dict) -> None:
    speed = result["speed"]
    assert len(speed) == 2 * (3 if SHARED_DATA.is_dir() else 2)
    for r in speed:
        assert r["error"] is None and _finite(r["seconds"], r["peak_mib"], r["peak_over_float32"])
    dec = result["decoder"]
    assert dec[0]["sample_matches_decode"] and len(dec) == 4
    for r in dec:
        assert _finite(r["seconds"]) and r["seconds"] > 0 and r["levels"] >= 9
    assert all(_finite(r["samples_per_s"]) for r in dec[2:])
