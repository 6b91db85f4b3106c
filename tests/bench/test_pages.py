"""wavetex.bench.pages, the page-size figures of docs/format.md, on a small image."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

import wavetex
from wavetex.bench.pages import PAGE_SIZES, REGIONS, main, report


def test_the_report_widens_every_plan_to_pages(tmp_path: Path, capsys):
    rng = np.random.default_rng(3)
    image = (rng.random((300, 420, 3)) * 255).astype(np.uint8)
    wavetex.encode(image, kind="image", target_psnr=40).write(str(tmp_path / "x.wct"))
    lines = report(str(tmp_path / "x.wct"))
    assert len(lines) == 1 + len(PAGE_SIZES) + 2 * len(REGIONS)
    for line in lines[1 + len(PAGE_SIZES) :]:
        exact = float(re.search(r"exact (\d+) KiB", line).group(1))
        wide = [float(w) for w in re.findall(r"KiB (\d+) KiB \(", line)]
        assert len(wide) == len(PAGE_SIZES) and exact <= wide[0] <= wide[-1], line
    assert main([str(tmp_path / "x.wct")]) == 0 and capsys.readouterr().out.count("\n") == len(
        lines
    )
    assert main([]) == 2
