"""``python -m wavetex.bench.sampler --quick`` runs and writes a complete, well-formed
sampler.json / .md."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from wavetex.client.context import HeadlessContext


@pytest.mark.gl
def test_quick_run(gl: HeadlessContext, tmp_path: Path):  # gl: skipped without EGL
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "wavetex.bench.sampler",
            "--quick",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((tmp_path / "sampler.json").read_text())
    meta = res["meta"]
    assert meta["mode"] == "quick" and meta["frames"] == 2 and meta["machine"] and meta["renderer"]
    cells = res["cells"]
    assert {(c["size"], c["row"], c["filter"]) for c in cells} == {
        (n, row, f)
        for n in (64, 128)
        for row in ("all levels", "last 4", "last 3")
        for f in ("nearest", "linear")
    }
    for c in cells:
        h = int(math.log2(c["size"]))
        evaluated = {"all levels": h, "last 4": 4, "last 3": 3}[c["row"]]
        assert c["evaluated_levels"] == evaluated == h - c["base_levels"]
        assert c["target_fetches"] == 2 * evaluated + 1
        assert c["wt_sample_per_s"] > 0 and c["plain_per_s"] > 0
        ratio = c["plain_per_s"] / c["wt_sample_per_s"]
        assert math.isclose(c["fetches_per_sample"], ratio)
        assert c["met"] == (ratio <= c["target_fetches"])
        assert c["paper_mtexels_per_s"] is None  # the paper's sizes only
    text = (tmp_path / "sampler.md").read_text()
    assert meta["renderer"] in text and "| all levels |" in text and "met in" in text
