"""Inputs the encoder side must refuse before trusting them (issue 13, "Lower"): image files
cut short or damaged, which decoders may fill in silently (libjpeg fills a truncated JPEG
with grey and only warns), and containers whose decode needs more memory than allowed."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from tests.server.conftest import follow_job, start_server, upload
from wavetex.encoder.errors import InputError
from wavetex.encoder.readers import read_dataset

# format -> (suffix, OpenImageIO pixel type of the file)
FORMATS = {"jpeg": (".jpg", oiio.UINT8), "png": (".png", oiio.UINT8),
           "tiff": (".tif", oiio.UINT8), "exr": (".exr", oiio.HALF)}  # fmt: skip
KEPT = 0.6  # the share of a file's bytes a truncated copy keeps


def wavetex(*args: object, cwd: Path) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "wavetex.encoder", *map(str, args)]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=120, env=env)


def write_image(path: Path, pixels: np.ndarray, fmt: object) -> Path:
    """``pixels`` (H, W, C) written by OpenImageIO in pixel type ``fmt``."""
    out = oiio.ImageOutput.create(str(path))
    h, w, c = pixels.shape
    assert out is not None and out.open(str(path), oiio.ImageSpec(w, h, c, fmt))
    assert out.write_image(np.ascontiguousarray(pixels))
    out.close()
    return path


def noise_image(tmp: Path, name: str, fmt_name: str) -> Path:
    """A 256x300 RGB noise image (noise: no format compresses it to a few bytes)."""
    suffix, fmt = FORMATS[fmt_name]
    pixels = np.random.default_rng(7).integers(0, 256, (256, 300, 3), dtype=np.uint8)
    data = pixels.astype(np.float32) / 255 if fmt == oiio.HALF else pixels
    return write_image(tmp / f"{name}{suffix}", data, fmt)


def truncated(path: Path, kept: float = KEPT) -> Path:
    """A copy of ``path`` keeping the first ``kept`` of its bytes: ``cut-NAME``."""
    raw = path.read_bytes()
    cut = path.with_name("cut-" + path.name)
    cut.write_bytes(raw[: int(len(raw) * kept)])
    return cut


def assert_refused_as_damaged(result: subprocess.CompletedProcess[str], name: str) -> None:
    assert result.returncode == 2, result
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr  # no libpng line besides wavetex's own
    assert lines[0].startswith(f"wavetex: error: {name}: truncated or damaged image file")
    assert "Traceback" not in result.stderr


# --- truncated and damaged image files ---------------------------------------------------------


@pytest.mark.parametrize("fmt_name", list(FORMATS))
def test_a_truncated_image_is_refused_and_nothing_is_written(tmp_path: Path, fmt_name: str):
    intact = noise_image(tmp_path, "noise", fmt_name)
    cut = truncated(intact)
    # the checker can fail: the truncated file opens (its header is whole), so only the
    # decoder's own complaint tells it from an intact one
    assert oiio.ImageInput.open(str(cut)) is not None
    result = wavetex("encode", cut.name, "-o", "cut.wct", cwd=tmp_path)
    assert_refused_as_damaged(result, cut.name)
    assert not (tmp_path / "cut.wct").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([intact.name, cut.name])
    ok = wavetex("encode", intact.name, "-o", "intact.wct", cwd=tmp_path)
    assert ok.returncode == 0 and ok.stderr == "", ok
    assert (tmp_path / "intact.wct").stat().st_size > 0


@pytest.mark.parametrize("kept", [0.1, 0.9, 0.999])
def test_a_jpeg_cut_anywhere_after_its_header_is_refused(tmp_path: Path, kept: float):
    cut = truncated(noise_image(tmp_path, "noise", "jpeg"), kept)
    with pytest.raises(InputError, match=r"cut-noise\.jpg: truncated or damaged image file"):
        read_dataset(cut)


def test_a_jpeg_with_damaged_entropy_data_is_refused(tmp_path: Path):
    intact = noise_image(tmp_path, "noise", "jpeg")
    raw = bytearray(intact.read_bytes())
    raw[len(raw) // 2 : len(raw) // 2 + 64] = b"\xff\xd9" * 32  # end-of-image markers inside
    damaged = tmp_path / "damaged.jpg"
    damaged.write_bytes(bytes(raw))
    with pytest.raises(InputError, match=r"damaged\.jpg: truncated or damaged image file"):
        read_dataset(damaged)
    assert read_dataset(intact).data.shape == (256, 300, 3)


@pytest.mark.data
@pytest.mark.parametrize("rel", ["aerial/IMG_2168.JPG", "hdr/Tiles_GoldenGate.exr"])
def test_real_files_truncated_are_refused(tmp_path: Path, shared_data: Path, rel: str):
    source = shared_data / rel
    copy = tmp_path / source.name
    copy.write_bytes(source.read_bytes())
    cut = truncated(copy)
    result = wavetex("encode", cut.name, "-o", "cut.wct", cwd=tmp_path)
    assert_refused_as_damaged(result, cut.name)
    assert not (tmp_path / "cut.wct").exists()


def test_an_uploaded_truncated_jpeg_fails_as_a_job_with_that_reason(tmp_path: Path):
    cut = truncated(noise_image(tmp_path, "photo", "jpeg"))
    server = start_server(tmp_path / "data")
    try:
        with server.client() as client:
            job, _ = follow_job(client, upload(client, cut.read_bytes(), "holiday.jpg")["id"])
            assert job["state"] == "failed", job
            assert job["error"].startswith("holiday.jpg: truncated or damaged image file"), job
            assert "\n" not in job["error"]
            assert client.get("/v1/datasets").json()["total"] == 0
    finally:
        server.stop()
