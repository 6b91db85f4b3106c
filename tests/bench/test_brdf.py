"""``python -m wavetex.bench.brdf``: the log-domain SVD baseline (exact at full rank, its
bytes per rank), the sphere mask against the brdf scene's own pixels, and the quick run's
table."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wavetex.bench import baselines
from wavetex.bench.brdf import psnr, sphere_mask
from wavetex.bench.defaults import render
from wavetex.encoder.encoding import EncodeOptions, encode_dataset
from wavetex.encoder.readers import read_dataset


def test_log_domain_svd_is_exact_at_full_rank_and_coarser_below() -> None:
    rng = np.random.default_rng(3)
    table = np.exp(rng.normal(0, 3, (6, 5, 8, 2))).astype(np.float32)  # 6 orders of magnitude
    scale = 2.0**-6
    factors = baselines.svd_factors(table, scale)
    assert baselines.svd_rank_bytes(factors, np.float16) == (30 + 8) * 2 * 2
    assert baselines.svd_rank_bytes(factors, np.float32) == (30 + 8) * 2 * 4
    full = baselines.svd_reconstruct(factors, 8, table.shape[:-1], scale, np.float32)
    assert np.allclose(full, table, rtol=1e-4)
    low = baselines.svd_reconstruct(factors, 2, table.shape[:-1], scale, np.float32)
    assert not np.allclose(low, table, rtol=1e-2)


@pytest.mark.gl
def test_sphere_mask_holds_every_pixel_the_table_changes(tmp_path: Path) -> None:
    ds = read_dataset("analytic:ward:16")
    for name, options in (
        ("coarse", EncodeOptions(target_ratio=40)),
        ("exact", EncodeOptions(lossless=True)),
    ):
        encode_dataset(ds, options).write(str(tmp_path / f"{name}.wct"))
    coarse, _ = render(tmp_path / "coarse.wct", tmp_path / "coarse.png", "brdf")
    exact, _ = render(tmp_path / "exact.wct", tmp_path / "exact.png", "brdf")
    mask = sphere_mask(exact.shape[1], exact.shape[0])
    changed = (coarse[..., :3] != exact[..., :3]).any(axis=-1)
    assert changed.sum() > 0.5 * mask.sum()  # the check can see a difference
    assert not (changed & ~mask).any()  # and none outside the sphere
    assert mask.mean() < 0.5 and np.isfinite(psnr(coarse, exact, mask))
    assert psnr(exact, exact, mask) == float("inf")


@pytest.mark.gl
def test_quick_table(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "wavetex.bench.brdf", "--quick", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    record = json.loads((tmp_path / "brdf_quick.json").read_text())
    text = (tmp_path / "brdf_quick.md").read_text()
    assert "| material | ratio | GPU bytes | SVD rank |" in text and "Findings:" in text
    (row,) = record["rows"]
    assert row["material"] == "analytic:ward:16" and row["outside_equal"]
    assert 0 < row["svd_bytes"] <= row["gpu_bytes"] < row["svd_bytes"] + row["gpu_bytes"]
    for key in ("wavetex", "svd"):
        assert 0.9 < row[key]["ssim"] <= 1.0 and row[key]["psnr"] > 30
        assert row[key]["table_psnr"] > 30
