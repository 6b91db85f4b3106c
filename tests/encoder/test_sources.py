"""Chunked inputs (issue 14, item 2): every source reads a region equal to the same region of
readers.py's whole read of the file, and touches only what the region needs (chunk reads
counted for TIFF and Zarr, tiles opened for .hgt mosaics, traced memory for memory maps).
Files are written into tmp_path; the SRTM and volume tests use ../shared/data (skipped
when it is absent)."""

from __future__ import annotations

import importlib.util
import os
import pickle
import shutil
import tracemalloc
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import nibabel
import numpy as np
import pytest
import tifffile

import wavetex
from wavetex.encoder import readers, sources
from wavetex.encoder.errors import InputError
from wavetex.encoder.sources import ChunkedSource, open_source

zarr = pytest.importorskip("zarr", minversion="3")

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
DEM = DATA / "dem"
VOLUME = DATA / "volume"
needs_dem = pytest.mark.skipif(not DEM.is_dir(), reason=f"no SRTM tiles at {DEM}")
needs_volume = pytest.mark.skipif(not VOLUME.is_dir(), reason=f"no volumes at {VOLUME}")


def _pattern(shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    """Values that differ from sample to sample (a misplaced region shows)."""
    rng = np.random.default_rng(3)
    if np.dtype(dtype).kind == "f":
        return rng.normal(100, 30, shape).astype(dtype)
    info = np.iinfo(dtype)
    return rng.integers(max(info.min, -30000), min(info.max, 60000), shape).astype(dtype)


REGIONS = [
    (slice(None),),
    (slice(3, 70), slice(10, 11)),
    (slice(64, 128), slice(64, 128)),
    (slice(-20, None), slice(5, 200), slice(None)),
    (5,),
    (Ellipsis, 0),
    (slice(7, 7),),  # empty: nothing read
]


def assert_regions(source: ChunkedSource, whole: np.ndarray) -> None:
    assert source.shape == whole.shape
    assert source.dtype == whole.dtype
    assert source.channels == whole.shape[-1]
    for index in REGIONS:
        part = source[index]
        assert part.dtype == whole.dtype
        np.testing.assert_array_equal(part, whole[index], err_msg=str(index))


def test_assert_regions_can_fail(tmp_path: Path) -> None:
    data = _pattern((90, 130), np.uint16)
    np.save(tmp_path / "a.npy", data)
    shifted = np.roll(data, 1, axis=1)[..., None]
    with pytest.raises(AssertionError):
        assert_regions(open_source(tmp_path / "a.npy"), shifted)


# --- TIFF ---------------------------------------------------------------------------------


TIFFS = [
    # (shape as written, dtype, tifffile options)
    ((300, 500, 3), np.uint8, {"tile": (64, 64), "compression": "zlib"}),
    ((300, 500), np.uint16, {"tile": (32, 64)}),
    ((300, 500, 4), np.uint8, {"rowsperstrip": 16, "extrasamples": ["unassalpha"]}),
    ((300, 500), np.float32, {"tile": (64, 64), "compression": "zlib"}),
    (
        (3, 300, 500),
        np.uint8,
        {"planarconfig": "separate", "photometric": "rgb", "rowsperstrip": 8},
    ),
]


@pytest.mark.parametrize(("shape", "dtype", "options"), TIFFS)
def test_tiff_regions_equal_the_whole_read(
    tmp_path: Path, shape: tuple[int, ...], dtype: Any, options: dict[str, Any]
) -> None:
    path = tmp_path / "image.tif"
    tifffile.imwrite(path, _pattern(shape, dtype), **options)
    whole = readers.read_dataset(path)
    source = open_source(path)
    assert isinstance(source, sources.TiffSource)
    assert_regions(source, whole.data)
    assert (source.kind, source.axes, source.name) == (whole.kind, whole.axes, whole.name)
    assert source.channel_names == whole.channel_names
    assert source.extra.get("color") == whole.extra.get("color")


@pytest.fixture
def tiff_chunk_reads(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The keys of the chunks tifffile's zarr store hands out (each a tile or strip read
    from the file and decoded)."""
    from tifffile.zarr import ZarrTiffStore

    keys: list[str] = []
    get = ZarrTiffStore.get

    async def counted(self: Any, key: str, *args: Any, **kwargs: Any) -> Any:
        if "json" not in key and not key.endswith((".zarray", ".zattrs", ".zgroup")):
            keys.append(key)
        return await get(self, key, *args, **kwargs)

    monkeypatch.setattr(ZarrTiffStore, "get", counted)
    return keys


@pytest.mark.parametrize(
    ("options", "region", "expected"),
    [
        ({"tile": (64, 64)}, (slice(64, 128), slice(128, 192)), 1),  # one tile exactly
        ({"tile": (64, 64)}, (slice(60, 70), slice(120, 130)), 4),  # a corner of four
        ({"tile": (64, 64)}, (slice(0, 300), slice(0, 10)), 5),  # a column of tiles
        ({"rowsperstrip": 16}, (slice(20, 40), slice(0, 5)), 2),  # strips 1 and 2
    ],
)
def test_tiff_reads_only_the_chunks_a_region_touches(
    tmp_path: Path,
    tiff_chunk_reads: list[str],
    options: dict[str, Any],
    region: tuple[slice, ...],
    expected: int,
) -> None:
    data = _pattern((300, 500, 3), np.uint8)
    path = tmp_path / "image.tif"
    tifffile.imwrite(path, data, compression="zlib", **options)
    source = open_source(path)
    tiff_chunk_reads.clear()  # opening decodes one chunk (the codec check)
    np.testing.assert_array_equal(source[region], data[region])
    assert len(set(tiff_chunk_reads)) == expected, tiff_chunk_reads


def test_tiff_one_huge_strip_is_refused_with_its_size(tmp_path: Path) -> None:
    path = tmp_path / "one_strip.tif"
    tifffile.imwrite(path, np.zeros((300, 500, 3), np.uint8), rowsperstrip=300)
    with pytest.raises(InputError, match="cannot be read in chunks") as info:
        open_source(path, max_chunk_bytes=100_000)
    assert "450000 bytes" in str(info.value) and "\n" not in str(info.value)
    assert open_source(path).shape == (300, 500, 3)  # within the default bound


def test_tiff_stacks_are_refused(tmp_path: Path) -> None:
    stack = tmp_path / "stack.tif"
    tifffile.imwrite(stack, np.zeros((3, 40, 50), np.uint8), photometric="minisblack")
    with pytest.raises(InputError, match="only 2-D images"):
        open_source(stack)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_tiff_orientation_is_undone_as_readers_undo_it(tmp_path: Path, orientation: int) -> None:
    path = tmp_path / "turned.tif"
    data = _pattern((70, 150, 3), np.uint8)
    tifffile.imwrite(path, data, tile=(16, 32), extratags=[(274, 3, 1, orientation, True)])
    whole = readers.read_dataset(path)
    source = open_source(path)
    assert_regions(source, whole.data)
    assert source.extra.get("orientation") == whole.extra.get("orientation")
    turned = orientation >= 5
    assert source.chunks == ((32, 16, 3) if turned else (16, 32, 3))


# --- Zarr ---------------------------------------------------------------------------------


@pytest.fixture
def zarr_chunk_reads(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    keys: list[str] = []
    get = zarr.storage.LocalStore.get

    async def counted(self: Any, key: str, *args: Any, **kwargs: Any) -> Any:
        if not key.endswith(("zarr.json", ".zarray", ".zattrs", ".zgroup")):
            keys.append(key)
        return await get(self, key, *args, **kwargs)

    monkeypatch.setattr(zarr.storage.LocalStore, "get", counted)
    return keys


@pytest.mark.parametrize("channels_last", [False, True])
def test_zarr_regions_and_chunk_reads(
    tmp_path: Path, zarr_chunk_reads: list[str], channels_last: bool
) -> None:
    data = _pattern((200, 150, 3), np.uint16)
    path = tmp_path / "array.zarr"
    array = zarr.create_array(path, shape=data.shape, chunks=(32, 32, 3), dtype=data.dtype)
    array[...] = data
    source = open_source(path, channels_last=channels_last)
    assert isinstance(source, sources.ZarrSource)
    whole = data if channels_last else data[..., None]
    assert_regions(source, whole)
    assert source.extra["zarr_format"] == 3
    zarr_chunk_reads.clear()
    np.testing.assert_array_equal(source[40:70, 70:100], whole[40:70, 70:100])
    assert sorted(set(zarr_chunk_reads)) == ["c/1/2/0", "c/1/3/0", "c/2/2/0", "c/2/3/0"]


def test_zarr_big_endian_and_bool_become_native(tmp_path: Path) -> None:
    data = _pattern((40, 30), np.int16)
    array = zarr.create_array(tmp_path / "be.zarr", shape=data.shape, dtype=">i2", zarr_format=2)
    array[...] = data
    source = open_source(tmp_path / "be.zarr")
    assert source.dtype == np.dtype("int16") and source.dtype.isnative
    np.testing.assert_array_equal(source[..., 0], data)
    flags = zarr.create_array(tmp_path / "b.zarr", shape=(20, 10), dtype=bool)
    flags[...] = data[:20, :10] > 0
    assert open_source(tmp_path / "b.zarr").dtype == np.uint8


def test_zarr_group_names_its_arrays_and_sharded_arrays_read(tmp_path: Path) -> None:
    group = zarr.create_group(tmp_path / "group.zarr")
    group.create_array("elevation", shape=(4, 4), dtype="u1")
    with pytest.raises(InputError, match=r"a Zarr group, not an array: .* \(elevation\)") as info:
        open_source(tmp_path / "group.zarr")
    assert "\n" not in str(info.value)
    assert open_source(tmp_path / "group.zarr" / "elevation").shape == (4, 4, 1)
    with pytest.raises(InputError, match="cannot open Zarr array"):
        open_source(tmp_path / "missing.zarr")
    data = _pattern((100, 80), np.uint8)
    sharded = zarr.create_array(
        tmp_path / "s.zarr", shape=data.shape, chunks=(10, 10), shards=(50, 40), dtype="u1"
    )
    sharded[...] = data
    source = open_source(tmp_path / "s.zarr")
    assert source.chunks == (50, 40, 1)
    assert_regions(source, data[..., None])


def test_s3_without_s3fs_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "s3fs" else real(name, *a)
    )
    with pytest.raises(InputError, match="needs s3fs: pip install s3fs"):
        open_source("s3://bucket/array.zarr")


@pytest.fixture(scope="module")
def s3_options() -> Iterator[dict[str, Any]]:
    """A real S3-compatible server (moto's, over HTTP on 127.0.0.1) with a bucket; the
    fsspec storage options that reach it."""
    pytest.importorskip("s3fs")
    boto3 = pytest.importorskip("boto3")
    server_module = pytest.importorskip("moto.server")
    server = server_module.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    try:
        host, port = server.get_host_and_port()
        url = f"http://{host}:{port}"
        keys = {"aws_access_key_id": "testing", "aws_secret_access_key": "testing"}
        client = boto3.client("s3", endpoint_url=url, region_name="us-east-1", **keys)
        client.create_bucket(Bucket="wavetex")
        yield {
            "key": "testing",
            "secret": "testing",
            "endpoint_url": url,
            "client_kwargs": {"region_name": "us-east-1"},
        }
    finally:
        server.stop()


def test_zarr_on_s3(s3_options: dict[str, Any]) -> None:
    data = _pattern((50, 40, 2), np.int16)
    url = "s3://wavetex/a.zarr"
    array = zarr.create_array(
        url, shape=data.shape, chunks=(16, 16, 2), dtype=data.dtype, storage_options=s3_options
    )
    array[...] = data
    source = open_source(url, channels_last=True, storage_options=s3_options)
    assert source.chunks == (16, 16, 2)
    assert_regions(source, data)
    copy = pickle.loads(pickle.dumps(source))  # a worker reopens it with the same options
    np.testing.assert_array_equal(copy[20:40, 3], data[20:40, 3])
    with pytest.raises(InputError, match="cannot open Zarr array"):
        open_source("s3://wavetex/missing.zarr", storage_options=s3_options)


# --- .npy and raw ---------------------------------------------------------------------------


@pytest.mark.parametrize("fortran", [False, True])
@pytest.mark.parametrize("channels_last", [False, True])
def test_npy_regions_equal_the_whole_read(
    tmp_path: Path, fortran: bool, channels_last: bool
) -> None:
    data = _pattern((130, 90, 2), np.float32)
    np.save(tmp_path / "a.npy", np.asfortranarray(data) if fortran else data)
    whole = readers.read_dataset(tmp_path / "a.npy", channels_last=channels_last)
    source = open_source(tmp_path / "a.npy", channels_last=channels_last)
    assert_regions(source, whole.data)
    assert (source.kind, source.axes, source.channel_names) == (
        whole.kind,
        whole.axes,
        whole.channel_names,
    )


def test_raw_big_endian_volume_matches_readers(tmp_path: Path) -> None:
    data = _pattern((20, 30, 40), np.int16)
    path = tmp_path / "v.raw"
    data.astype(">i2").tofile(path)
    whole = readers.read_dataset(path, shape=(20, 30, 40), dtype=">i2")
    source = open_source(path, shape=(20, 30, 40), dtype=">i2")
    assert source.kind == whole.kind == "volume" and source.axes == whole.axes
    assert_regions(source, whole.data)
    with pytest.raises(InputError, match="has 48000 bytes .* needs 49200"):
        open_source(path, shape=(20, 30, 41), dtype=">i2")


def test_memmap_region_reads_hold_only_the_region(tmp_path: Path) -> None:
    """A 256 MiB raw file (sparse): a 64 x 64 region read holds ~4 KB, not the file."""
    path = tmp_path / "big.raw"
    with open(path, "wb") as f:
        f.truncate(16384 * 16384)
    source = open_source(path, shape=(16384, 16384), dtype="uint8")
    tracemalloc.start()
    try:
        part = source[8000:8064, 100:164]
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert part.shape == (64, 64, 1) and not part.any()
    assert peak < 1 << 20, peak


# --- NIfTI / MGH ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("dims", "dtype", "slope", "inter"),
    [
        ((30, 20, 10), np.int16, None, None),
        ((30, 20, 10, 1), np.uint8, None, None),  # one frame
        ((30, 20, 10), np.int16, 2.0, -5.0),  # scaled: float32
        ((30, 20, 10), np.float32, 0.5, 0.0),
    ],
)
def test_nifti_regions_equal_the_whole_read(
    tmp_path: Path, dims: tuple[int, ...], dtype: Any, slope: float | None, inter: float | None
) -> None:
    img = nibabel.Nifti1Image(_pattern(dims, dtype), np.diag([0.5, 0.7, 2.0, 1.0]))
    if slope is not None:
        img.header.set_slope_inter(slope, inter)
    for name in ("v.nii", "v.nii.gz"):
        path = tmp_path / name
        nibabel.save(img, path)
        whole = readers.read_dataset(path)
        source = open_source(path)
        assert isinstance(source, sources.NiftiSource)
        assert_regions(source, whole.data)
        assert source.extra == whole.extra and source.axes == whole.axes


@needs_volume
@pytest.mark.parametrize("name", ["MNI152_2009_template.nii.gz", "brainmask.mgz"])
def test_real_volumes_equal_the_whole_read(name: str) -> None:
    path = VOLUME / name
    whole = readers.read_dataset(path)
    source = open_source(path)
    assert source.shape == whole.data.shape and source.dtype == whole.data.dtype
    for index in [(slice(50, 90), slice(20, 120), slice(100, 110)), (slice(None), 30)]:
        np.testing.assert_array_equal(source[index], whole.data[index])


@needs_volume
def test_gzipped_nifti_region_holds_only_the_region() -> None:
    """The CT phantom (512 x 512 x 140 uint16, 70 MiB inflated): its last slab's corner
    is inflated through, not held: the read's traced peak stays under 4 MiB."""
    source = open_source(VOLUME / "philips_ct_head_phantom.nii.gz")
    assert source.shape == (512, 512, 140, 1) and source.nbytes == 512 * 512 * 140 * 2
    tracemalloc.start()
    try:
        part = source[:64, :64, -8:]
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert part.shape == (64, 64, 8, 1)
    assert peak < 4 << 20, peak


def test_nifti_stack_is_refused(tmp_path: Path) -> None:
    nibabel.save(
        nibabel.Nifti1Image(np.zeros((4, 4, 4, 2), np.uint8), np.eye(4)), tmp_path / "t.nii"
    )
    with pytest.raises(InputError, match="4D with one frame") as info:
        open_source(tmp_path / "t.nii")
    assert str(info.value).count("t.nii") == 1  # one line, the path once


# --- SRTM .hgt mosaics ----------------------------------------------------------------------


def _corner(name: str) -> tuple[int, int]:
    lat = int(name[1:3]) * (1 if name[0] == "N" else -1)
    lon = int(name[4:7]) * (1 if name[3] == "E" else -1)
    return lat, lon


def _tiles() -> dict[tuple[int, int], Any]:
    return {_corner(f.stem): readers.read_dataset(f) for f in sorted(DEM.glob("*.hgt"))}


@needs_dem
def test_neighbours_share_their_edges_within_a_metre() -> None:
    """A tile's east column is its east neighbour's west column, its south row its south
    neighbour's north row: in these tiles (Viewfinder Panoramas) to within 1 m, not equal
    (3 to 14 % of an edge's samples differ by 1), so the mosaic must pick one."""
    tiles = {c: d.data[..., 0].astype(np.int32) for c, d in _tiles().items()}
    pairs = 0
    for (lat, lon), data in tiles.items():
        for other, mine, theirs in (
            ((lat, lon + 1), data[:, -1], lambda t: t[:, 0]),
            ((lat - 1, lon), data[-1], lambda t: t[0]),
        ):
            if other in tiles:
                diff = np.abs(mine - theirs(tiles[other]))
                assert diff.max() <= 1 and np.mean(diff == 0) > 0.8
                pairs += 1
    assert pairs == 24


@needs_dem
def test_mosaic_equals_each_tile_read_alone() -> None:
    """Every tile at its offset (row 0 north, 1200 samples a degree): all its samples but
    its south row and east column, which its south and east neighbours give (and it gives
    where it has none: the mosaic's last row and column)."""
    tiles = _tiles()
    mosaic = open_source(DEM)
    assert isinstance(mosaic, sources.HgtMosaic)
    assert mosaic.shape == (4801, 4801, 1) and mosaic.dtype == np.int16
    assert mosaic.nodata == readers.SRTM_VOID and mosaic.extra["missing_tiles"] == 0
    north = max(lat for lat, _ in tiles) + 1
    west = min(lon for _, lon in tiles)
    for (lat, lon), tile in tiles.items():
        row, col = (north - 1 - lat) * 1200, (lon - west) * 1200
        assert mosaic.tile_offset(str(DEM / tile.extra["source"])) == (row, col)
        block = mosaic[row : row + 1201, col : col + 1201]
        np.testing.assert_array_equal(block[:1200, :1200], tile.data[:1200, :1200])
        south, east = (lat - 1, lon) not in tiles, (lat, lon + 1) not in tiles
        if south:
            np.testing.assert_array_equal(block[1200, :1200], tile.data[1200, :1200])
        if east:
            np.testing.assert_array_equal(block[:1200, 1200], tile.data[:1200, 1200])
        if south and east:
            assert block[1200, 1200] == tile.data[1200, 1200]
        assert np.abs(block.astype(np.int32) - tile.data).max() <= 1  # the shared edges
        assert (tile.kind, tile.axes, tile.nodata) == (mosaic.kind, mosaic.axes, mosaic.nodata)


@needs_dem
def test_missing_tiles_read_as_voids(tmp_path: Path) -> None:
    """Three tiles of a 2 x 2 block: the fourth (the north-east) is the SRTM void, the
    others their own values; a glob picks the same tiles out of the folder."""
    for name in ("N36W119", "N36W118", "N37W119"):
        shutil.copy(DEM / f"{name}.hgt", tmp_path / f"{name}.hgt")
    mosaic = open_source(tmp_path)
    assert mosaic.shape == (2401, 2401, 1) and mosaic.extra["missing_tiles"] == 1
    assert (mosaic[:1200, 1201:] == readers.SRTM_VOID).all()
    nw = readers.read_dataset(DEM / "N37W119.hgt").data
    np.testing.assert_array_equal(mosaic[:1200, :1201], nw[:1200])  # its east column too
    sw = readers.read_dataset(DEM / "N36W119.hgt").data
    np.testing.assert_array_equal(mosaic[1200:, :1200], sw[:, :1200])
    picked = open_source(str(DEM / "N3[67]W11[89].hgt"))
    np.testing.assert_array_equal(picked[1200:, :], mosaic[1200:, :])  # the south row


@needs_dem
def test_mosaic_region_opens_only_its_tiles(monkeypatch: pytest.MonkeyPatch) -> None:
    mosaic = open_source(DEM)
    opened: list[str] = []
    memmap = np.memmap

    def counted(filename: Any, *args: Any, **kwargs: Any) -> Any:
        opened.append(os.path.basename(filename))
        return memmap(filename, *args, **kwargs)

    monkeypatch.setattr(sources.np, "memmap", counted)
    mosaic[100:200, 100:200]  # inside N39W119
    assert opened == ["N39W119.hgt"]
    opened.clear()
    mosaic[1199:1202, 1199:1202]  # the corner of four tiles
    assert sorted(opened) == ["N38W118.hgt", "N38W119.hgt", "N39W118.hgt", "N39W119.hgt"]


def _write_hgt(path: Path, n: int, value: int) -> None:
    np.full((n, n), value, ">i2").tofile(path)


def test_mosaic_southern_eastern_names_and_bad_tiles(tmp_path: Path) -> None:
    """S and E corners: S01E009 lies south of S00E009 and west of S01E010; row 0 north."""
    for name, value in (("S00E009", 1), ("S01E009", 2), ("S01E010", 3)):
        _write_hgt(tmp_path / f"{name}.hgt", 1201, value)
    mosaic = open_source(tmp_path)
    assert mosaic.extra["bounds"] == {"south": -1, "north": 1, "west": 9, "east": 11}
    assert mosaic[0, 0, 0] == 1 and mosaic[-1, 0, 0] == 2 and mosaic[-1, -1, 0] == 3
    assert mosaic[0, -1, 0] == readers.SRTM_VOID
    _write_hgt(tmp_path / "S01E011.hgt", 3601, 4)
    with pytest.raises(InputError, match="different resolutions"):
        open_source(tmp_path)
    os.remove(tmp_path / "S01E011.hgt")
    (tmp_path / "tile.hgt").write_bytes(b"\0" * 100)
    with pytest.raises(InputError, match="not an SRTM tile name"):
        open_source(tmp_path)


# --- everything else, indexing, pickling ----------------------------------------------------


def test_unchunked_input_says_so_with_its_memory_need(tmp_path: Path) -> None:
    path = tmp_path / "photo.png"
    wavetex.encoder.readers  # noqa: B018 - the module the need comes from
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(str(path))
    assert out is not None
    out.open(str(path), oiio.ImageSpec(300, 200, 3, "uint8"))
    out.write_image(np.zeros((200, 300, 3), np.uint8))
    out.close()
    with pytest.raises(InputError) as info:
        open_source(path)
    message = str(info.value)
    assert "cannot be read in chunks" in message and "180000 samples" in message
    assert "1.4 MiB" in message or "MiB" in message
    assert "\n" not in message and message.startswith(str(path))
    with pytest.raises(InputError, match="no such file"):
        open_source(tmp_path / "missing.png")


def test_kind_and_nodata_options_as_read_dataset_takes_them(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", _pattern((10, 12, 14), np.uint8))
    for options in ({}, {"kind": "volume", "nodata": 3}):
        whole = readers.read_dataset(tmp_path / "a.npy", **options)
        source = open_source(tmp_path / "a.npy", **options)
        assert (source.kind, source.axes, source.nodata) == (whole.kind, whole.axes, whole.nodata)
    with pytest.raises(InputError, match="not a finite number"):
        open_source(tmp_path / "a.npy", nodata=float("nan"))
    volume = nibabel.Nifti1Image(np.zeros((4, 4, 4), np.uint8), np.eye(4))
    nibabel.save(volume, tmp_path / "v.nii")
    with pytest.raises(InputError, match="holds kind 'volume', not 'image'"):
        open_source(tmp_path / "v.nii", kind="image")


def test_index_forms(tmp_path: Path) -> None:
    data = _pattern((40, 30, 2), np.uint8)
    np.save(tmp_path / "a.npy", data)
    source = open_source(tmp_path / "a.npy", channels_last=True)
    np.testing.assert_array_equal(source[-3], data[-3])
    np.testing.assert_array_equal(source[..., 1], data[..., 1])
    np.testing.assert_array_equal(source[2:5, ..., :1], data[2:5, ..., :1])
    np.testing.assert_array_equal(np.asarray(source), data)
    for bad in [(slice(None, None, 2),), (0, 0, 0, 0), (Ellipsis, Ellipsis), (40,)]:
        with pytest.raises(IndexError):
            source[bad]


@pytest.fixture
def every_kind(tmp_path: Path) -> Iterator[list[Any]]:
    """One small source of each reader (the .hgt mosaic from a synthetic tile)."""
    data = _pattern((70, 45, 3), np.uint8)
    tifffile.imwrite(tmp_path / "i.tif", data, tile=(16, 16))
    array = zarr.create_array(tmp_path / "a.zarr", shape=data.shape, chunks=(16, 16, 3), dtype="u1")
    array[...] = data
    np.save(tmp_path / "a.npy", data)
    nibabel.save(nibabel.Nifti1Image(data[..., 0].reshape(70, 9, 5), np.eye(4)), tmp_path / "v.nii")
    _write_hgt(tmp_path / "N10E010.hgt", 1201, 7)
    opened = [
        open_source(tmp_path / "i.tif"),
        open_source(tmp_path / "a.zarr", channels_last=True),
        open_source(tmp_path / "a.npy", channels_last=True),
        open_source(tmp_path / "v.nii"),
        open_source(tmp_path / "N10E010.hgt"),
    ]
    yield opened
    for s in opened:
        s.close()


def test_concurrent_reads_from_threads(every_kind: list[Any]) -> None:
    """A Dask worker's threads share a source: each thread reads through its own handle."""
    from concurrent.futures import ThreadPoolExecutor

    for source in every_kind:
        whole = np.asarray(source)
        rows = [slice(i, i + 7) for i in range(0, source.shape[0] - 7, 3)]
        with ThreadPoolExecutor(4) as pool:
            parts = list(pool.map(source.read, rows))
        for index, part in zip(rows, parts, strict=True):
            np.testing.assert_array_equal(part, whole[index])


def test_sources_pickle_as_their_parameters(every_kind: list[Any]) -> None:
    """A Dask worker process gets the path and reopens the file: the pickle is small."""
    for source in every_kind:
        source[0:4]  # opened handles are not pickled
        copy = pickle.loads(pickle.dumps(source))
        assert len(pickle.dumps(source)) < 4096
        np.testing.assert_array_equal(copy[3:9], source[3:9])
        assert isinstance(copy, ChunkedSource) and copy.shape == source.shape


def test_tiled_encode_of_a_source_equals_the_whole_encode(every_kind: list[Any]) -> None:
    distributed = pytest.importorskip("distributed")
    from tests.encoder.test_tiled import assert_same
    from wavetex.encoder.encoding import EncodeOptions
    from wavetex.encoder.tiled import encode_tiled

    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0"
    ) as cluster:
        for source in every_kind[:4]:  # the .hgt mosaic has nodata: not tiled yet
            whole = wavetex.encode(np.asarray(source), threshold=2.0)
            tiled = encode_tiled(
                source, EncodeOptions(threshold=2.0), tile=16, scheduler=cluster.scheduler_address
            )
            assert_same(whole, tiled)
