"""wavetex.bench.scale's sweep parts: the Zarr inputs it synthesizes (mirror-tiled, chunked
like the default tile, written whole or not at all), the mode each row names (what the CLI
ran), a case stopped at its timeout (its workers with it, and how far it got), merged
results and the figure."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

zarr = pytest.importorskip("zarr")
pytest.importorskip("psutil")

from wavetex.bench import scale  # noqa: E402


def test_zarr_input_is_the_picture_mirror_tiled_in_tile_chunks(tmp_path: Path) -> None:
    picture = np.arange(4 * 5 * 6, dtype=np.uint8).reshape(4, 5, 6, 1)
    path = scale.synthesize(tmp_path / "v.zarr", picture, (9, 11, 3))
    array = zarr.open_array(str(path), mode="r")
    assert array.metadata.zarr_format == 3 and array.chunks == scale.input_chunks((9, 11, 3), 1)
    index = [[0, 1, 2, 3, 3, 2, 1, 0, 0], [0, 1, 2, 3, 4, 4, 3, 2, 1, 0, 0], [1, 2, 3]]
    assert np.array_equal(array[:], picture[np.ix_(*index, [0])])
    assert [p.name for p in tmp_path.iterdir()] == ["v.zarr"]  # no partial left beside it


def test_zarr_blocks_cover_the_input_in_whole_chunks(monkeypatch: pytest.MonkeyPatch,
                                                     tmp_path: Path) -> None:  # fmt: skip
    """With a band of a few chunks, the writes are many blocks; the result is the same."""
    picture = np.arange(7 * 9 * 3, dtype=np.uint8).reshape(7, 9, 3)
    shape, chunks = (2100, 1500), scale.input_chunks((2100, 1500), 3)
    assert chunks == (1024, 1024, 3)
    blocks = list(scale._blocks(shape, chunks[:-1], 1 << 20))
    assert len(blocks) == 6 and all(b[0].start % 1024 == 0 == b[1].start % 1024 for b in blocks)
    monkeypatch.setattr(scale, "BAND_BYTES", 3 << 20)  # 1 MiB of texels: 6 blocks
    array = zarr.open_array(str(scale.synthesize(tmp_path / "i.zarr", picture, shape)))
    rows, cols = scale._mirror(2100, 7), scale._mirror(1500, 9)
    assert np.array_equal(array[:], picture[rows][:, cols])


def test_a_row_names_what_the_cli_ran(tmp_path: Path) -> None:
    source = scale.synthesize(tmp_path / "p.zarr", scale._picture(None, 2), (64, 64))
    default = scale.run_case(source, (64, 64), 3, "image", "default", tmp_path, 300)
    tiled = scale.run_case(source, (64, 64), 3, "image", "t1", tmp_path, 300)
    assert default["error"] is None and default["mode"] == "whole"  # 2^28 samples or fewer
    assert tiled["error"] is None and tiled["mode"].startswith("tiled: 1 tiles of 1024 on 1 ")
    assert default["load_start"] and tiled["peak_rss"] > 10 << 20


STUCK = """
import subprocess, sys, time
subprocess.Popen([sys.executable, "-c", "while True: pass"])
for i in range(10**9):
    print(f"\\rencode   |###   | {i % 100:3d}% 00:0{i % 10}", end="", file=sys.stderr, flush=True)
    time.sleep(0.01)
"""


def test_a_case_past_its_timeout_stops_with_its_workers_and_says_how_far() -> None:
    import psutil  # type: ignore[import-untyped]

    got = scale.tree_peak([sys.executable, "-c", STUCK], timeout=3, terminal=True)
    assert got["timed_out"] and got["rc"] != 0 and got["seconds"] >= 3
    assert got["error"].startswith("wavetex: timed out after 3 s (progress: encode ")
    assert got["progress"].startswith("encode ") and "% at 00:0" in got["progress"]
    assert got["peak_rss"] > 5 << 20
    me = psutil.Process()
    assert not [p for p in me.children(recursive=True) if p.status() != psutil.STATUS_ZOMBIE]


def _row(case: str, path: str, seconds: float, **extra: object) -> dict:
    return {c: None for c in scale.COLUMNS} | {"case": case, "path": path, "samples": 8,
                                               "seconds": seconds, "peak_rss": 1 << 30,
                                               **extra}  # fmt: skip


def test_merged_rows_later_wins_and_keep_their_load(tmp_path: Path) -> None:
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"meta": {"load_start": "1.00 1.00 1.00", "commit": "abc"},
                               "rows": [_row("2x2x2", "default", 9.0),
                                        _row("2x2 RGB", "t2", 3.0)]}))  # fmt: skip
    rows = scale.merge([_row("2x2x2", "default", 5.0, load_start="2.00 2.00 2.00")], [old])
    got = {(r["case"], r["path"]): r for r in rows}
    assert got[("2x2x2", "default")]["seconds"] == 5.0
    assert got[("2x2x2", "default")]["load_start"] == "2.00 2.00 2.00"
    assert got[("2x2 RGB", "t2")]["load_start"] == "1.00 1.00 1.00"
    assert got[("2x2 RGB", "t2")]["commit"] == "abc"


def test_the_figure_has_both_panels_and_the_target(tmp_path: Path) -> None:
    rows = [_row("1024x1024 RGB", "default", 2.0, samples=3 << 20),
            _row("2048x2048 RGB", "default", 4.0, samples=12 << 20),
            _row("128x128x128", "default", 1.0, samples=2 << 20),
            _row("2048x2048x2048", "default", 600.0, samples=8 << 30,
                 error="wavetex: timed out after 600 s")]  # fmt: skip
    svg = scale.plot(rows, tmp_path / "scale.svg").read_text()
    assert svg.count("input samples (texels x channels)") == 2
    assert "target: 2 GiB" in svg and "3D u8, default: stopped/failed" in svg
    assert "2D RGB u8, default" in svg and "peak RSS, all processes (GiB)" in svg
    rows.append(_row("2048x2048 RGB", "t1", 8.0, samples=12 << 20))
    assert "2D RGB u8, t1" in scale.plot(rows, tmp_path / "all.svg").read_text()
    only = scale.plot(rows, tmp_path / "default.svg", ["default"]).read_text()
    assert "2D RGB u8, t1" not in only and "2D RGB u8, default" in only


def test_only_the_huge_inputs_of_each_series_are_kept() -> None:
    assert scale.is_huge(2, 65536) and scale.is_huge(2, 32768) and scale.is_huge(3, 2048)
    assert not scale.is_huge(2, 2048) and not scale.is_huge(3, 1024)  # 2048^2 RGB: 12 MiB


def test_sizes_name_their_series() -> None:
    """1024 is in both series; 2048 is 2048^2 RGB and 2048^3; 128 is 128^3 only (128^2 RGB
    is also a quick size)."""

    def chosen(*argv: str) -> list[tuple[int, int]]:
        return scale.cases(scale.parse(["--no-run", *argv]))

    assert chosen("--sizes", "1024,128") == [(2, 1024), (3, 1024), (3, 128)]
    assert chosen("--sizes", "2d:2048,3d:2048") == [(2, 2048), (3, 2048)]
    assert chosen("--sizes", "3d:2048") == [(3, 2048)]
    assert chosen("--sizes", "2048", "--only", "2d") == [(2, 2048)]
    assert chosen("--quick", "--sizes", "128") == [(2, 128), (3, 128)]  # quick 128² RGB too
    with pytest.raises(SystemExit):
        chosen("--sizes", "4d:16")


def test_a_case_is_stopped_when_the_disk_runs_low(tmp_path: Path) -> None:
    """Less free than min_free (here more than any disk has): stopped within a look or
    two at the disk, with its child, in one line; the disk's fall is reported."""
    got = scale.tree_peak([sys.executable, "-c", STUCK], timeout=60, terminal=True,
                          disks=[tmp_path], min_free=1 << 60)  # fmt: skip
    assert not got["timed_out"] and got["seconds"] < 30 and got["rc"] != 0
    assert got["error"].startswith("wavetex: stopped: under ")
    assert got["disk_peak"] is not None and got["disk_peak"] >= 0
    ok = scale.tree_peak([sys.executable, "-c", "pass"], timeout=60, disks=[tmp_path])
    assert ok["rc"] == 0 and ok["error"] == "" and ok["disk_peak"] is not None
