"""``python -m wavetex.bench.defaults --quick`` writes the table of the defaults against
lossless renders (every column, every kind, the thumbnails), and its comparison can fail:
a lossless encode against lossless scores exactly SSIM 1 / FLIP 0, a coarse one lower."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from wavetex.bench import defaults
from wavetex.bench.defaults import (
    SSIM_PASS,
    compare,
    encode_both,
    measure_case,
    read_png,
    render,
    synthetic_cases,
)
from wavetex.client.cli import render_main

pytestmark = pytest.mark.gl

COLUMNS = (
    "| dataset | kind | shape x C | ratio | PSNR dB | metric | encode s | quad SSIM | quad FLIP "
    "| scene | scene SSIM | scene FLIP | pass |"
)


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    out = tmp_path_factory.mktemp("defaults")
    r = subprocess.run(
        [sys.executable, "-m", "wavetex.bench.defaults", "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return SimpleNamespace(
        out=out,
        record=json.loads((out / "defaults_quick.json").read_text()),
        text=(out / "defaults_quick.md").read_text(),
    )


def test_table_has_every_column_and_kind(quick: SimpleNamespace) -> None:
    assert COLUMNS in quick.text and "## Summary per kind" in quick.text
    meta, rows = quick.record["meta"], quick.record["rows"]
    assert meta["mode"] == "quick" and meta["machine"] and meta["commit"]
    assert meta["wall_seconds"] > 0 and meta["date"]
    assert {r["kind"] for r in rows} >= {"photo", "dem", "volume", "ward"}
    for r in rows:
        assert "error" not in r, r
        assert r["dataset"] in quick.text
        views = {"quad", r["scene"]}
        assert r["scene"] == (defaults.SCENE[r["kind"]] or "quad")
        for v in views:
            assert 0.0 <= r[v]["flip"] <= 1.0 and -1.0 <= r[v]["ssim"] <= 1.0
            assert 0.0 <= r[v]["spread"] <= 1.0
        assert r["ssim_min"] == min(r[v]["ssim"] for v in views)
        assert r["pass"] == (r["ssim_min"] >= SSIM_PASS)
        assert r["ratio"] > 0 and r["lossless_ratio"] > 0 and r["encode_wall_seconds"] > 0
    kinds = [s["kind"] for s in quick.record["summary"]]
    assert kinds == [k for k in defaults.KINDS if k in {r["kind"] for r in rows}]
    for s in quick.record["summary"]:
        mine = [r for r in rows if r["kind"] == s["kind"]]
        assert s["ssim_min"] == min(r["ssim_min"] for r in mine)
        assert s["passed"] == sum(r["pass"] for r in mine)


def test_thumbnails_are_default_lossless_difference(quick: SimpleNamespace) -> None:
    images = Path(quick.record["meta"]["images"])
    for r in quick.record["rows"]:
        strip = read_png(images / f"{r['thumbnail']}.png")
        w, h = r[r["scene"]]["size"]
        width = min(w, defaults.THUMB_SIZE[0])
        assert strip.shape == (min(h, defaults.THUMB_SIZE[1]), 3 * width + 8, 3)
        assert (strip[:, width : width + 4] == 255).all()  # the gaps


def test_compare_can_fail() -> None:
    rng = np.random.default_rng(12)
    a = rng.integers(0, 256, (40, 50, 4), dtype=np.uint8)
    assert compare(a, a.copy()) == {"ssim": 1.0, "flip": 0.0}
    b = a.copy()
    b[10:30, 10:30, :3] = 255 - b[10:30, 10:30, :3]
    worse = compare(b, a)
    assert worse["ssim"] < 0.9 and worse["flip"] > 0.05
    gray = compare(a[..., :1], a[..., :1])  # a one-channel render counts as gray RGB
    assert gray == {"ssim": 1.0, "flip": 0.0}
    black = np.zeros_like(a)  # a blank picture matches itself: flagged flat, not proof
    assert compare(black, black)["ssim"] == 1.0 and defaults.spread(black) == 0.0
    assert defaults.spread(black) < defaults.FLAT_SPREAD < defaults.spread(a)


@pytest.fixture(scope="module")
def photo_case() -> defaults.Case:
    return next(c for c in synthetic_cases() if c.kind == "photo")


def test_lossless_against_lossless_is_exactly_one(
    photo_case: defaults.Case, tmp_path: Path
) -> None:
    row = measure_case(photo_case, tmp_path, options={"lossless": True})
    assert row["quad"] == {**row["quad"], "ssim": 1.0, "flip": 0.0}
    assert row["pass"] and row["ratio"] == row["lossless_ratio"]


def test_a_coarse_encode_scores_lower(photo_case: defaults.Case, tmp_path: Path) -> None:
    row = measure_case(photo_case, tmp_path, options={"target_ratio": 60})
    assert row["quad"]["ssim"] < SSIM_PASS and row["quad"]["flip"] > 0.01
    assert not row["pass"] and row["ratio"] >= 60


@pytest.mark.parametrize("kind", ["dem", "volume", "ward"])
def test_scene_pictures_are_the_commands(kind: str, tmp_path: Path) -> None:
    """The benchmark draws a scene once through wavetex.client.scenes.render; the command
    (``wavetex render --scene S``, at least two frames) writes the same pixels."""
    case = next(c for c in synthetic_cases() if c.kind == kind)
    _, paths = encode_both(case.load(), tmp_path, kind)
    scene = defaults.SCENE[kind]
    assert scene is not None
    mine, record = render(paths["default"], tmp_path / "mine.png", scene, (96, 72))
    argv = [str(paths["default"]), "-o", str(tmp_path / "cli.png"), "--scene", scene]
    assert render_main([*argv, "--width", "96", "--height", "72", "--frames", "1"]) == 0
    assert np.array_equal(mine, read_png(tmp_path / "cli.png"))
    assert np.array_equal(mine, read_png(tmp_path / "mine.png"))
    assert record["drawn"].startswith("level ")
