"""``wavetex render``: the quad scene's PNG and float output against the reference decoder,
the auto level and prefix upload it reports, one-line errors that leave no file, and the
dispatch to ``wavetex.client.scenes``."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path
from types import ModuleType, SimpleNamespace

import numpy as np
import pytest

from tests.client.pngs import read_png
from wavetex.client.cli import quad_pixels, render_main
from wavetex.client.context import HeadlessContext
from wavetex.encoder.container import Container
from wavetex.encoder.decoder import sample
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.plan import full_bytes, level_prefix

# As in test_quad.py: the shader picks the reference's texels and sums in its order, so
# only float32 rounding of values of the order of the range differs (~1e-7 of it).
TOLERANCE = 1e-5


def _write(path: Path, data: np.ndarray, options: EncodeOptions) -> Path:
    encode(data, options).write(str(path))
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    """An RGB u8 image 48 x 64 (h = 6, b = 2) and a float volume 12 x 16 x 20 (h = 5)."""
    d = tmp_path_factory.mktemp("wct")
    rng = np.random.default_rng(5)
    y, x = np.meshgrid(np.linspace(0, 3, 48), np.linspace(0, 3, 64), indexing="ij")
    smooth = np.stack([np.sin(x + 2 * y + c) for c in range(3)], axis=-1) * 100 + 128
    image = np.clip(smooth + 60 * rng.random(smooth.shape) * (x < 1.5)[..., None], 0, 255)
    grids = np.meshgrid(*[np.linspace(0, 2, s) for s in (12, 16, 20)], indexing="ij")
    volume = (np.sin(sum(grids)) + 0.3 * rng.random(grids[0].shape))[..., None]
    return SimpleNamespace(
        image=_write(d / "image.wct", image.astype(np.uint8), EncodeOptions(base_levels=2)),
        volume=_write(d / "volume.wct", volume.astype(np.float32), EncodeOptions(threshold=0.01)),
    )


def _run(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    rc = render_main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


VIEWS = {  # file, extra arguments, (width, height), level, leading, region
    "whole": ("image", [], (64, 48), 6, (), (0, 0, 1, 1)),
    "region-level-4": (
        "image",
        ["--region", "0.25,0.5,0.75,1", "--level", "4"],
        (8, 6),
        4,
        (),
        (0.25, 0.5, 0.75, 1),
    ),
    "coarse-level-1": ("image", ["--level", "1"], (2, 2), 1, (), (0, 0, 1, 1)),
    "auto-from-width": ("image", ["--width", "16"], (16, 12), 4, (), (0, 0, 1, 1)),
    "zoom-in-auto": ("image", ["--width", "128", "--height", "96"], (128, 96), 6, (), (0, 0, 1, 1)),
    "volume-slice": (
        "volume",
        ["--leading", "0.3125", "--region", "0,0.5,1,1"],
        (20, 8),
        5,
        (0.3125,),
        (0, 0.5, 1, 1),
    ),
}


@pytest.mark.gl
@pytest.mark.parametrize("filter", ["nearest", "linear"])
@pytest.mark.parametrize("view", VIEWS)
def test_quad_output_equals_reference(
    quad: ModuleType,
    files: SimpleNamespace,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    view: str,
    filter: str,
):
    name, extra, size, level, leading, region = VIEWS[view]
    path = getattr(files, name)
    container = Container.open(path)
    m = container.manifest
    png, npy = tmp_path / "out.png", tmp_path / "out.npy"
    rc, out, err = _run(capsys, path, "-o", png, "--float", npy, "--filter", filter, *extra)
    assert rc == 0, err
    got = np.load(npy)
    width, height = size
    assert got.shape == (height, width, m.channels) and got.dtype == np.float32
    points = quad.pixel_points(m.dims, size, leading, region).reshape(-1, m.dims)
    want = sample(container, points, level, filter).reshape(got.shape)
    span = float(m.stats["peak"])  # u8: 255 (the data spans about that); float: max - min
    assert float(np.abs(got.astype(np.float64) - want).max()) <= TOLERANCE * span
    assert np.array_equal(read_png(png), quad_pixels(got, m)[0])
    uploaded = level_prefix(m, level).nbytes
    assert f"{width}x{height} level {level}/{m.levels} {filter}," in out
    assert f"uploaded {uploaded} of {full_bytes(m)} bytes" in out
    assert re.search(r"[\d.]+ ms/frame, [\d.]+ M samples/s", out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npy", "out.png"]


@pytest.mark.gl
def test_render_json_is_the_summary_as_one_object(
    quad: ModuleType, files: SimpleNamespace, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    import json

    png = tmp_path / "out.png"
    rc, out, err = _run(capsys, files.image, "-o", png, "--width", "16", "--json", "--frames", "1")
    assert rc == 0, err
    record = json.loads(out)
    m = Container.open(files.image).manifest
    assert (record["width"], record["height"], record["scene"]) == (16, 12, "quad")
    assert record["drawn"] == f"level 4/{m.levels} nearest"
    assert record["bytes_uploaded"] == level_prefix(m, 4).nbytes
    assert record["full_bytes"] == full_bytes(m) and record["ms_per_frame"] > 0
    assert record["output"] == str(png) and png.is_file()


def _manifest(kind: str, dtype: str, channels: int, stats: dict, nodata: object = None):
    return SimpleNamespace(kind=kind, source_dtype=dtype, channels=channels, stats=stats,
                           nodata=nodata, transform={"type": "none"})  # fmt: skip


def test_quad_pixels_photo_as_stored():
    image = np.array([[[-1.0, 0.0, 127.4], [127.6, 255.0, 300.0]]], np.float32)
    pixels, display = quad_pixels(image, _manifest("image", "uint8", 3, {"range": [0, 255]}))
    assert pixels.tolist() == [[[0, 0, 127], [128, 255, 255]]]  # RGB: no alpha to keep
    assert display.mapping == "photo"


def test_quad_pixels_data_through_its_window():
    """An int16 DEM is shown through stats["window"], not divided by 32767; without a
    window (a container written before), through the range, then the old peak."""
    image = np.array([[[700.0], [1850.0], [3000.0]]], np.float32)
    stats = {"range": [605, 3175], "window": [700, 3000], "peak": 2570}
    pixels, display = quad_pixels(image, _manifest("image", "int16", 1, stats))
    assert pixels[0, :, 0].tolist() == [0, 128, 255] and pixels.shape == (1, 3, 3)
    assert display.record() == {"mapping": "window", "window": [700, 3000], "exposure": 1.0,
                                "srgb": False}  # fmt: skip
    pixels, _ = quad_pixels(image, _manifest("image", "int16", 1, stats), window=(0, 3000))
    assert pixels[0, :, 0].tolist() == [60, 157, 255]
    older = _manifest("image", "int16", 1, {"range": [0, 3000]})
    assert quad_pixels(image, older)[0][0, :, 0].tolist() == [60, 157, 255]
    oldest = _manifest("image", "int16", 1, {"peak": 3000})
    assert quad_pixels(image, oldest)[0][0, :, 0].tolist() == [5, 14, 23]  # / 32767


def test_quad_pixels_float_rgba_keeps_alpha_and_gets_srgb():
    """An RGBA EXR: alpha as stored (not 1/peak), colour times the exposure through sRGB."""
    image = np.array([[[0.18, 0.18, 0.18, 1.0], [0.0, 1.0, 4.0, 0.5]]], np.float32)
    m = _manifest("image", "float32", 4, {"range": [0, 4], "peak": 4.0})
    pixels, display = quad_pixels(image, m, exposure=1.0)
    assert pixels.tolist() == [[[118, 118, 118, 255], [0, 255, 255, 128]]]
    assert display.srgb and display.mapping == "exposure"
    _, auto = quad_pixels(image, m)  # default: the median luminance at 0.18
    assert 0.18 / auto.exposure == pytest.approx(np.median([0.18, 0.7152 + 4 * 0.0722]))


def test_quad_pixels_nodata_is_transparent():
    """With nodata the readback's last channel is the raw mask (void < 0.5); NaN is void."""
    image = np.array([[[100.0, 1.0], [200.0, 0.2], [np.nan, 1.0]]], np.float32)
    m = _manifest("image", "int16", 2, {"window": [100, 200]}, nodata={"value": -32768.0})
    pixels, _ = quad_pixels(image, m)
    assert pixels.shape == (1, 3, 4) and pixels[0, :, 3].tolist() == [255, 0, 0]
    assert pixels[0, 0, :3].tolist() == [0, 0, 0]


def _corrupt(source: Path, target: Path, offset: int) -> Path:
    data = bytearray(source.read_bytes())
    data[offset] ^= 0xFF
    target.write_bytes(bytes(data))
    return target


ERRORS = {  # extra arguments (after INPUT -o OUT.png), expected message
    "unknown scene": (["--scene", "teapot"], "unknown scene 'teapot'"),
    "region order": (["--region", "0.5,0,0.25,1"], "x0 < x1"),
    "region count": (["--region", "0,0,1"], "4 numbers"),
    "region range": (["--region", "0,0,1,1.5"], "in [0, 1]"),
    "region text": (["--region", "a,b,c,d"], "comma-separated"),
    "level high": (["--level", "7"], "--level 7 outside 0..6"),
    "level negative": (["--level", "-1"], "--level -1 outside 0..6"),
    "level text": (["--level", "fine"], "'auto' or an integer"),
    "leading on 2D": (["--leading", "0.5"], "takes no --leading"),
    "width": (["--width", "0"], "--width 0 outside"),
    "camera on quad": (["--camera", "0,0,1"], "takes --region, not --camera"),
    "slices on quad": (["--slices", "32"], "--slices is for the volume scene only"),
    "no-skip on quad": (["--no-skip"], "--no-skip is for the volume scene only"),
    "dem on quad": (["--dem", "x.npy"], "--dem is for the terrain scene only"),
    "window text": (["--window", "1"], "--window '1': expected LO,HI"),
    "window order": (["--window", "5,1"], "needs finite LO < HI"),
    "exposure": (["--exposure", "0"], "--exposure 0.0: must be a positive number"),
    "frames": (["--frames", "0"], "--frames 0"),
    "float suffix": (["--float", "{tmp}/out.exr"], "must end in one of .npy"),
}


def _assert_error(rc: int, err: str, message: str, folder: Path) -> None:
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("wavetex: error: ") and message in err, err
    assert list(folder.iterdir()) == [], "an error left a file"


@pytest.mark.parametrize("case", ERRORS)
def test_bad_arguments(
    files: SimpleNamespace, tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str
):
    extra, message = ERRORS[case]
    extra = [a.format(tmp=tmp_path) for a in extra]
    rc, _, err = _run(capsys, files.image, "-o", tmp_path / "out.png", *extra)
    _assert_error(rc, err, message, tmp_path)


def test_bad_inputs(files: SimpleNamespace, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    out = tmp_path / "out" / "out.png"
    out.parent.mkdir()
    rc, _, err = _run(capsys, tmp_path / "missing.wct", "-o", out)
    _assert_error(rc, err, "cannot read", out.parent)
    rc, _, err = _run(capsys, _corrupt(files.image, tmp_path / "bad.wct", 100), "-o", out)
    _assert_error(rc, err, "corrupt manifest", out.parent)
    rc, _, err = _run(capsys, files.volume, "-o", out, "--leading", "0.5,0.5")
    _assert_error(rc, err, "--leading '0.5,0.5': expected a number in [0, 1]", out.parent)


@pytest.mark.gl
def test_corrupt_blob(
    gl: HeadlessContext, files: SimpleNamespace, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    """A blob's sha256 is checked on upload, with the context already made."""
    out = tmp_path / "out" / "out.png"
    out.parent.mkdir()
    bad = _corrupt(files.image, tmp_path / "bad.wct", files.image.stat().st_size - 1)
    rc, _, err = _run(capsys, bad, "-o", out)
    _assert_error(rc, err, "sha256 mismatch", out.parent)


def test_scene_without_scenes_module(
    files: SimpleNamespace,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
):
    monkeypatch.setitem(sys.modules, "wavetex.client.scenes", None)  # import fails
    rc, _, err = _run(capsys, files.image, "-o", tmp_path / "out.png", "--scene", "terrain")
    _assert_error(rc, err, "scene 'terrain' is not available", tmp_path)


def _fake_scenes(monkeypatch: pytest.MonkeyPatch, calls: list[argparse.Namespace]) -> None:
    """A ``wavetex.client.scenes`` with the real one's contract: uint8 RGBA, statistics."""

    def render(scene: str, container: Container, args: argparse.Namespace) -> tuple:
        if args.camera == "bad":
            raise ValueError("camera 'bad': give ex,ey,ez or ex,ey,ez,tx,ty,tz")
        calls.append(argparse.Namespace(scene=scene, name=container.manifest.name, **vars(args)))
        stats = {"level": 6, "filter": "linear", "ms_per_frame": 2.0}
        stats |= {"samples_per_second": 3e6, "bytes_uploaded": 1234, "texture_bytes": 1000}
        return np.full((4, 6, 4), 255, np.uint8), stats

    monkeypatch.setitem(sys.modules, "wavetex.client.scenes", SimpleNamespace(render=render))


def test_scene_dispatch(
    files: SimpleNamespace,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
):
    calls: list[argparse.Namespace] = []
    _fake_scenes(monkeypatch, calls)
    png = tmp_path / "out.png"
    argv = ["--scene", "terrain", "--camera", "1,2,3", "--width", "6", "--level", "4"]
    rc, out, err = _run(capsys, files.image, "-o", png, *argv)
    assert rc == 0, err
    (call,) = calls
    assert (call.scene, call.name, call.camera, call.width, call.level) == (
        "terrain",
        Container.open(files.image).manifest.name,
        "1,2,3",
        6,
        4,
    )
    assert call.height is None and call.filter is None and call.frames == 3  # scene defaults
    assert call.window is None and call.exposure is None
    assert (read_png(png) == 255).all() and read_png(png).shape == (4, 6, 4)
    assert "terrain 6x4 level 6/6 linear, 2.00 ms/frame, 3.00 M samples/s, uploaded 1000 of" in out
    assert out.rstrip().endswith(", +234 other bytes (meshes)")
    rc, _, _ = _run(capsys, files.image, "-o", png, "--scene", "volume", "--window=-1,2.5",
                    "--exposure", "2")  # fmt: skip
    assert rc == 0 and calls[-1].level is None  # auto: the scene's finest
    assert calls[-1].window == (-1.0, 2.5) and calls[-1].exposure == 2.0
    assert calls[-1].skip is None  # not given: the scene's default (skipping)
    rc, _, _ = _run(capsys, files.image, "-o", png, "--scene", "volume", "--no-skip")
    assert rc == 0 and calls[-1].skip is False


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--camera", "bad"], "scene 'brdf': camera 'bad'"),
        (["--float", "{tmp}/out.npy"], "--float is for the quad scene only"),
        (["--region", "0,0,1,1"], "--region is for the quad scene only"),
        (["--level", "9"], "--level 9 outside 0..6"),
        (["--dem", "x.npy"], "--dem is for the terrain scene only"),
        (["--slices", "8"], "--slices is for the volume scene only"),
        (["--window", "0,1"], "--window is for the quad, terrain and volume scenes only"),
        (["--scene", "terrain", "--slices", "8"], "--slices is for the volume scene only"),
        (["--scene", "volume", "--dem", "x.npy"], "--dem is for the terrain scene only"),
    ],
)
def test_scene_errors(
    files: SimpleNamespace,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    extra: list[str],
    message: str,
):
    _fake_scenes(monkeypatch, [])
    extra = [a.format(tmp=tmp_path) for a in extra]
    rc, _, err = _run(capsys, files.image, "-o", tmp_path / "out.png", "--scene", "brdf", *extra)
    _assert_error(rc, err, message, tmp_path)


def test_command_is_registered_and_runs(files: SimpleNamespace, tmp_path: Path):
    if "render" not in {ep.name for ep in entry_points(group="wavetex.commands")}:
        pytest.skip("the render entry point is not registered (pyproject.toml)")
    png = tmp_path / "out.png"
    r = subprocess.run(
        [sys.executable, "-m", "wavetex.encoder", "render", str(files.image), "-o", str(png)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    if r.returncode == 2 and "cannot render without OpenGL" in r.stderr:
        pytest.skip(r.stderr.strip())
    assert r.returncode == 0, r.stderr
    assert read_png(png).shape == (48, 64, 3)


@pytest.mark.gl
def test_terrain_scene_takes_a_dem_file(
    files: SimpleNamespace, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    """The real scenes module through the command: --dem drapes the image on that DEM."""
    y, x = np.mgrid[-20:21, -25:26]
    np.save(tmp_path / "hill.npy", 300.0 * np.exp(-(x**2 + y**2) / 200.0))
    out = tmp_path / "t.png"
    rc, stdout, err = _run(capsys, files.image, "--scene", "terrain", "--dem",
                           tmp_path / "hill.npy", "-o", out, "--width", "48", "--height", "36",
                           "--frames", "1")  # fmt: skip
    assert rc == 0, err
    assert "terrain 48x36" in stdout and read_png(out).shape == (36, 48, 4)
    rc, _, err = _run(capsys, files.image, "--scene", "terrain", "--dem", tmp_path / "no.npy",
                      "-o", tmp_path / "u.png")  # fmt: skip
    assert rc == 2 and "no.npy" in err and not (tmp_path / "u.png").exists()


@pytest.mark.gl
def test_rgba_float_keeps_its_alpha_and_gets_srgb(
    quad: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    """An RGBA float image (an EXR with alpha) renders with its alpha as stored (not
    1/peak: the review's 52/255) and its colour through the sRGB transfer."""
    y, x = np.mgrid[0:16, 0:16] / 16.0
    rgb = np.stack([0.18 + 0 * x, 0.05 + 0.4 * x, 0.5 * y], -1)
    data = np.concatenate([rgb, np.full_like(x, 0.5)[..., None]], -1).astype(np.float32)
    path = tmp_path / "rgba.wct"
    encode(data, EncodeOptions(target_ratio=2), kind="image").write(str(path))
    png = tmp_path / "rgba.png"
    rc, out, err = _run(capsys, path, "-o", png, "--exposure", "1", "--json")
    assert rc == 0, err
    pixels = read_png(png)
    assert pixels.shape == (16, 16, 4)
    assert np.abs(pixels[..., 3].astype(int) - 128).max() <= 1
    assert np.abs(pixels[..., 0].astype(int) - 118).max() <= 2  # 0.18 linear: sRGB 118/255
    import json

    assert json.loads(out)["display"] == {"mapping": "exposure", "window": [0.0, 1.0],
                                          "exposure": 1.0, "srgb": True}  # fmt: skip


@pytest.mark.gl
def test_nodata_renders_transparent(
    quad: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    """An int16 DEM with SRTM voids (-32768): the voids get alpha 0, the rest is opaque and
    shown through the window of the valid values (not stretched to -32768)."""
    y, x = np.mgrid[0:32, 0:32]
    dem = (1000 + 40 * x + 20 * y).astype(np.int16)
    dem[4:10, 20:28] = -32768
    path = tmp_path / "dem.wct"
    encode(dem[..., None], EncodeOptions(target_ratio=2, nodata=-32768), kind="image").write(
        str(path)
    )
    png = tmp_path / "dem.png"
    rc, _, err = _run(capsys, path, "-o", png)
    assert rc == 0, err
    pixels = read_png(png)
    void = dem == -32768
    assert pixels.shape == (32, 32, 4)
    assert (pixels[void][:, 3] == 0).all() and (pixels[~void][:, 3] == 255).all()
    grey = pixels[~void][:, 0].astype(float)
    assert np.percentile(grey, 99) - np.percentile(grey, 1) > 200
