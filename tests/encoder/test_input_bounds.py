"""Inputs the encoder side must refuse before trusting them (issue 13, "Lower"): image files
cut short or damaged, which decoders may fill in silently (libjpeg fills a truncated JPEG
with grey and only warns), and containers whose decode needs more memory than allowed."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

import wavetex as wavetex_api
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


# --- the memory a decode needs, stated and bounded before it starts ----------------------------

BIG = 4096  # a constant BIG x BIG image: 2**24 texels, 64 MiB decoded, a few KB on disk
BOUND = 32 << 20  # --max-memory for the refusals: far below what the finest level needs


@pytest.fixture(scope="module")
def big_constant(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``big.wct``: a legitimately encoded constant image, huge in shape, tiny on disk (the
    shape of issue 13's crafted 20 KB file declaring 2**28 texels, at 2**24)."""
    import time

    import wavetex

    path = tmp_path_factory.mktemp("big") / "big.wct"
    start = time.perf_counter()
    wavetex.encode(np.full((BIG, BIG, 1), 7, np.uint8), path, kind="image")
    assert time.perf_counter() - start < 60  # about 2 s here: the test stays cheap
    assert path.stat().st_size < 64 << 10
    return path


def test_decode_beyond_max_memory_is_refused_naming_need_and_a_coarser_level(
    big_constant: Path, tmp_path: Path
):
    import re

    from wavetex.encoder.container import Container
    from wavetex.encoder.decoder import decode_memory

    work = tmp_path / "work"
    work.mkdir()
    (work / "big.wct").write_bytes(big_constant.read_bytes())
    result = wavetex("decode", "big.wct", "-o", "out.npy", "--max-memory", "32M", cwd=work)
    assert result.returncode == 2, result
    (line,) = result.stderr.splitlines()
    m = Container.open(big_constant).manifest
    assert line.startswith(f"wavetex: error: big.wct: decoding level {m.levels} of {m.levels} ")
    assert f"({BIG}x{BIG} x1) needs about" in line and "over the bound of 32 MiB" in line
    assert "--max-memory" in line
    assert decode_memory(m) > BOUND >= decode_memory(m, m.levels - 2)  # the checker can fail
    suggested = int(re.search(r"--level (\d+)", line).group(1))  # type: ignore[union-attr]
    assert suggested == m.levels - 2  # the finest level that fits
    assert sorted(p.name for p in work.iterdir()) == ["big.wct"]  # nothing written
    # the level it names decodes within the same bound
    ok = wavetex("decode", "big.wct", "-o", "out.npy", "--max-memory", "32M",
                 "--level", suggested, cwd=work)  # fmt: skip
    assert ok.returncode == 0, ok
    assert np.load(work / "out.npy").shape == (BIG // 4, BIG // 4)
    np.testing.assert_array_equal(np.load(work / "out.npy"), 7)


def test_the_python_decode_refuses_with_the_same_message(big_constant: Path, tmp_path: Path):
    from wavetex.encoder.container import Container
    from wavetex.encoder.decoder import decode
    from wavetex.encoder.errors import MemoryLimitError

    with pytest.raises(MemoryLimitError) as caught:
        decode(Container.open(big_constant), max_memory=BOUND)
    assert isinstance(caught.value, MemoryError)  # callers can catch the builtin
    with pytest.raises(MemoryLimitError) as public:  # the public API checks before require
        wavetex_api.decode(big_constant, max_memory=BOUND)
    assert str(public.value) == str(caught.value)
    work = tmp_path / "work"
    work.mkdir()
    (work / "big.wct").write_bytes(big_constant.read_bytes())
    cli = wavetex("decode", "big.wct", "-o", "out.npy", "--max-memory", str(BOUND), cwd=work)
    assert str(caught.value) == f"{big_constant}: " + cli.stderr.strip().split(": ", 3)[-1]


def test_a_job_refused_for_memory_says_what_it_needed():
    """The server's job message keeps a refusal's numbers (a MemoryLimitError is also a
    MemoryError, which alone reads "out of memory")."""
    from wavetex.encoder.errors import MemoryLimitError
    from wavetex.server.worker import one_line

    refusal = MemoryLimitError("/up/x.png: declares 9 samples, whose encode needs at least 72 B")
    assert one_line(refusal, Path("/up/x.png"), "x.png").startswith("x.png: declares 9 samples")
    assert one_line(MemoryError(), Path("/up/x.png"), "x.png").startswith("out of memory")


def test_a_png_write_counts_in_the_need(big_constant: Path, tmp_path: Path):
    """The integer image writers hold a float32 copy and the result: a bound that fits the
    decode and a .npy refuses the .png, before any work."""
    from wavetex.encoder.container import Container
    from wavetex.encoder.decoder import decode_memory

    m = Container.open(big_constant).manifest
    out_bytes = BIG * BIG * 4
    bound = max(decode_memory(m), out_bytes) + out_bytes // 2
    npy = wavetex("decode", big_constant, "-o", tmp_path / "a.npy", "--max-memory", bound,
                  cwd=tmp_path)  # fmt: skip
    assert npy.returncode == 0, npy
    png = wavetex("decode", big_constant, "-o", tmp_path / "a.png", "--max-memory", bound,
                  cwd=tmp_path)  # fmt: skip
    assert png.returncode == 2 and "needs about" in png.stderr, png
    assert not (tmp_path / "a.png").exists()


def test_the_default_bound_is_what_the_address_space_limit_leaves(big_constant: Path):
    """Without max_memory the bound is half the RAM or, under RLIMIT_AS (a server's job
    limit), what the limit leaves: a refusal in one message, not a MemoryError mid-decode."""
    script = f"""
import resource, sys
import numpy as np, wavetex
import wavetex.encoder.cli, wavetex.encoder.decoder
from wavetex.encoder.errors import MemoryLimitError
container = wavetex.open({str(big_constant)!r})  # everything loaded before the limit
page = resource.getpagesize()
used = int(open("/proc/self/statm").read().split()[0]) * page
resource.setrlimit(resource.RLIMIT_AS, (used + (48 << 20), resource.RLIM_INFINITY))
try:
    wavetex.decode(container)
except MemoryLimitError as exc:
    print("refused:", exc)
"""
    if not Path("/proc/self/statm").exists():
        pytest.skip("needs /proc/self/statm (Linux)")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=120)  # fmt: skip
    assert result.returncode == 0, result
    assert result.stdout.startswith(f"refused: {big_constant}: decoding level"), result.stdout
    assert "over the bound of" in result.stdout


@pytest.mark.parametrize("text", ["0", "-5", "lots", "1.5x", "nan", "inf", "1e30"])
def test_max_memory_must_be_a_byte_count(big_constant: Path, tmp_path: Path, text: str):
    result = wavetex("decode", big_constant, "-o", tmp_path / "a.npy", f"--max-memory={text}",
                     cwd=tmp_path)  # fmt: skip
    assert result.returncode == 2
    assert result.stderr == f"wavetex: error: --max-memory {text!r} is not a byte count " \
        "(e.g. 512M, 4G, 1000000)\n"  # fmt: skip


def test_max_memory_units():
    from wavetex.encoder.cli import parse_bytes

    assert parse_bytes("1000000") == 1000000
    assert parse_bytes("512M") == parse_bytes("512MiB") == parse_bytes("512mb") == 512 << 20
    assert parse_bytes("1.5G") == 3 << 29
    assert parse_bytes("2T") == 2 << 40


def _cases() -> dict[str, tuple[np.ndarray, dict[str, object]]]:
    rng = np.random.default_rng(3)
    noisy = rng.random((300, 400, 1)).astype(np.float32)
    return {
        "constant": (np.full((1024, 1024, 1), 7, np.uint8), {"kind": "image"}),
        "noise rgb": (rng.integers(0, 256, (512, 512, 3), dtype=np.uint8), {"kind": "image"}),
        "float voids": (np.where(noisy < 0.3, np.nan, noisy).astype(np.float32), {}),
        "volume": (
            rng.integers(0, 256, (48, 64, 40, 1), dtype=np.uint8),
            {"kind": "volume", "target_psnr": 60},
        ),  # fmt: skip
        "lossless": (rng.integers(0, 256, (256, 256, 1), dtype=np.uint8), {"lossless": True}),
    }


@pytest.mark.parametrize("name", list(_cases()))
def test_decode_memory_covers_the_measured_peak(tmp_path: Path, name: str):
    """decode_memory >= tracemalloc's peak of the decode (numpy reports its allocations),
    and not wildly above it, at the finest level and the one below."""
    import tracemalloc

    import wavetex
    from wavetex.encoder.decoder import SMALL_BYTES, decode, decode_memory

    data, options = _cases()[name]
    wavetex.encode(data, tmp_path / "x.wct", **options)
    for level in (None, -1):
        container = wavetex.open(tmp_path / "x.wct")
        m = container.manifest
        lv = m.levels if level is None else m.levels - 1
        tracemalloc.start()
        try:
            decode(container, lv)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        need = decode_memory(m, lv)
        assert peak <= need <= 3 * peak + SMALL_BYTES, (name, lv, peak, need)


# --- the least memory an encode needs, from the input's header ---------------------------------


def test_an_encode_beyond_max_memory_is_refused_from_the_header(tmp_path: Path):
    """A 4096x4096 constant PNG (a few KB) declares 2**24 samples: at least 128 MiB to
    encode. With --max-memory 64M it is refused before its pixels are read; 1G encodes."""
    from wavetex.encoder.cli import ENCODE_BYTES_PER_SAMPLE

    write_image(tmp_path / "flat.png", np.full((BIG, BIG, 1), 3, np.uint8), oiio.UINT8)
    assert (tmp_path / "flat.png").stat().st_size < 1 << 20
    assert BIG * BIG * ENCODE_BYTES_PER_SAMPLE > 64 << 20  # the checker can fail
    r = wavetex("encode", "flat.png", "-o", "flat.wct", "--max-memory", "64M", cwd=tmp_path)
    assert r.returncode == 2, r
    assert r.stderr == (
        f"wavetex: error: flat.png: declares {BIG * BIG} samples, whose encode needs at least "
        "128 MiB of memory, over the bound of 64 MiB; raise the bound with --max-memory\n"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flat.png"]
    ok = wavetex("encode", "flat.png", "-o", "flat.wct", "--max-memory", "1G", cwd=tmp_path)
    assert ok.returncode == 0, ok


def test_the_encode_bound_is_a_lower_bound(tmp_path: Path):
    """ENCODE_BYTES_PER_SAMPLE is never more than an encode holds: tracemalloc's peak per
    sample for a constant image (the sparsest tree) is above it."""
    import tracemalloc

    from wavetex.encoder.cli import ENCODE_BYTES_PER_SAMPLE
    from wavetex.encoder.encoding import EncodeOptions, encode_dataset

    write_image(tmp_path / "flat.png", np.full((1024, 1024, 1), 3, np.uint8), oiio.UINT8)
    tracemalloc.start()
    try:
        encode_dataset(read_dataset(tmp_path / "flat.png"), EncodeOptions())
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak >= 1024 * 1024 * ENCODE_BYTES_PER_SAMPLE, peak


@pytest.mark.parametrize(
    ("name", "options", "samples"),
    [("a.png", {}, 20 * 30 * 3), ("a.npy", {"channels_last": True}, 20 * 30 * 3),
     ("a.npy", {}, 20 * 30 * 3), ("a.raw", {"shape": (20, 30, 3)}, 20 * 30 * 3)],
)  # fmt: skip
def test_declared_samples_count_the_channels(tmp_path: Path, name, options, samples):
    from wavetex.encoder.readers import declared_samples

    pixels = np.zeros((20, 30, 3), np.uint8)
    path = tmp_path / name
    if name.endswith(".png"):
        write_image(path, pixels, oiio.UINT8)
    elif name.endswith(".npy"):
        np.save(path, pixels)
    else:
        path.write_bytes(pixels.tobytes())
    assert declared_samples(path, **options) == samples


@pytest.mark.parametrize(
    ("suffix", "dtype", "channels"),
    [(".png", "float32", 4), (".png", "int16", 1), (".png", "uint8", 3), (".tif", "uint16", 3),
     (".tif", "float32", 1), (".exr", "float32", 3), (".npy", "uint8", 2)],
)  # fmt: skip
def test_write_memory_covers_the_measured_peak(tmp_path: Path, suffix, dtype, channels):
    """write_memory >= tracemalloc's peak of png_display + write_array beyond the data."""
    import tracemalloc
    from types import SimpleNamespace

    from wavetex.encoder.output import png_display, png_uses_display, write_array, write_memory

    data = np.random.default_rng(5).random((256, 320, channels), np.float32) * 200
    manifest = SimpleNamespace(kind="image", source_dtype=dtype, stats={},
                               transform={"type": "none"}, nodata=None)  # fmt: skip
    path = tmp_path / f"out{suffix}"
    tracemalloc.start()
    try:
        write_array(path, data, np.dtype(dtype), *png_display(path, manifest, data))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    display = png_uses_display(path, np.dtype(dtype))
    assert peak <= write_memory(path, data.shape, np.dtype(dtype), display) + (64 << 10), peak
    assert path.stat().st_size > 0


def test_a_bound_below_every_level_names_no_level(big_constant: Path, tmp_path: Path):
    r = wavetex("decode", big_constant, "-o", tmp_path / "a.npy", "--max-memory", "1K",
                cwd=tmp_path)  # fmt: skip
    assert r.returncode == 2 and "over the bound of 1 KiB; raise the bound" in r.stderr, r
    assert "--level" not in r.stderr


# --- fixed-size formats and zip members: refused by their size, before they are read ------------


@pytest.mark.parametrize(
    ("name", "options", "message"),
    [("huge.hgt", {}, "bytes is not an SRTM tile"),
     ("huge.binary", {}, "a MERL table has 34992012"),
     ("huge.raw", {"shape": (8, 8), "dtype": "uint8"}, "but shape (8, 8) of uint8 needs 64")],
)  # fmt: skip
def test_a_huge_file_of_a_fixed_size_format_is_refused_unread(tmp_path: Path, name, options,
                                                              message):  # fmt: skip
    """A sparse 256 MiB file (no disk used): refused from its size, holding none of it."""
    import tracemalloc

    path = tmp_path / name
    with open(path, "wb") as f:
        f.truncate(256 << 20)
    tracemalloc.start()
    try:
        with pytest.raises(InputError, match=re.escape(message)):
            read_dataset(path, **options)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20, peak


def test_a_zip_bomb_member_is_refused_without_inflating_it(tmp_path: Path):
    import tracemalloc
    import zipfile

    from wavetex.encoder.readers import MAX_MODEL_BYTES

    path = tmp_path / "bomb_nbrdf.zip"
    zeros = bytes(1 << 20)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        with archive.open("gold.h5", "w", force_zip64=True) as member:
            for _ in range(MAX_MODEL_BYTES // len(zeros) + 48):
                member.write(zeros)
        archive.writestr("gold.json", "{}")
    assert path.stat().st_size < 1 << 20  # a small file that inflates to 64 MiB
    tracemalloc.start()
    try:
        with pytest.raises(InputError, match=r"gold\.h5 inflates to more than 16777216 bytes"):
            read_dataset(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 3 * MAX_MODEL_BYTES, peak  # zipfile joins its chunks: about twice the cap
