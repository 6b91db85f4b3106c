"""The real datasets of ../shared/data through the command, one of each kind (skipped when
the folder is absent; wavetex.bench.shared_data runs all of them)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.encoder.test_cli import wavetex

CASES = [
    ("aerial/IMG_2168.JPG", (3456, 4608, 3)),
    ("hdr/ScanLines_Tree.exr", (906, 928, 4)),
    ("dem/N37W118.hgt", (1201, 1201)),
    ("volume/brainmask.mgz", (256, 256, 256)),
    ("brdf/merl_nbrdf.zip#alum-bronze", (90, 90, 180, 3)),
]


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize(("rel", "shape"), CASES)
def test_encode_info_decode_real_data(tmp_path, shared_data, rel, shape):
    source = str(shared_data / rel)
    r = wavetex("encode", source, "-o", "x.wct", "--target-psnr", "42", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    info = json.loads(wavetex("info", "x.wct", "--json", cwd=tmp_path).stdout)
    assert info["psnr"] >= 42 and info["ratio"] > 1
    assert wavetex("decode", "x.wct", "-o", "x.npy", cwd=tmp_path).returncode == 0
    decoded = np.load(tmp_path / "x.npy")
    assert decoded.shape == shape and np.isfinite(decoded).all()
