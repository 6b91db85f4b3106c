"""The ``wavetex`` command as a user runs it: real files, a real process, exit codes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from tests.encoder.strategies import make_data

INFO_KEYS = {
    "kind",
    "shape",
    "channels",
    "dtype",
    "levels",
    "base_levels",
    "quant",
    "node_count",
    "gpu_bytes",
    "source_bytes",
    "ratio",
    "rms",
    "psnr",
    "max_abs_error",
    "encode_seconds",
    # issue 12: what the PSNR is, the valid values, the default's class
    "peak",
    "metric",
    "coded_rms",
    "rms_rel_error",
    "median_rel_error",
    "range",
    "window",
    "valid_samples",
    "void_samples",
    "default_target",
    "note",
    "transform",
    "nodata",
}


def wavetex(*args: object, cwd: Path) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "wavetex.encoder", *map(str, args)]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=120, env=env)


def write_png(path: Path, pixels: np.ndarray) -> None:
    out = oiio.ImageOutput.create(str(path))
    h, w, c = pixels.shape
    fmt = oiio.UINT8 if pixels.dtype == np.uint8 else oiio.UINT16
    assert out.open(str(path), oiio.ImageSpec(w, h, c, fmt))
    assert out.write_image(pixels)
    out.close()


def read_image(path: Path) -> np.ndarray:
    inp = oiio.ImageInput.open(str(path))
    pixels = inp.read_image(inp.spec().format)
    inp.close()
    return pixels


@pytest.fixture
def png(tmp_path: Path) -> tuple[Path, np.ndarray]:
    pixels = make_data((75, 130), 3, "uint8", "smooth", 7)
    path = tmp_path / "photo.png"
    write_png(path, pixels)
    return path, pixels


def test_encode_info_decode_png(tmp_path, png):
    path, pixels = png
    r = wavetex(
        "encode", path, "-o", "photo.wct", "--target-psnr", "38", "--quant", "u8", cwd=tmp_path
    )
    assert r.returncode == 0, r.stderr
    assert "photo.wct: image 75x130 x3 uint8" in r.stdout
    info = wavetex("info", "photo.wct", "--json", cwd=tmp_path)
    assert info.returncode == 0, info.stderr
    record = json.loads(info.stdout)
    assert INFO_KEYS <= record.keys()
    assert record["shape"] == [75, 130] and record["dtype"] == "uint8"
    assert record["psnr"] >= 38

    assert wavetex("decode", "photo.wct", "-o", "back.png", cwd=tmp_path).returncode == 0
    pin = record["manifest_sha256"]  # what a user pins a served copy of this file to
    assert f"manifest sha256 {pin}" in wavetex("info", "photo.wct", cwd=tmp_path).stdout
    wrong = wavetex("decode", "photo.wct", "-o", "x.npy", "--manifest-sha256", "0" * 64,
                    cwd=tmp_path)  # fmt: skip
    assert wrong.returncode == 2 and "(the pinned manifest sha256)" in wrong.stderr
    assert wrong.stderr.count("\n") == 1 and not (tmp_path / "x.npy").exists()
    pinned = wavetex("info", "photo.wct", "--manifest-sha256", pin, cwd=tmp_path)
    assert pinned.returncode == 0, pinned.stderr
    back = read_image(tmp_path / "back.png")
    assert back.dtype == np.uint8 and back.shape == pixels.shape
    # the PNG is the float decode rounded to uint8: its PSNR is the reported one, +- rounding
    rms = float(np.sqrt(np.mean((back.astype(float) - pixels) ** 2)))
    assert abs(rms - record["rms"]) <= 0.5

    assert (
        wavetex("decode", "photo.wct", "-o", "lo.npy", "--level", "3", cwd=tmp_path).returncode == 0
    )
    assert np.load(tmp_path / "lo.npy").shape == (3, 5, 3)  # ceil(75 / 32), ceil(130 / 32)


def test_decode_npy_keeps_the_original_shape(tmp_path):
    vol = make_data((9, 14, 5), 1, "uint16", "noise", 3)[..., 0]
    np.save(tmp_path / "v.npy", vol)
    assert wavetex("encode", "v.npy", "-o", "v.wct", "--lossless", cwd=tmp_path).returncode == 0
    assert wavetex("decode", "v.wct", "-o", "out.npy", cwd=tmp_path).returncode == 0
    out = np.load(tmp_path / "out.npy")
    assert out.dtype == np.float32 and out.shape == vol.shape
    assert np.array_equal(out, vol.astype(np.float32))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["encode", "missing.png", "-o", "x.wct"], "missing.png"),
        (["encode", "photo.png", "-o", "x.png"], "output must end in one of .wct"),
        (["encode", "photo.png", "-o", "nodir/x.wct"], "does not exist"),
        (["encode", "photo.png", "-o", "x.wct", "--target-ratio", "1e9"], "not reachable"),
        (["encode", "photo.png", "-o", "x.wct", "--target-psnr", "-1"], "not a positive"),
        (["encode", "photo.png", "-o", "x.wct", "--max-width", "1000"], "not a power of two"),
        # issue 12: NaN/Inf are nodata now, not an error; a non-finite --nodata still is
        (["encode", "nan.npy", "-o", "x.wct", "--nodata", "nan"], "nodata nan is not a finite"),
        (["info", "junk.wct"], "bad magic"),
        (["info", "cut.wct"], "truncated"),
        (["decode", "good.wct", "-o", "x.png", "--level", "99"], "--level 99 outside"),
        (["decode", "good.wct", "-o", "x.jpg"], "output must end in one of"),
        (["nosuchcommand"], "unknown command"),
        (["info", "ftp://example.org/x.wct"], "wavetex reads no ftp:// URLs"),
    ],
)
def test_user_errors_are_one_line_and_leave_no_file(tmp_path, png, args, message):
    write_png(tmp_path / "photo.png", png[1])
    bad = np.ones((3, 4), np.float32)
    bad[1, 2] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    (tmp_path / "junk.wct").write_bytes(b"\x89PNG" + bytes(100))
    assert wavetex("encode", "photo.png", "-o", "good.wct", cwd=tmp_path).returncode == 0
    (tmp_path / "cut.wct").write_bytes((tmp_path / "good.wct").read_bytes()[:5000])
    before = sorted(p.name for p in tmp_path.iterdir())

    r = wavetex(*args, cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert message in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_version():
    from importlib.metadata import version

    for flag in ("--version", "-V"):
        r = wavetex(flag, cwd=Path.cwd())
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() == f"wavetex {version('wavetex')}"


def test_help_has_one_line_per_command():
    from importlib.metadata import entry_points

    r = wavetex("--help", cwd=Path.cwd())
    assert r.returncode == 0
    names = {ep.name for ep in entry_points(group="wavetex.commands")}
    lines = {
        line.split()[0]: line
        for line in r.stdout.splitlines()
        if line.startswith("  ") and line.split()
    }
    for name in names:
        assert name in lines, name
        assert len(lines[name].split()) > 2, f"{name} has no description: {lines[name]!r}"
    bare = wavetex(cwd=Path.cwd())  # no command: the same text on stderr, status 2
    assert bare.returncode == 2 and bare.stderr.strip() == r.stdout.strip()


def test_the_dispatcher_imports_only_the_command_it_runs():
    """``wavetex --help`` imports no part built on the encoder, nor numpy."""
    probe = (
        "import sys\nfrom wavetex.encoder.cli import main\n"
        "main(['--help'])\n"
        "print(sorted(m for m in sys.modules if m.startswith(('wavetex.client', "
        "'wavetex.server', 'wavetex.check', 'wavetex.bench', 'numpy'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout


def _commands() -> list[str]:
    from importlib.metadata import entry_points

    return sorted(ep.name for ep in entry_points(group="wavetex.commands"))


@pytest.mark.parametrize("command", _commands())
def test_usage_errors_are_one_line_for_every_command(tmp_path, command):
    r = wavetex(command, "--no-such-flag", cwd=tmp_path)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"wavetex: error: {command}: "), lines[0]
    assert "--no-such-flag" in lines[0] or "required" in lines[0], lines[0]


def test_usage_error_of_a_mode_conflict(tmp_path, png):
    r = wavetex("encode", png[0], "-o", "x.wct", "--lossless", "--target-ratio", "3", cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip() == (
        "wavetex: error: encode: argument --target-ratio: not allowed with argument --lossless"
    ), r.stderr


def test_encode_help_lists_every_option_with_help():
    from wavetex.encoder.options import ENCODE_OPTIONS

    r = wavetex("encode", "--help", cwd=Path.cwd())
    assert r.returncode == 0
    for spec in ENCODE_OPTIONS:
        assert spec.flag in r.stdout
        assert spec.help.split()[0] in r.stdout


def test_info_names_the_metric_and_the_voids(tmp_path):
    """An SRTM tile with voids, no options: PSNR against the valid range at the elevation
    default; ``--nodata`` from the command line replaces the file's -32768."""
    y, x = np.mgrid[0:1201, 0:1201] / 1201
    heights = np.rint(1800 + 700 * np.sin(6 * x) * np.cos(4 * y)).astype(">i2")
    heights[50:90, 100:160] = -32768
    heights.tofile(tmp_path / "N05E005.hgt")
    r = wavetex("encode", "N05E005.hgt", "-o", "dem.wct", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    lo, hi = int(heights[heights != -32768].min()), int(heights.max())
    assert f"dB against the valid range {lo}..{hi}," in r.stdout
    assert "x1 + validity mask int16" in r.stdout and "2400 void samples" in r.stdout
    record = json.loads(wavetex("info", "dem.wct", "--json", cwd=tmp_path).stdout)
    assert record["metric"] == "psnr-valid-range" and record["peak"] == hi - lo
    assert record["range"] == [lo, hi] and record["void_samples"] == 2400
    assert record["valid_samples"] == 1201 * 1201 - 2400
    assert record["default_target"]["class"] == "elevation" and record["psnr"] >= 50
    assert record["nodata"] == {"value": -32768.0}
    assert record["median_rel_error"] is None  # a linear domain: no relative error
    r = wavetex("encode", "N05E005.hgt", "-o", "own.wct", "--nodata", str(lo), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    own = json.loads(wavetex("info", "own.wct", "--json", cwd=tmp_path).stdout)
    assert own["nodata"] == {"value": float(lo)} and own["range"][0] == -32768


def test_info_of_a_container_that_names_no_metric():
    """A format version 2 manifest has none of issue 12's stats: the line says only the PSNR."""
    from wavetex.encoder.cli import _summary, info_record

    m = {
        "kind": "image",
        "name": "old",
        "shape": [4, 4],
        "channels": 1,
        "source_dtype": "uint8",
        "levels": 2,
        "base_levels": 0,
        "quant": "u8",
        "node_count": 5,
        "texture_width": 4,
        "version": 2,
        "stats": {"gpu_bytes": 10, "ratio": 1.6, "psnr": 41.5, "max_abs_error": 3.0,
                  "encode_seconds": 0.1},
    }  # fmt: skip
    line = _summary(m, "old.wct")
    assert "PSNR 41.50 dB, max error 3" in line and "x1 uint8" in line and "note" not in line
    record = info_record(m)
    assert record["metric"] is None and record["transform"] == {"type": "none"}


@pytest.mark.parametrize("args", [["--help"], ["--version"]])
def test_a_reader_that_leaves_early_is_no_error(args):
    """`wavetex --help | head -1`: the pipe closes before wavetex writes; exit 0, no traceback."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "wavetex.encoder", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # before the interpreter has even started: its write gets EPIPE
    with proc.stderr:
        err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0, err
    assert "Traceback" not in err and "Error" not in err


def test_info_of_a_container_with_mistyped_stats_is_no_traceback(tmp_path):
    """Nothing checks the stats on read: a crafted file's strings, lists and objects where
    numbers belong print as ``?`` (null in --json), one line, exit 0."""
    import dataclasses

    from wavetex import encode

    encoded = encode(np.arange(64, dtype=np.float32).reshape(8, 8, 1))
    stats = {"ratio": "lots", "psnr": "high", "metric": "psnr-type-max", "peak": [1],
             "range": "ab", "window": [0, 1, 2], "max_abs_error": {}, "encode_seconds": None,
             "gpu_bytes": 1.5, "note": 7, "valid_samples": True, "default_target": "x"}  # fmt: skip
    crafted = dataclasses.replace(encoded.manifest, stats=stats)
    dataclasses.replace(encoded, manifest=crafted).write(str(tmp_path / "crafted.wct"))
    r = wavetex("info", "crafted.wct", cwd=tmp_path)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert r.stdout.splitlines()[0] + "\n" == (
        "crafted.wct: array 8x8 x1 float32, "
        f"{crafted.levels} levels (base {crafted.base_levels}), {crafted.quant}, "
        f"{crafted.node_count} nodes, 1.5 GPU bytes, ratio ?, PSNR ? against the type "
        "maximum ?, max error ?, ? s\n"
    )
    record = json.loads(wavetex("info", "crafted.wct", "--json", cwd=tmp_path).stdout)
    assert record["ratio"] is None and record["psnr"] is None and record["peak"] is None
    assert record["range"] is None and record["window"] is None and record["note"] is None
    assert record["metric"] == "psnr-type-max" and record["gpu_bytes"] == 1.5
    assert record["valid_samples"] is None and record["default_target"] is None  # a bool: no count
