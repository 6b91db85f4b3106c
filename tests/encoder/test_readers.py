"""Tests of wavetex.encoder.readers and wavetex.encoder.brdf on real files written here."""

from __future__ import annotations

import io
import json
import math
import re
import zipfile
from pathlib import Path

import h5py
import nibabel
import numpy as np
import OpenImageIO as oiio
import pytest
from numpy.typing import NDArray

from wavetex.encoder import brdf
from wavetex.encoder.errors import InputError
from wavetex.encoder.readers import MERL_SCALE, read_dataset

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
NBRDF_ZIP = SHARED_DATA / "brdf" / "merl_nbrdf.zip"
needs_nbrdf = pytest.mark.skipif(not NBRDF_ZIP.is_file(), reason=f"{NBRDF_ZIP} is absent")
RNG = np.random.default_rng(1234)


def write_image(path: Path, pixels: NDArray, fmt: str) -> Path:
    """Write (H, W, C) ``pixels`` with OpenImageIO in pixel format ``fmt``."""
    height, width, channels = pixels.shape
    out = oiio.ImageOutput.create(str(path))
    assert out is not None, oiio.geterror()
    spec = oiio.ImageSpec(width, height, channels, fmt)
    spec.attribute("oiio:UnassociatedAlpha", 1)  # store the values as given
    assert out.open(str(path), spec), out.geterror()
    assert out.write_image(pixels), out.geterror()
    out.close()
    return path


def assert_input_error(fragment: str, path: str | Path, **options: object) -> None:
    with pytest.raises(InputError, match=re.escape(fragment)) as info:
        read_dataset(path, **options)
    assert "\n" not in str(info.value)


def random_hemisphere(n: int) -> NDArray:
    v = RNG.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2]) + 1e-3
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# --- images -----------------------------------------------------------------------------------

CHANNEL_NAMES = {1: ("Y",), 2: ("Y", "A"), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
@pytest.mark.parametrize(("fmt", "dtype"), [("uint8", np.uint8), ("uint16", np.uint16)])
def test_png_keeps_depth_channels_and_values(tmp_path, channels, fmt, dtype):
    pixels = RNG.integers(0, np.iinfo(dtype).max, size=(5, 7, channels), dtype=dtype)
    ds = read_dataset(write_image(tmp_path / "img.png", pixels, fmt))
    assert ds.data.dtype == dtype
    np.testing.assert_array_equal(ds.data, pixels)
    assert (ds.kind, ds.name, ds.axes) == ("image", "img", ("y", "x"))
    assert ds.channel_names == CHANNEL_NAMES[channels]
    assert json.loads(json.dumps(ds.extra))["source"] == "img.png"


def test_jpeg_is_approximately_preserved(tmp_path):
    y, x = np.mgrid[0:32, 0:48]
    pixels = np.stack([x * 5, y * 7, 255 - x * 5], axis=-1).astype(np.uint8)
    ds = read_dataset(write_image(tmp_path / "photo.jpg", pixels, "uint8"))
    assert ds.data.dtype == np.uint8 and ds.data.shape == (32, 48, 3)
    assert np.abs(ds.data.astype(int) - pixels).mean() < 3


@pytest.mark.parametrize(
    ("suffix", "fmt", "dtype"),
    [(".tif", "uint16", np.uint16), (".tif", "float", np.float32), (".exr", "float", np.float32)],
)
def test_tiff_and_exr_keep_values_exactly(tmp_path, suffix, fmt, dtype):
    pixels = (RNG.random((6, 4, 3)) * 60000).astype(dtype)
    ds = read_dataset(write_image(tmp_path / f"img{suffix}", pixels, fmt))
    assert ds.data.dtype == dtype
    np.testing.assert_array_equal(ds.data, pixels)


def test_half_exr_becomes_float32(tmp_path):
    pixels = (RNG.random((4, 5, 4)) * 1000).astype(np.float16)
    ds = read_dataset(write_image(tmp_path / "hdr.exr", pixels, "half"))
    assert ds.data.dtype == np.float32
    np.testing.assert_array_equal(ds.data, pixels.astype(np.float32))
    assert ds.channel_names == ("R", "G", "B", "A") and ds.extra["pixel_format"] == "half"


def test_exr_with_mixed_channel_formats_reads_as_float32(tmp_path):
    path = str(tmp_path / "mixed.exr")
    spec = oiio.ImageSpec(4, 3, 2, "half")
    spec.channelformats = (oiio.TypeDesc("half"), oiio.TypeDesc("float"))
    pixels = np.arange(24, dtype=np.float32).reshape(3, 4, 2) + 0.25
    out = oiio.ImageOutput.create(path)
    assert out.open(path, spec) and out.write_image(pixels)
    out.close()
    ds = read_dataset(path)
    assert ds.data.dtype == np.float32
    np.testing.assert_array_equal(ds.data, pixels)


def test_radiance_hdr(tmp_path):
    pixels = (RNG.random((8, 6, 3)) * 0.5 + 0.5) * 100
    ds = read_dataset(write_image(tmp_path / "sky.hdr", pixels.astype(np.float32), "float"))
    assert ds.data.dtype == np.float32 and ds.data.shape == (8, 6, 3)
    np.testing.assert_allclose(ds.data, pixels, rtol=0.02)


def test_multi_subimage_tiff_reads_subimage_zero(tmp_path):
    path = str(tmp_path / "pages.tif")
    first, second = oiio.ImageSpec(4, 3, 1, "uint8"), oiio.ImageSpec(2, 2, 3, "uint16")
    out = oiio.ImageOutput.create(path)
    assert out.open(path, [first, second])
    assert out.write_image(np.full((3, 4, 1), 7, np.uint8))
    assert out.open(path, second, "AppendSubimage")
    assert out.write_image(np.full((2, 2, 3), 9, np.uint16))
    out.close()
    ds = read_dataset(path)
    assert ds.data.dtype == np.uint8
    np.testing.assert_array_equal(ds.data, np.full((3, 4, 1), 7))


def test_image_errors(tmp_path):
    write_image(tmp_path / "five.tif", np.zeros((4, 4, 5), np.uint8), "uint8")
    assert_input_error("5 channels", tmp_path / "five.tif")
    (tmp_path / "junk.png").write_bytes(b"not a png at all")
    assert_input_error("cannot open image", tmp_path / "junk.png")
    good = write_image(tmp_path / "good.png", np.zeros((64, 64, 3), np.uint8) + 9, "uint8")
    (tmp_path / "cut.png").write_bytes(good.read_bytes()[:200])
    assert_input_error("cut.png: truncated or damaged image file", tmp_path / "cut.png")
    assert_input_error("cannot open image", tmp_path / "missing.png")
    (tmp_path / "data.xyz").write_bytes(b"1234")
    assert_input_error("unsupported file extension '.xyz'", tmp_path / "data.xyz")


# --- volumes ----------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.uint8, np.int16])
@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_nifti_keeps_dtype_and_records_spacing(tmp_path, dtype, suffix):
    voxels = RNG.integers(-100 if dtype == np.int16 else 0, 200, size=(5, 6, 7)).astype(dtype)
    path = tmp_path / f"head{suffix}"
    nibabel.save(nibabel.Nifti1Image(voxels, np.diag([0.5, 1.0, 2.5, 1.0])), path)
    ds = read_dataset(path)
    assert ds.data.dtype == dtype and ds.data.shape == (5, 6, 7, 1)
    np.testing.assert_array_equal(ds.data[..., 0], voxels)
    assert (ds.kind, ds.name, ds.axes, ds.channel_names) == (
        "volume",
        "head",
        ("x", "y", "z"),
        ("value",),
    )
    assert ds.extra["spacing"] == [0.5, 1.0, 2.5]
    json.dumps(ds.extra)


def test_nifti_scaling_is_applied_as_float32(tmp_path):
    voxels = np.arange(24, dtype=np.int16).reshape(2, 3, 4)
    path = tmp_path / "scaled.nii"
    nibabel.save(nibabel.Nifti1Image(voxels, np.eye(4)), path)
    raw = bytearray(path.read_bytes())
    raw[112:120] = np.array([2.0, -1.0], "<f4").tobytes()  # scl_slope, scl_inter
    path.write_bytes(bytes(raw))
    ds = read_dataset(path)
    assert ds.data.dtype == np.float32
    np.testing.assert_array_equal(ds.data[..., 0], voxels * 2.0 - 1.0)


def test_nifti_4d(tmp_path):
    one_frame = np.ones((3, 4, 5, 1), np.uint8)
    nibabel.save(nibabel.Nifti1Image(one_frame, np.eye(4)), tmp_path / "one.nii")
    assert read_dataset(tmp_path / "one.nii").data.shape == (3, 4, 5, 1)
    frames = np.ones((3, 4, 5, 2), np.uint8)
    nibabel.save(nibabel.Nifti1Image(frames, np.eye(4)), tmp_path / "two.nii")
    assert_input_error("expected a 3D volume", tmp_path / "two.nii")


def test_mgz_volume(tmp_path):
    voxels = RNG.integers(0, 255, size=(4, 4, 3), dtype=np.uint8)
    nibabel.save(nibabel.MGHImage(voxels, np.diag([1.0, 1.0, 1.5, 1.0])), tmp_path / "brain.mgz")
    ds = read_dataset(tmp_path / "brain.mgz")
    assert ds.data.dtype == np.uint8 and ds.name == "brain"
    np.testing.assert_array_equal(ds.data[..., 0], voxels)
    assert ds.extra["spacing"] == [1.0, 1.0, 1.5]


def test_volume_errors(tmp_path):
    (tmp_path / "junk.nii").write_bytes(b"hello")
    assert_input_error("junk.nii: cannot read volume", tmp_path / "junk.nii")
    (tmp_path / "junk.mgz").write_bytes(b"hello")
    assert_input_error("junk.mgz: cannot read volume", tmp_path / "junk.mgz")


# --- arrays and raw ---------------------------------------------------------------------------


def test_npy_all_axes_spatial_by_default(tmp_path):
    array = RNG.random((3, 4, 5)).astype(">f4")
    np.save(tmp_path / "field.npy", array)
    ds = read_dataset(tmp_path / "field.npy")
    assert ds.data.shape == (3, 4, 5, 1) and ds.data.dtype == np.dtype("float32")
    assert ds.data.dtype.isnative
    np.testing.assert_array_equal(ds.data[..., 0], array)
    assert (ds.kind, ds.axes, ds.channel_names) == ("array", ("a0", "a1", "a2"), ("value",))


def test_npy_channels_last_and_kinds(tmp_path):
    np.save(tmp_path / "rgb.npy", RNG.integers(0, 9, size=(4, 5, 3), dtype=np.uint16))
    ds = read_dataset(tmp_path / "rgb.npy", channels_last=True)
    assert ds.data.shape == (4, 5, 3) and ds.channel_names == ("c0", "c1", "c2")
    assert ds.axes == ("a0", "a1")
    assert read_dataset(tmp_path / "rgb.npy", channels_last=True, kind="image").axes == ("y", "x")
    vol = read_dataset(tmp_path / "rgb.npy", kind="volume")
    assert vol.data.shape == (4, 5, 3, 1) and vol.axes == ("x", "y", "z")
    np.save(tmp_path / "vec.npy", np.zeros((2, 3, 4, 2), np.int8))
    vec = read_dataset(tmp_path / "vec.npy", kind="volume", channels_last=True)
    assert vec.data.shape == (2, 3, 4, 2) and vec.data.dtype == np.int8


@pytest.mark.parametrize(("stored", "read"), [(np.float16, np.float32), (np.bool_, np.uint8)])
def test_npy_dtype_conversions(tmp_path, stored, read):
    np.save(tmp_path / "a.npy", np.ones((2, 3), stored))
    ds = read_dataset(tmp_path / "a.npy")
    assert ds.data.dtype == read
    np.testing.assert_array_equal(ds.data, 1)


def test_npy_errors(tmp_path):
    cases = {
        "scalar": (np.float32(1), "0-d"),
        "empty": (np.zeros((3, 0)), "empty"),
        "five_d": (np.zeros((1, 2, 1, 2, 2)), "5 spatial axes"),
        "int64": (np.zeros((2, 2), np.int64), "unsupported data type int64"),
        "objects": (np.array([{}, 1], dtype=object), "cannot read .npy"),
    }
    for name, (array, fragment) in cases.items():
        np.save(tmp_path / f"{name}.npy", array, allow_pickle=True)
        assert_input_error(fragment, tmp_path / f"{name}.npy")
    np.save(tmp_path / "wide.npy", np.zeros((2, 2, 5)))
    assert_input_error("5 channels", tmp_path / "wide.npy", channels_last=True)
    np.save(tmp_path / "rgb.npy", np.zeros((2, 2, 3)))
    assert_input_error(
        "needs 3 spatial axes", tmp_path / "rgb.npy", kind="volume", channels_last=True
    )
    assert_input_error("cannot be read as kind 'brdf'", tmp_path / "rgb.npy", kind="brdf")
    (tmp_path / "junk.npy").write_bytes(b"\x93NUMPY garbage")
    assert_input_error("junk.npy: cannot read .npy", tmp_path / "junk.npy")


def test_raw_volume_big_endian(tmp_path):
    values = RNG.integers(-3000, 3000, size=(4, 5, 6)).astype(">i2")
    values.tofile(tmp_path / "ct.raw")
    ds = read_dataset(tmp_path / "ct.raw", shape=(4, 5, 6), dtype=">i2")
    assert ds.kind == "volume" and ds.data.shape == (4, 5, 6, 1)
    assert ds.data.dtype == np.int16 and ds.data.dtype.isnative
    np.testing.assert_array_equal(ds.data[..., 0], values)


def test_raw_any_extension_and_channels(tmp_path):
    values = RNG.random((3, 4, 2)).astype("<f8")
    values.tofile(tmp_path / "flow.dat")
    ds = read_dataset(tmp_path / "flow.dat", shape=[3, 4, 2], dtype="float64", channels_last=True)
    assert ds.kind == "array" and ds.data.shape == (3, 4, 2)
    np.testing.assert_array_equal(ds.data, values)


def test_raw_errors(tmp_path):
    np.zeros(10, np.uint16).tofile(tmp_path / "v.raw")
    message = "file has 20 bytes but shape (2, 3, 4) of uint16 needs 48"
    assert_input_error(message, tmp_path / "v.raw", shape=(2, 3, 4), dtype="uint16")
    assert_input_error("raw files need shape and dtype", tmp_path / "v.raw")
    assert_input_error("needs both shape and dtype", tmp_path / "v.raw", shape=(10,))
    assert_input_error("bad raw shape", tmp_path / "v.raw", shape=(10,), dtype="nonsense")
    assert_input_error("bad raw shape", tmp_path / "v.raw", shape=(2.5, 4), dtype="u2")
    assert_input_error("non-positive", tmp_path / "v.raw", shape=(0, 10), dtype="u2")
    assert_input_error("unsupported data type", tmp_path / "v.raw", shape=(5,), dtype="<u2,<u2")
    assert_input_error("cannot read file", tmp_path / "gone.bin", shape=(5,), dtype="u2")


def test_srtm_tile(tmp_path):
    heights = RNG.integers(-50, 4000, size=(1201, 1201)).astype(">i2")
    heights[10, 20:25] = -32768
    heights.tofile(tmp_path / "N37W118.hgt")
    ds = read_dataset(tmp_path / "N37W118.hgt")
    assert (ds.kind, ds.name, ds.axes, ds.channel_names) == (
        "image",
        "N37W118",
        ("y", "x"),
        ("elevation",),
    )
    assert ds.data.shape == (1201, 1201, 1) and ds.data.dtype == np.int16 and ds.data.dtype.isnative
    np.testing.assert_array_equal(ds.data[..., 0], heights)
    assert ds.extra["void_value"] == -32768 and ds.extra["void_count"] == 5
    assert ds.nodata == -32768  # the voids carry no value (issue 12)
    (tmp_path / "bad.hgt").write_bytes(b"\0" * 1000)
    assert_input_error("1000 bytes is not an SRTM tile", tmp_path / "bad.hgt")


def test_option_errors(tmp_path):
    png = write_image(tmp_path / "a.png", np.zeros((2, 2, 1), np.uint8), "uint8")
    assert_input_error("unknown kind 'picture'", png, kind="picture")
    assert_input_error("holds kind 'image', not 'volume'", png, kind="volume")
    assert_input_error("material only applies", png, material="gold")
    assert_input_error("channels_last only applies", png, channels_last=True)


# --- MERL ---------------------------------------------------------------------------------------


def write_merl(path: Path, planes: NDArray, dims=(90, 90, 180)) -> Path:
    path.write_bytes(np.array(dims, "<i4").tobytes() + planes.astype("<f8").tobytes())
    return path


def test_merl_binary(tmp_path):
    planes = RNG.random((3, 90, 90, 180)) * 3000
    planes[:, 0, 0, :5] = -1.0
    planes[1, 3, 4, 7] = -0.5
    ds = read_dataset(write_merl(tmp_path / "alum.binary", planes))
    assert ds.data.shape == (90, 90, 180, 3) and ds.data.dtype == np.float32
    assert (ds.kind, ds.name, ds.axes) == ("brdf", "merl:alum", ("theta_h", "theta_d", "phi_d"))
    assert ds.extra["missing_count"] == 6
    expected = np.moveaxis(np.maximum(planes, 0), 0, -1) * MERL_SCALE
    np.testing.assert_allclose(ds.data, expected, rtol=1e-6)
    np.testing.assert_array_equal(ds.data[0, 0, :5], 0)
    assert ds.data[12, 34, 56, 2] == np.float32(planes[2, 12, 34, 56] * 1.66 / 1500)
    axes = json.loads(json.dumps(ds.extra))["brdf"]["axes"]
    assert [a["index_to_angle"] for a in axes] == [
        "(i/90)^2 * 0.5*pi",
        "i/90 * 0.5*pi",
        "i/180 * 1*pi",
    ]


def test_merl_errors(tmp_path):
    path = write_merl(tmp_path / "small.binary", np.zeros(3 * 64), (4, 4, 4))
    assert_input_error("dims (4, 4, 4) are not (90, 90, 180)", path)
    path = write_merl(tmp_path / "cut.binary", np.zeros(100))
    assert_input_error("file has 812 bytes, a MERL table has 34992012", path)
    (tmp_path / "tiny.binary").write_bytes(b"\1\2")
    assert_input_error("MERL header dims ()", tmp_path / "tiny.binary")


# --- Rusinkiewicz coordinates and analytic BRDFs ------------------------------------------------


def test_half_diff_round_trip():
    wi, wo = random_hemisphere(2000), random_hemisphere(2000)
    angles = brdf.dirs_to_half_diff(wi, wo)
    wi2, wo2 = brdf.half_diff_to_dirs(*angles)
    np.testing.assert_allclose(wi2, wi, atol=1e-12)
    np.testing.assert_allclose(wo2, wo, atol=1e-12)
    h = (wi + wo) / np.linalg.norm(wi + wo, axis=-1, keepdims=True)
    np.testing.assert_allclose(
        brdf.half_diff_to_dirs(angles[0], angles[1], 0.0, 0.0)[0], h, atol=1e-12
    )


def test_half_diff_known_directions():
    deg30 = math.radians(30)
    wi, wo = brdf.half_diff_to_dirs(deg30, 0.0, deg30, 0.0)  # d tilts towards +x, like h
    np.testing.assert_allclose(wi, [math.sin(2 * deg30), 0, math.cos(2 * deg30)], atol=1e-12)
    np.testing.assert_allclose(wo, [0, 0, 1], atol=1e-12)
    wi, wo = brdf.half_diff_to_dirs(0.0, 1.0, 0.7, 2.0)  # h = normal: wo mirrors wi
    np.testing.assert_allclose(wo, wi * [-1, -1, 1], atol=1e-12)
    wi, wo = brdf.half_diff_to_dirs(deg30, math.pi / 2, 0.0, 0.0)  # phi_h turns about z
    np.testing.assert_allclose(wi, [0, math.sin(deg30), math.cos(deg30)], atol=1e-12)


def test_ward_is_reciprocal_and_anisotropic():
    wi, wo = random_hemisphere(500), random_hemisphere(500)
    np.testing.assert_allclose(brdf.ward_brdf(wi, wo), brdf.ward_brdf(wo, wi), rtol=1e-12)
    ds = read_dataset("analytic:ward:16")
    table = ds.data
    assert table.shape == (16, 16, 16, 16, 3) and table.dtype == np.float32
    assert ds.axes == ("theta_h", "phi_h", "theta_d", "phi_d") and ds.name == "analytic:ward"
    # swapping wi and wo maps phi_d to phi_d + pi
    np.testing.assert_allclose(np.roll(table, 8, axis=3), table, rtol=1e-5)
    # the lobe is narrower along x (alpha_x < alpha_y): phi_h = 0 falls off faster than pi/2
    assert table[8, 0, 2, 0, 0] < table[8, 4, 2, 0, 0]
    assert np.isfinite(table).all() and (table >= 0).all() and (table == 0).any()


def test_analytic_tables_match_the_functions():
    ds = read_dataset("analytic:blinn:12")
    assert ds.data.shape == (12, 12, 24, 3) and ds.axes == ("theta_h", "theta_d", "phi_d")
    _, wi, wo, above = brdf.grid_directions(ds.extra["brdf"])
    np.testing.assert_allclose(ds.data[above], brdf.blinn_brdf(wi, wo)[above], rtol=1e-6)
    np.testing.assert_array_equal(ds.data[~above], 0)
    assert ds.data[0, 1, 0, 0] > 20 * ds.data[6, 1, 0, 0]
    assert read_dataset("analytic:blinn").data.shape == (90, 90, 180, 3)
    assert read_dataset("analytic:ward").data.shape == (32,) * 4 + (3,)
    json.dumps(ds.extra)


def test_analytic_errors():
    assert_input_error("unknown analytic BRDF 'cook' (available: ward, blinn)", "analytic:cook")
    assert_input_error("resolution 'x' is not an integer", "analytic:ward:x")
    assert_input_error("resolution 65 is outside 2..64", "analytic:ward:65")
    assert_input_error("resolution 1 is outside", "analytic:blinn:1")


@pytest.mark.parametrize(
    "info", [brdf.isotropic_info(), brdf.isotropic_info(7, 5, 12), brdf.anisotropic_info(10)]
)
def test_brdf_coords_map_grid_samples_to_their_texels(info):
    _, wi, wo, _ = brdf.grid_directions(info)
    coords = brdf.brdf_coords(info, wi, wo)
    sizes = np.array([a["size"] for a in info["axes"]])
    index = np.stack(np.meshgrid(*map(np.arange, sizes), indexing="ij"), axis=-1)
    theta_d_axis = [a["name"] for a in info["axes"]].index("theta_d")
    defined = (index[..., 0] > 0) & (index[..., theta_d_axis] > 0)  # phi_h, phi_d need both
    np.testing.assert_allclose(coords[defined], ((index + 0.5) / sizes)[defined], atol=1e-9)
    np.testing.assert_array_equal(np.floor(coords[defined] * sizes), index[defined])


def test_brdf_coords_stay_in_unit_range():
    info = brdf.anisotropic_info(8)
    coords = brdf.brdf_coords(info, random_hemisphere(1000), random_hemisphere(1000))
    assert coords.shape == (1000, 4)
    assert (coords >= 0).all() and (coords < 1).all()
    grazing = brdf.brdf_coords(brdf.isotropic_info(), [[1, 0, 0.01]], [[-1, 0, 0.01]])
    assert grazing[0, 1] == pytest.approx(1 - 0.5 / 90)  # theta_d beyond the last sample clamps


# --- neural BRDFs -----------------------------------------------------------------------------


def dense_weights(seed: int) -> list[tuple[NDArray, NDArray]]:
    rng = np.random.default_rng(seed)
    sizes = [6, 21, 21, 3]
    return [
        (rng.normal(0, 0.5, (m, n)).astype(np.float32), rng.normal(0, 0.1, n).astype(np.float32))
        for m, n in zip(sizes[:-1], sizes[1:], strict=True)
    ]


def write_nbrdf_zip(path: Path, materials: dict, activations=("relu", "relu", "linear")) -> Path:
    """A zip in the Neural-BRDF layout: fits/NAME.h5 (Keras 2 save_weights) + fits/NAME.json."""
    with zipfile.ZipFile(path, "w") as archive:
        for name, weights in materials.items():
            buffer = io.BytesIO()
            with h5py.File(buffer, "w") as f:
                layers = [f"dense_{i + 1}" for i in range(len(weights))]
                f.attrs["layer_names"] = np.array([n.encode() for n in [*layers, "lambda_1"]])
                for layer, (kernel, bias) in zip(layers, weights, strict=True):
                    group = f.create_group(layer)
                    names = [f"{layer}/kernel:0", f"{layer}/bias:0"]
                    group.attrs["weight_names"] = np.array([n.encode() for n in names])
                    group[names[0]], group[names[1]] = kernel, bias
                f.create_group("lambda_1").attrs["weight_names"] = np.array([], dtype=float)
            archive.writestr(f"fits/{name}.h5", buffer.getvalue())
            dense = [{"class_name": "Dense", "config": {"activation": a}} for a in activations]
            model = {"config": {"layers": [*dense, {"class_name": "Lambda", "config": {}}]}}
            archive.writestr(f"fits/{name}.json", json.dumps(model))
    return path


def forward_scalar(weights, theta_h: float, theta_d: float, phi_d: float) -> list[float]:
    """The upstream Mitsuba plugin's Net::forward, one sample at a time."""
    d = [math.sin(theta_d) * math.cos(phi_d), math.sin(theta_d) * math.sin(phi_d)]
    x = [math.sin(theta_h), 0.0, math.cos(theta_h), *d, math.cos(theta_d)]
    for layer, (kernel, bias) in enumerate(weights):
        a = [sum(x[i] * float(kernel[i, j]) for i in range(len(x))) + float(bias[j])
             for j in range(kernel.shape[1])]  # fmt: skip
        x = [max(v, 0.0) for v in a] if layer < 2 else [max(math.exp(v) - 1, 0.0) for v in a]
    return x


def test_neural_brdf_zip_layout_and_evaluation(tmp_path):
    weights = {"b-mat": dense_weights(1), "a-mat": dense_weights(2)}
    path = write_nbrdf_zip(tmp_path / "toy_nbrdf.zip", weights)
    ds = read_dataset(path)
    assert (ds.name, ds.extra["material"]) == ("toy:a-mat", "a-mat")
    assert ds.data.shape == (90, 90, 180, 3) and ds.data.dtype == np.float32
    other = read_dataset(f"{path}#b-mat")
    np.testing.assert_array_equal(other.data, read_dataset(path, material="b-mat").data)
    theta_h, theta_d, phi_d = brdf.merl_grid_angles()
    for i, j, k in [(0, 0, 0), (10, 20, 30), (45, 60, 179), (89, 1, 90)]:
        expected = forward_scalar(weights["b-mat"], theta_h[i], theta_d[j], phi_d[k])
        np.testing.assert_allclose(other.data[i, j, k], expected, rtol=1e-4, atol=1e-6)
    _, _, _, above = brdf.grid_directions(ds.extra["brdf"])
    assert not above.all() and (ds.data[~above] == 0).all()


def test_neural_brdf_errors(tmp_path):
    path = write_nbrdf_zip(
        tmp_path / "toy.zip", {"felt": dense_weights(3), "gold": dense_weights(4)}
    )
    assert_input_error(
        "unknown material 'chrome' (2 available: felt, gold)", path, material="chrome"
    )
    assert_input_error("contradicts the '#gold' suffix", f"{path}#gold", material="felt")
    assert_input_error("holds kind 'brdf', not 'image'", path, kind="image")
    odd = write_nbrdf_zip(tmp_path / "odd.zip", {"m": dense_weights(5)[:2]})
    assert_input_error("odd.zip#m: not a 6-21-21-3", odd)
    sigmoid = write_nbrdf_zip(tmp_path / "sig.zip", {"m": dense_weights(5)}, ("relu",) * 3)
    assert_input_error("not a 6-21-21-3", sigmoid)
    with zipfile.ZipFile(tmp_path / "empty.zip", "w") as archive:
        archive.writestr("readme.txt", "nothing")
    assert_input_error("no NAME.h5 neural BRDF models", tmp_path / "empty.zip")
    (tmp_path / "junk.zip").write_bytes(b"PK not really")
    assert_input_error("junk.zip: cannot read neural BRDF zip", tmp_path / "junk.zip")
    with zipfile.ZipFile(tmp_path / "bad_h5.zip", "w") as archive:
        archive.writestr("m.h5", b"not hdf5")
        archive.writestr("m.json", "{}")
    assert_input_error("bad_h5.zip#m: cannot read the network", tmp_path / "bad_h5.zip")


@pytest.mark.data
@needs_nbrdf
def test_real_neural_merl_fits():
    ds = read_dataset(NBRDF_ZIP)
    assert ds.name == "merl:alum-bronze" and ds.data.shape == (90, 90, 180, 3)
    table = ds.data
    assert table.dtype == np.float32 and np.isfinite(table).all() and (table >= 0).all()
    for material in ("alum-bronze", "chrome", "gold-metallic-paint"):
        shiny = read_dataset(f"{NBRDF_ZIP}#{material}").data
        assert (shiny[0, 10] > 10 * shiny[80, 10]).all(), material  # specular peak at theta_h = 0
    felt = read_dataset(NBRDF_ZIP, material="pink-felt").data
    peak = felt[0, 10].mean() / felt[40, 10].mean()
    assert 0.5 < peak < 5  # a rough material has no sharp peak
    assert_input_error("unknown material 'unobtainium'", NBRDF_ZIP, material="unobtainium")


# --- what the file says about its values (issue 12) ------------------------------------------


def test_a_user_nodata_replaces_the_files_own(tmp_path):
    heights = np.full((1201, 1201), 1500, ">i2")
    heights[3, 4] = -32768
    heights[5, 6] = -1
    heights.tofile(tmp_path / "N01E001.hgt")
    assert read_dataset(tmp_path / "N01E001.hgt", nodata=-1).nodata == -1
    np.save(tmp_path / "a.npy", np.arange(12.0).reshape(3, 4))
    assert read_dataset(tmp_path / "a.npy").nodata is None  # arrays declare none
    assert read_dataset(tmp_path / "a.npy", nodata=0).nodata == 0
    (tmp_path / "v.raw").write_bytes(np.zeros(8, "<u2").tobytes())
    assert read_dataset(tmp_path / "v.raw", shape=(2, 2, 2), dtype="<u2", nodata=7).nodata == 7
    for bad in (math.nan, math.inf):
        assert_input_error("is not a finite number", tmp_path / "a.npy", nodata=bad)


def test_encode_dataset_applies_the_datasets_nodata_unless_the_options_give_one(tmp_path):
    from wavetex.encoder.encoding import EncodeOptions, encode_dataset

    heights = (1000 + np.arange(1201 * 1201) % 700).reshape(1201, 1201).astype(">i2")
    heights[:40, :40] = -32768
    heights[600, 600] = 5
    heights.tofile(tmp_path / "N02E002.hgt")
    ds = read_dataset(tmp_path / "N02E002.hgt")
    m = encode_dataset(ds, EncodeOptions(target_psnr=30)).manifest
    assert m.nodata == {"value": -32768.0} and m.stats["void_samples"] == 1600
    assert m.stats["range"] == [5.0, 1699.0]
    own = encode_dataset(ds, EncodeOptions(target_psnr=30, nodata=5)).manifest
    assert own.nodata == {"value": 5.0} and own.stats["void_samples"] == 1
    assert own.stats["range"][0] == -32768  # the SRTM voids count when the user says so


def test_float_images_are_linear_radiance(tmp_path):
    exr = read_dataset(
        write_image(tmp_path / "a.exr", RNG.random((4, 5, 3)).astype(np.float32), "float")
    )
    hdr = read_dataset(
        write_image(tmp_path / "b.hdr", RNG.random((4, 5, 3)).astype(np.float32), "float")
    )
    png = read_dataset(
        write_image(tmp_path / "c.png", RNG.integers(0, 255, (4, 5, 3)).astype(np.uint8), "uint8")
    )
    assert exr.extra["color"] == hdr.extra["color"] == "linear"
    assert "color" not in png.extra
