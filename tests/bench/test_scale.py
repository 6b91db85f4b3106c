"""``python -m wavetex.bench.scale --quick`` runs the CLI end to end at tiny sizes and writes
a well-formed table: every column, the process tree's peak measured, and the tiled
containers equal to the whole-array one where both ran."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")
pytest.importorskip("psutil")

from wavetex.bench import scale  # noqa: E402


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str]:
    out = tmp_path_factory.mktemp("scale")
    r = subprocess.run(
        [sys.executable, "-m", "wavetex.bench.scale", "--quick", "--out", str(out),
         "--work", str(out / "work"), "--paths", "whole,t2,p2"],
        capture_output=True,
        text=True,
        timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads((out / "scale.json").read_text()), (out / "scale.md").read_text()


def test_the_table(result: tuple[dict, str]) -> None:
    record, text = result
    assert record["meta"]["mode"] == "quick" and record["meta"]["machine"]
    assert record["columns"] == list(scale.COLUMNS)
    rows = record["rows"]
    cases = {r["case"] for r in rows}
    assert cases == {"64x64 RGB", "128x128 RGB", "16x16x16", "32x32x32"}
    for r in rows:
        assert set(scale.COLUMNS) <= r.keys()
        assert r["error"] is None, r
        assert r["seconds"] > 0 and r["peak_rss"] > 10 << 20 and 0 < r["peak_anon"]
        assert r["ratio"] > 0
        if r["path"] != "whole":
            assert r["same"] is True, r  # tiled == whole where both ran
    # two worker processes are seen: their memory is summed with the command's
    for case in cases:
        got = {r["path"]: r["peak_rss"] for r in rows if r["case"] == case}
        assert got["p2"] > got["t2"]
    assert "| case | samples | path |" in text and "128x128 RGB" in text


def test_synthesis_mirror_tiles_the_picture(tmp_path: Path) -> None:
    picture = np.arange(2 * 3 * 1, dtype=np.uint8).reshape(2, 3, 1)
    path = scale.synthesize(tmp_path / "a.npy", picture, (5, 7))
    got = np.load(path)
    rows, cols = [0, 1, 1, 0, 0], [0, 1, 2, 2, 1, 0, 0]
    assert np.array_equal(got, picture[rows][:, cols])
    small = scale.synthesize(tmp_path / "b.npy", np.arange(16, dtype=np.uint8).reshape(4, 4, 1),
                             (2, 2))  # fmt: skip
    assert np.array_equal(np.load(small)[..., 0], [[5, 6], [9, 10]])  # the centre


def test_the_peak_is_of_the_whole_tree() -> None:
    """A child that holds 200 MiB: the sampled peak of the tree sees it."""
    code = "import numpy as np, time; a = np.ones(200 << 20, np.uint8); time.sleep(0.5)"
    child = f"import subprocess, sys; subprocess.run([sys.executable, '-c', {code!r}])"
    got = scale.tree_peak([sys.executable, "-c", child], timeout=60)
    assert got["rc"] == 0 and got["peak_rss"] >= 200 << 20 and got["peak_anon"] >= 200 << 20
