"""``wavetex export``: OME-Zarr 0.5 read back by ome-zarr-py and zarr, KTX2 read back by
ktx-parse (Khronos' format, parsed by an implementation that is not ours, under node),
both equal to the reference decoder's levels."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import wavetex
from tests.encoder.strategies import make_data
from wavetex.encoder.export import ktx2_levels

ROOT = Path(__file__).resolve().parents[2]
# .ci/setup installs ktx-parse here (npm); another place by WAVETEX_NODE_MODULES
NODE_MODULES = Path(
    os.environ.get("WAVETEX_NODE_MODULES", ROOT / ".venv" / "node" / "node_modules")
)


def run(*args: object, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    cmd = [sys.executable, "-m", "wavetex.encoder", "export", *map(str, args)]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=120, env=env)


@pytest.fixture
def image(tmp_path: Path) -> Path:
    pixels = make_data((96, 160), 3, "uint8", "smooth", 3)
    out = tmp_path / "photo.wct"
    wavetex.encode(pixels, out, kind="image", target_psnr=40.0)
    return out


@pytest.fixture
def volume(tmp_path: Path) -> Path:
    voxels = make_data((40, 48, 56), 1, "uint16", "smooth", 5)
    out = tmp_path / "vol.wct"
    wavetex.encode(voxels, out, kind="volume", threshold=0.0)
    return out


@pytest.mark.parametrize("which", ["image", "volume"])
def test_ome_zarr_round_trips_through_ome_zarr_py_and_zarr(tmp_path, request, which):
    import zarr
    from ome_zarr.io import parse_url
    from ome_zarr.reader import Multiscales, Reader

    wct = request.getfixturevalue(which)
    out = tmp_path / "x.ome.zarr"
    done = run(wct, "-o", out, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    m = wavetex.open(wct).manifest

    group = zarr.open_group(str(out), mode="r")
    attrs = group.attrs.asdict()["ome"]
    assert attrs["version"] == "0.5"
    datasets = attrs["multiscales"][0]["datasets"]
    assert len(datasets) >= 2
    for i, ds in enumerate(datasets):
        level = m.levels - i
        expect = np.moveaxis(wavetex.decode(wct, level=level), -1, 0)
        got = group[ds["path"]][...]
        assert got.shape == expect.shape
        np.testing.assert_array_equal(got, expect)  # the same float32 values
        scale = ds["coordinateTransformations"][0]["scale"]
        assert scale[1:] == [float(1 << i)] * m.dims

    # ome-zarr-py finds the image and its pyramid, with the same data at every level
    nodes = list(Reader(parse_url(str(out)))())
    image = next(n for n in nodes if any(isinstance(s, Multiscales) for s in n.specs))
    assert len(image.data) == len(datasets)
    assert [a["type"] for a in image.metadata["axes"]] == ["channel"] + ["space"] * m.dims
    np.testing.assert_array_equal(
        np.asarray(image.data[1]), np.moveaxis(wavetex.decode(wct, level=m.levels - 1), -1, 0)
    )


def _ktx_parse(path: Path) -> dict:
    if shutil.which("node") is None or not (NODE_MODULES / "ktx-parse").is_dir():
        pytest.skip(f"node with ktx-parse in {NODE_MODULES} (.ci/setup installs it)")
    script = (
        "import {read} from 'ktx-parse'; import {readFileSync} from 'fs';"
        "const k = read(new Uint8Array(readFileSync(process.argv[1])));"
        "const d = k.dataFormatDescriptor[0];"
        "console.log(JSON.stringify({vkFormat: k.vkFormat, typeSize: k.typeSize,"
        " width: k.pixelWidth, height: k.pixelHeight, depth: k.pixelDepth,"
        " faces: k.faceCount, kv: Object.keys(k.keyValue),"
        " transfer: d.transferFunction, model: d.colorModel, bytesPlane: d.bytesPlane[0],"
        " samples: d.samples.map(s => [s.bitOffset, s.bitLength, s.channelType]),"
        " levels: k.levels.map(l => Buffer.from(l.levelData).toString('base64'))}));"
    )
    env = {**os.environ, "NODE_PATH": str(NODE_MODULES)}
    done = subprocess.run(
        ["node", "--input-type=module", "-e", script, str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=NODE_MODULES.parent,
        env=env,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_ktx2_of_an_image_holds_the_levels_as_mips(tmp_path):
    import base64

    pixels = make_data((64, 128), 3, "uint8", "smooth", 11)  # powers of two: every level
    wct = tmp_path / "p.wct"
    wavetex.encode(pixels, wct, kind="image", target_psnr=40.0)
    out = tmp_path / "p.ktx2"
    done = run(wct, "-o", out, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    k = _ktx_parse(out)
    m = wavetex.open(wct).manifest
    assert (k["vkFormat"], k["typeSize"], k["width"], k["height"]) == (29, 1, 128, 64)  # SRGB
    assert (k["depth"], k["faces"], k["transfer"], k["model"], k["bytesPlane"]) == (0, 1, 2, 1, 3)
    assert k["samples"] == [[0, 7, 0], [8, 7, 1], [16, 7, 2]]
    assert len(k["levels"]) == m.levels + 1
    for i, data in enumerate(k["levels"]):
        decoded = wavetex.decode(wct, level=m.levels - i)
        expect = np.clip(np.rint(decoded), 0, 255).astype(np.uint8)
        got = np.frombuffer(base64.b64decode(data), np.uint8).reshape(expect.shape)
        np.testing.assert_array_equal(got, expect)


def test_ktx2_stops_where_floor_and_ceil_halving_differ(tmp_path, image):
    m = wavetex.open(image).manifest  # 96 x 160: 48x80, 24x40, 12x20, 6x10, 3x5, then 2x3 != 1x2
    assert ktx2_levels(m) == list(range(m.levels, m.levels - 6, -1))
    out = tmp_path / "p.ktx2"
    done = run(image, "-o", out, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "mips stop at level" in done.stdout
    k = _ktx_parse(out)
    assert len(k["levels"]) == 6


@pytest.mark.parametrize(
    ("output", "message"),
    [
        ("x.png", "unknown export format"),
        ("vol.ktx2", "KTX2 export takes 2D images"),
        ("no/such/x.ome.zarr", "no such folder"),
    ],
)
def test_user_errors_are_one_line_and_leave_nothing(tmp_path, volume, output, message):
    before = sorted(p.name for p in tmp_path.iterdir())
    done = run(volume, "-o", output, cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and message in done.stderr, done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_an_existing_output_is_not_overwritten(tmp_path, image):
    out = tmp_path / "x.ome.zarr"
    out.mkdir()
    (out / "keep").write_text("mine")
    done = run(image, "-o", out, cwd=tmp_path)
    assert done.returncode == 2 and "exists" in done.stderr
    assert (out / "keep").read_text() == "mine"


def test_a_brdf_is_refused_for_ome_zarr(tmp_path):
    table = make_data((4, 4, 4, 4), 3, "float32", "smooth", 2)
    wct = tmp_path / "b.wct"
    wavetex.encode(table, wct, threshold=0.0)
    done = run(wct, "-o", tmp_path / "b.ome.zarr", cwd=tmp_path)
    assert done.returncode == 2 and "2 or 3 space axes" in done.stderr, done.stderr
    assert not list(tmp_path.glob("*.ome.zarr*")) and not list(tmp_path.glob(".b.ome*"))


@pytest.mark.parametrize("name", ["x.ome.zarr", "x.ktx2"])
def test_a_failure_mid_write_leaves_nothing(tmp_path, monkeypatch, name):
    from wavetex.encoder import export

    pixels = make_data((64, 64), 3, "uint8", "smooth", 1)
    wct = tmp_path / "p.wct"
    wavetex.encode(pixels, wct, kind="image", target_psnr=40.0)
    real = export.iter_bands
    calls = []

    def failing(container, level):  # noqa: ANN001, ANN202
        calls.append(level)
        if len(calls) == 2:  # the second level
            raise OSError("disk gone")
        yield from real(container, level)

    monkeypatch.setattr(export, "iter_bands", failing)
    write = export.export_ktx2 if name.endswith("ktx2") else export.export_ome_zarr
    with pytest.raises(OSError, match="disk gone"):
        write(wavetex.open(wct), tmp_path / name)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.wct"]
