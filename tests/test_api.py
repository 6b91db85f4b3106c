"""The small public Python API: ``wavetex.encode``, ``open``, ``decode``, ``sample`` and
``__version__``, exactly these in ``__all__``, each doing what its docstring says."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest

import wavetex
from wavetex.encoder.container import Container
from wavetex.encoder.errors import InputError, WavetexError

DOCUMENTED = {"encode", "open", "decode", "sample", "__version__"}


def test_all_is_exactly_the_documented_surface():
    assert set(wavetex.__all__) == DOCUMENTED
    assert len(wavetex.__all__) == len(DOCUMENTED)
    for name in DOCUMENTED:
        assert getattr(wavetex, name) is not None, name
        assert name in (wavetex.__doc__ or ""), f"{name} is not documented"


def test_version_is_the_package_metadata():
    assert wavetex.__version__ == version("wavetex")
    assert wavetex.__version__[0].isdigit()


def test_import_is_cheap():
    """``import wavetex`` loads neither numpy nor any part of wavetex."""
    code = (
        "import sys, wavetex\n"
        "print(sorted(m for m in sys.modules if m.startswith(('numpy', 'wavetex.'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def _ramp() -> np.ndarray:
    y, x = np.meshgrid(np.arange(24), np.arange(40), indexing="ij")
    return np.stack([x * 6, y * 10, x + y], -1).astype(np.uint8)


def test_encode_open_decode_sample_round_trip(tmp_path: Path):
    data = _ramp()
    out = tmp_path / "ramp.wct"
    encoded = wavetex.encode(data, out, lossless=True, kind="image")
    assert out.is_file()
    assert encoded.manifest.kind == "image" and encoded.manifest.shape == (24, 40)

    container = wavetex.open(out)
    assert isinstance(container, Container)
    decoded = wavetex.decode(container)
    assert decoded.shape == (24, 40, 3) and decoded.dtype == np.float32
    np.testing.assert_allclose(decoded, data, atol=1e-3)  # lossless, f32
    np.testing.assert_array_equal(wavetex.decode(out), decoded)  # a path works too
    np.testing.assert_array_equal(wavetex.decode(encoded), decoded)  # and the Encoded
    assert wavetex.decode(out, level=0).shape[:-1] == tuple(
        -(-s // 2**encoded.manifest.levels) for s in (24, 40)
    )

    # texel centres of (row 5, column 17) and (row 20, column 3)
    points = [[(5 + 0.5) / 24, (17 + 0.5) / 40], [(20 + 0.5) / 24, (3 + 0.5) / 40]]
    values = wavetex.sample(out, points)
    assert values.shape == (2, 3) and values.dtype == np.float32
    np.testing.assert_allclose(values, data[[5, 20], [17, 3]], atol=1e-3)


def test_encode_reads_files_with_the_cli_options(tmp_path: Path):
    path = tmp_path / "field.npy"
    np.save(path, np.linspace(0, 1, 32 * 48, dtype=np.float32).reshape(32, 48))
    encoded = wavetex.encode(str(path), target_ratio=4)
    assert encoded.manifest.shape == (32, 48)
    assert encoded.manifest.selection["mode"] == "ratio"
    assert encoded.manifest.stats["ratio"] >= 4


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: wavetex.encode(_ramp(), colour="none"), "unknown encode options colour"),
        (lambda: wavetex.encode(_ramp(), lossless=True, target_psnr=30), "lossless"),
        (lambda: wavetex.encode(_ramp(), threshold=1, target_ratio=3), "at most one"),
        (lambda: wavetex.encode(_ramp(), material="x"), "for files only"),
        (lambda: wavetex.open("missing.wct"), "missing.wct"),
    ],
)
def test_user_errors_are_wavetex_errors(call, message):
    with pytest.raises(WavetexError, match=message) as caught:
        call()
    assert isinstance(caught.value, ValueError)


def test_sample_checks_its_points(tmp_path: Path):
    encoded = wavetex.encode(_ramp(), lossless=True)
    with pytest.raises(InputError, match=r"expected \(m, 2\)"):
        wavetex.sample(encoded, [0.5, 0.5])
    with pytest.raises(InputError, match="unknown filter"):
        wavetex.sample(encoded, [[0.5, 0.5]], filter="cubic")


def test_a_2d_array_gets_a_hint():
    with pytest.raises(InputError, match=r"pass data\[\.\.\., None\]"):
        wavetex.encode(np.zeros((16, 24), np.float32))
    assert wavetex.encode(np.zeros((16, 24, 1), np.float32)).manifest.channels == 1
