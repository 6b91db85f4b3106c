"""The ASTC baseline (:mod:`wavetex.bench.baselines`, Debian's astcenc): a round trip of
smooth noise holds 128 bits per block exactly, decodes what astcenc's own test mode
decodes, loses more as the block grows; the 3D path (PNG slices in, KTX out) keeps the
axes; without astcenc, one line says how to install it."""

from __future__ import annotations

import math
import shutil
import subprocess
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from wavetex.bench import baselines
from wavetex.bench.datasets import smooth_noise
from wavetex.encoder.errors import InputError

pytestmark = pytest.mark.skipif(
    shutil.which("astcenc") is None, reason="astcenc absent (.ci/setup: apt-get install astcenc)"
)


def _psnr(a: np.ndarray, rec: np.ndarray, peak: float = 255.0) -> float:
    err = a.astype(np.float64) - rec.astype(np.float64)
    return 20 * math.log10(peak / math.sqrt(float(np.mean(err**2))))


@pytest.fixture(scope="module")
def noise() -> np.ndarray:
    # 240 = a whole number of 4x4, 6x6 and 8x8 blocks, so the bytes hold no padding
    return smooth_noise((240, 240), 3, seed=3)


@pytest.fixture(scope="module")
def coded(noise: np.ndarray) -> dict[str, tuple[baselines.ASTC, np.ndarray]]:
    out = {}
    for block in ("4x4", "6x6", "8x8"):
        astc = baselines.astc_encode(noise, block, "medium")
        out[block] = (astc, baselines.astc_decode(astc))
    return out


def test_2d_bits_exact(noise: np.ndarray, coded: dict) -> None:
    for block, (astc, rec) in coded.items():
        bx, by = map(int, block.split("x"))
        assert astc.nbytes == 16 * (240 // bx) * (240 // by)
        bits = Fraction(8 * astc.nbytes, noise.shape[0] * noise.shape[1])
        assert bits == Fraction(128, bx * by)
        assert baselines.astc_bits(block) == 128 / (bx * by)
        assert rec.shape == noise.shape and rec.dtype == np.uint8


def test_2d_psnr_rises_as_the_block_shrinks(noise: np.ndarray, coded: dict) -> None:
    p = {block: _psnr(noise, rec) for block, (_, rec) in coded.items()}
    assert p["4x4"] > p["6x6"] > p["8x8"], p
    # smooth noise at 2 bpt: measured 45 dB (astcenc 4.2 -medium); a channel swap or a
    # flipped image lands near 20 dB
    assert p["8x8"] > 38, p


def test_2d_decode_is_astcenc_test_mode(noise: np.ndarray, coded: dict, tmp_path: Path) -> None:
    """-cl then -dl through our files decodes exactly what ``astcenc -tl`` (compress and
    decompress in one process) writes: no channel, row or orientation slip in the PNGs."""
    baselines._write_png(tmp_path / "in.png", noise)
    subprocess.run(["astcenc", "-tl", str(tmp_path / "in.png"), str(tmp_path / "out.png"),
                    "6x6", "-medium", "-silent"], check=True, capture_output=True)  # fmt: skip
    ref = baselines._read_png(tmp_path / "out.png")[..., :3]
    np.testing.assert_array_equal(coded["6x6"][1], ref)


def test_3d_volume() -> None:
    vol = smooth_noise((12, 16, 20), 1, seed=5)  # (d, h, w): distinct, so a swap shows
    astc4 = baselines.astc_encode(vol, "4x4x4", "medium")
    rec4 = baselines.astc_decode(astc4)
    assert rec4.shape == vol.shape
    assert astc4.nbytes == 16 * 3 * 4 * 5  # 2.00 bits per texel exactly
    assert Fraction(8 * astc4.nbytes, vol.size) == 2
    astc6 = baselines.astc_encode(vol, "6x6x6", "medium")
    rec6 = baselines.astc_decode(astc6)
    assert astc6.nbytes == 16 * 2 * 3 * 4  # 12x16x20 padded to 12x18x24
    p4, p6 = _psnr(vol, rec4), _psnr(vol, rec6)
    # measured 51 and 44 dB on 17x23x30 noise; a transposed slice stack reads near 20
    assert p4 > p6 > 35, (p4, p6)


def test_3d_scaled_16_bit_odd_width() -> None:
    """12-bit data scaled to 8 bits and back (as BC4), a width whose R8 rows are not a
    multiple of 4 bytes (KTX 1's row alignment)."""
    vol = smooth_noise((9, 10, 13), 1, seed=7).astype(np.uint16) * 16 + 5
    astc, rec = baselines.astc_scaled(vol, "4x4x4", "medium")
    assert rec.shape == vol.shape and rec.dtype == np.float32
    span = float(vol.max() - vol.min())
    # 8-bit steps of the range alone cap this at ~59 dB; ASTC's loss comes on top
    assert 35 < _psnr(vol, rec, span) < 60
    assert abs(float(rec.mean()) - float(vol.mean())) < span / 255


def test_no_astcenc_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(InputError, match="apt-get install astcenc") as err:
        baselines.astc_encode(np.zeros((8, 8, 3), np.uint8), "4x4")
    assert "\n" not in str(err.value)


def test_block_must_fit_the_array() -> None:
    with pytest.raises(ValueError, match="4x4x4"):
        baselines.astc_encode(np.zeros((8, 8, 3), np.uint8), "4x4x4")


def test_scoreboard_rows_and_rules(tmp_path: Path) -> None:
    """The scoreboard's rows on a small synthetic photo and volume: every target of the
    kind, ASTC at its exact bits, wavetex at the target's bits, diff = wavetex - anchor,
    pass/miss by the target's rule, and the summary's averages of those rows."""
    from wavetex.bench import scoreboard
    from wavetex.bench.datasets import synthetic

    rows = []
    for item in (synthetic((128, 128), 3, seed=1), synthetic((24, 24, 24), 1, seed=2)):
        mine = scoreboard.rows_for(item, "medium")
        want = [(t.name, t.against) for t in scoreboard.TARGETS if t.kind == item.kind]
        assert [(r["target"], r["against"]) for r in mine] == want
        rows += mine
    for r in rows:
        key = (r["kind"], r["target"], r["against"])
        t = next(t for t in scoreboard.TARGETS if (t.kind, t.name, t.against) == key)
        assert r["diff_db"] == r["wavetex"]["psnr"] - r["baseline"]["psnr"]
        assert r["met"] == (r["diff_db"] > t.margin if t.strict else r["diff_db"] >= t.margin)
        if t.bits is not None:  # wavetex never over the target's bits; under by at most
            # 10%: the bytes come in whole nodes, coarse on 24^3 (measured 1.935 of 2.0)
            assert 0.9 * t.bits <= r["wavetex"]["bits_per_texel"] <= t.bits * (1 + 1e-9)
        if r["against"].startswith("ASTC"):
            assert r["baseline"]["bits_per_texel"] == baselines.astc_bits(r["against"][5:])
    for s in scoreboard.summary(rows):
        mine = [r for r in rows if (r["kind"], r["target"], r["against"]) ==
                (s["kind"], s["target"], s["against"])]  # fmt: skip
        assert s["rows"] == len(mine) == 1
        assert s["average_diff_db"] == pytest.approx(mine[0]["diff_db"])
    # the plot of those rows: one panel per dataset, a line per run, every anchor named
    record = {
        "rows": rows,
        "datasets": [{"dataset": n} for n in dict.fromkeys(r["dataset"] for r in rows)],
    }
    path = tmp_path / "scoreboard.png"
    labels = scoreboard.plot([("a", record), ("b", record)], path)
    assert path.read_bytes().startswith(b"\x89PNG")
    assert labels == [
        "wavetex a",
        "wavetex b",
        *dict.fromkeys("ASTC" if r["against"].startswith("ASTC") else r["against"] for r in rows),
    ]
