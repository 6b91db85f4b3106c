"""bench.fine_cost on the quick crop: every fine-level count timed at the same bit rate,
the counts as asked, the bytes within the rate, and one fine level ahead of none on a
photo at 3.56 bits per texel (measured on the 256^2 crop of IMG_2168: 29.74 vs 27.83 dB)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import SHARED_DATA


@pytest.mark.data
def test_fine_cost_quick(tmp_path: Path) -> None:
    if not (SHARED_DATA / "aerial").is_dir():
        pytest.skip("../shared/data/aerial is absent")
    from wavetex.bench import fine_cost

    record = fine_cost.run(tmp_path, SHARED_DATA, quick=True, repeats=1, bpts=[3.56])
    rows = {r["fine_levels"]: r for r in record["rows"]}
    assert list(rows) == [0, 1, "auto"] and {r["target"] for r in rows.values()} == {"3.56 bpt"}
    assert rows[0]["chosen"] == 0 and rows[1]["chosen"] == 1 and rows[0]["vs_fine0"] == 1.0
    texels = 256 * 256
    assert all(8 * r["bytes"] <= 3.56 * texels for r in rows.values())
    assert rows[1]["psnr"] > rows[0]["psnr"] and rows["auto"]["psnr"] >= rows[0]["psnr"]
    assert (tmp_path / "fine_cost.md").read_text().count("| aerial/") == 3
