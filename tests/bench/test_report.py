"""``wavetex bench --quick`` runs every section and writes a complete, well-formed report:
every series present with finite numbers, every plot a non-empty PNG that the report links."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import SHARED_DATA
from wavetex.client.context import HeadlessContext

SECTIONS = ("rd", "speed", "render", "table1", "stream", "levels")
PNG = b"\x89PNG\r\n\x1a\n"
DECODERS = ("numpy", "onnx", "gl")


def _finite(*values: object) -> bool:
    return all(isinstance(v, int | float) and math.isfinite(v) for v in values)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, gl_session: HeadlessContext) -> Path:
    """The quick run's output folder (gl_session: skipped only where EGL is missing)."""
    out = tmp_path_factory.mktemp("bench")
    r = subprocess.run(
        [sys.executable, "-m", "wavetex.encoder", "bench", "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    return out


@pytest.fixture(scope="module")
def result(run: Path) -> dict:
    return json.loads((run / "bench.json").read_text())


@pytest.mark.slow
@pytest.mark.gl
def test_every_section_ran(result: dict) -> None:
    meta = result["meta"]
    assert meta["mode"] == "quick" and meta["machine"] and meta["gl_renderer"]
    assert meta["versions"]["numpy"] and meta["versions"]["glymur"] != "absent"
    assert meta["date"] and _finite(meta["wall_seconds"])
    assert [r["section"] for r in result["runs"]] == list(SECTIONS)
    for r in result["runs"]:
        assert r["ok"], r
        assert _finite(r["seconds"]) and r["seconds"] > 0
    assert all(result["sections"][name] for name in SECTIONS)


@pytest.mark.slow
@pytest.mark.gl
def test_rate_distortion(result: dict) -> None:
    rd = result["sections"]["rd"]
    rows = rd["rows"]
    for r in rows:
        assert r["bytes"] > 0 and _finite(r["bits_per_texel"], r["ratio"], r["encode_seconds"])
        assert _finite(r["max_abs_error"], r["rms"])
        assert _finite(r["psnr"]) or (r["psnr"] is None and r["max_abs_error"] == 0), r
        if r["method"] == "wavetex":
            assert r["stats_psnr"] is None or abs(r["stats_psnr"] - r["psnr"]) < 1e-6
    kinds = {d["kind"] for d in rd["datasets"]}
    expected = {
        "photo": {"BC1", "BC7", "ASTC", "JPEG 2000", "bilinear"},
        "hdr": {"ZFP fixed-rate", "ZFP fixed-accuracy", "bilinear"},
        "dem": {"BC4", "ASTC", "JPEG 2000", "ZFP fixed-rate", "ZFP fixed-accuracy", "bilinear"},
        "volume": {"BC4", "ASTC", "ZFP fixed-rate", "ZFP fixed-accuracy", "trilinear"},
        "brdf": {"SVD rank-k", "ZFP fixed-rate", "ZFP fixed-accuracy", "quadrilinear"},
    }
    assert kinds == (set(expected) if SHARED_DATA.is_dir() else {"photo", "brdf"})
    for kind in kinds:
        first = next(d["dataset"] for d in rd["datasets"] if d["kind"] == kind)
        mine = [r for r in rows if r["dataset"] == first]
        grid = {(r["quant"], r["strategy"]) for r in mine if r["method"] == "wavetex"}
        assert grid == {(q, s) for q in ("u8", "f16", "f32") for s in ("ratio", "threshold")}
        assert expected[kind] <= {r["method"] for r in mine}, kind
        bc = [r for r in mine if r["method"] in ("BC1", "BC7")]
        assert all(r["bits_per_texel"] == (4.0 if r["method"] == "BC1" else 8.0) for r in bc)
        astc = [r for r in mine if r["method"] == "ASTC"]  # fixed rate: 128 bits a block
        blocks = [math.prod(int(b) for b in r["block"].split("x")) for r in astc]
        assert all(r["bits_per_texel"] == 128 / b for r, b in zip(astc, blocks, strict=True))


@pytest.mark.slow
@pytest.mark.gl
def test_time_against_error(result: dict) -> None:
    rows = result["sections"]["speed"]["rows"]
    assert len({r["dataset"] for r in rows}) >= 4 and len(rows) >= 10
    for r in rows:
        rates = [r[f"{d}_{f}_per_s"] for d in DECODERS for f in ("nearest", "linear")]
        assert _finite(r["encode_seconds"], r["psnr"], r["bits_per_texel"], *rates)
        assert min(rates) > 0 and r["encode_seconds"] > 0
        assert r["gl_max_diff"] <= 1e-5 * r["peak"]  # GL = numpy (tests/client/test_quad.py)
    for case in {r["dataset"] for r in rows}:
        thresholds = [r["threshold"] for r in rows if r["dataset"] == case]
        assert len(thresholds) >= 2 and len(set(thresholds)) == len(thresholds)


@pytest.mark.slow
@pytest.mark.gl
def test_rendering_and_table1(result: dict) -> None:
    rows = result["sections"]["render"]["rows"]
    for scene in ("quad", "terrain", "volume", "brdf"):
        mine = [r for r in rows if r["scene"] == scene and not r.get("scale")]
        variants = {(r["evaluation"] == "all levels", r["filter"], r["early_exit"]) for r in mine}
        assert len(variants) == 8, (scene, variants)  # 2 evaluations x 2 filters x exit on/off
        for r in mine:
            assert _finite(r["ms_per_frame"], r["first_ms"]) and r["ms_per_frame"] > 0
            assert r["texture_bytes"] > 0 and 0 <= r["level"] <= r["levels"]
    assert any(r.get("scale") for r in rows)
    cells = result["sections"]["table1"]["cells"]
    assert len(cells) == 12 and all(c["wt_sample_per_s"] > 0 for c in cells)


@pytest.mark.slow
@pytest.mark.gl
def test_streaming(result: dict) -> None:
    rows = result["sections"]["stream"]["rows"]
    views = {r["view"] for r in rows}
    assert {"terrain (scene camera)", "quad overview", "quad close-up"} <= views
    for r in rows:
        assert r["matches_local"], r  # the streamed frame is the local file's
        assert 0 < r["touched_bytes"] <= r["gpu_bytes"] <= r["full_bytes"]
        # the client fetches what it verifies: whole pages of the manifest's page digests
        assert 0 < r["fetched_bytes"] <= r["prefix_page_bytes"] <= r["full_bytes"]
        assert r["prefix_bytes"] <= r["prefix_page_bytes"]
        if r["view"] == "quad close-up":
            assert r["plan_bytes"] <= r["fetched_bytes"] < r["prefix_bytes"]


@pytest.mark.slow
@pytest.mark.gl
def test_plots_and_report(run: Path, result: dict) -> None:
    names = set(result["plots"])
    kinds = {d["kind"] for d in result["sections"]["rd"]["datasets"]}
    assert names == {f"rd_{k}.png" for k in kinds} | {
        "speed.png",
        "render.png",
        "table1.png",
        "stream.png",
    }
    for name in names:
        data = (run / "plots" / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000, name
    text = (run / "bench.md").read_text()
    for heading in ("Rate-distortion", "Time against error", "Rendering", "Table 1", "Streaming"):
        assert re.search(rf"^## .*{heading}", text, re.M), heading
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert {Path(link).name for link in links} == names
    assert all((run / link).is_file() for link in links)
    assert "FAILED" not in text and "| nan" not in text
    assert result["meta"]["machine"] in text and result["meta"]["date"] in text
