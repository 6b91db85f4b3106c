"""The tiled encoder (issue 14, item 1): tiles encoded apart on Dask, then merged, give the
container of the whole-array encode (``wavetex.encode``).

Equal means: every blob byte for byte, the manifest field for field but ``stats``, and the
stats to float64 rounding (``encode_seconds`` aside). Shapes are odd on purpose (edge
replication at every level), tiles small so that there are many of them, and the base
level is put above, at and below the tiles' root level (where the base's row-major roots
interleave the tiles).
"""

from __future__ import annotations

import math
import os
import signal
from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np
import pytest

import wavetex
from wavetex.encoder.encoding import Encoded, EncodeOptions, encode
from wavetex.encoder.errors import InputError, WavetexError

distributed = pytest.importorskip("distributed")

from wavetex.encoder import tiled  # noqa: E402
from wavetex.encoder.tiled import encode_tiled  # noqa: E402


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    """One in-process Dask cluster for the module, passed by address (the existing
    scheduler path of ``encode_tiled``)."""
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0"
    ) as cluster:
        yield cluster.scheduler_address


def _photo(shape: tuple[int, ...], channels: int, dtype: Any = np.uint8) -> np.ndarray:
    """Smooth data with texture, so that thresholds cut somewhere in the middle."""
    rng = np.random.default_rng(7)
    grids = np.meshgrid(*(np.linspace(0, 3, s) for s in shape), indexing="ij")
    base = sum(np.sin((i + 1) * g) for i, g in enumerate(grids))
    out = np.stack([base * (c + 1) for c in range(channels)], axis=-1)
    out = 100 + 40 * out + rng.normal(0, 6, out.shape)
    if np.dtype(dtype).kind == "f":
        return out.astype(dtype)
    info = np.iinfo(dtype)
    return np.clip(out, info.min, info.max).astype(dtype)


def _stats(e: Encoded) -> dict[str, Any]:
    stats = dict(e.manifest.stats)
    stats.pop("encode_seconds")
    return stats


def assert_same(whole: Encoded, tiled: Encoded) -> None:
    assert list(whole.blobs) == list(tiled.blobs)
    for name, blob in whole.blobs.items():
        a = np.ascontiguousarray(blob).view(np.uint8).reshape(-1)
        b = np.ascontiguousarray(tiled.blobs[name]).view(np.uint8).reshape(-1)
        assert a.size == b.size and np.array_equal(a, b), f"blob {name} differs"
    mw, mt = whole.manifest.to_json(), tiled.manifest.to_json()
    mw.pop("stats"), mt.pop("stats")
    for m in (mw, mt):  # a blob's file offset follows the manifest's length, stats included
        for spec in m["blobs"].values():
            spec.pop("offset")
    assert mw == mt
    sw, st = _stats(whole), _stats(tiled)
    assert sw.keys() == st.keys()
    for key, value in sw.items():
        if isinstance(value, float):
            assert math.isclose(value, st[key], rel_tol=1e-12, abs_tol=1e-300), key
        else:
            assert value == st[key], key


def test_assert_same_can_fail(scheduler: str) -> None:
    data = _photo((21, 18), 3)
    whole = wavetex.encode(data, threshold=2.0)
    other = encode_tiled(data, EncodeOptions(threshold=4.0), tile=8, scheduler=scheduler)
    with pytest.raises(AssertionError):
        assert_same(whole, other)


CASES = [
    # (shape, channels, dtype, options, tile)
    ((70, 45), 3, np.uint8, {"threshold": 3.0}, 16),  # RGB, odd, opponent colour
    ((37, 50), 1, np.uint8, {"threshold": 1.5}, 8),  # grey
    ((33, 64), 1, np.uint16, {"threshold": 40.0, "quant": "f16"}, 4),
    ((40, 29), 4, np.uint8, {"threshold": 2.0}, 8),  # RGBA: alpha a channel class
    ((20, 33, 17), 1, np.uint16, {"threshold": 30.0}, 8),  # a volume
    ((64, 64), 3, np.float32, {"threshold": 0.5, "quant": "f32"}, 16),  # power of two
    ((70, 45), 3, np.uint8, {"lossless": True}, 16),
    ((300,), 2, np.int16, {"threshold": 3.0}, 32),  # 1-D
    ((6, 9, 5, 7), 1, np.uint8, {"threshold": 2.0}, 4),  # 4-D
]


@pytest.mark.parametrize(("shape", "channels", "dtype", "options", "tile"), CASES)
def test_threshold_equal(
    scheduler: str,
    shape: tuple[int, ...],
    channels: int,
    dtype: Any,
    options: dict[str, Any],
    tile: int,
) -> None:
    data = _photo(shape, channels, dtype)
    whole = wavetex.encode(data, **options)
    tiled = encode_tiled(data, EncodeOptions(**options), tile=tile, scheduler=scheduler)
    assert_same(whole, tiled)


@pytest.mark.parametrize("base_levels", [0, 2, 3, 5, 7])
def test_base_above_at_and_below_the_tiles(scheduler: str, base_levels: int) -> None:
    """h = 7, tiles of 16 (roots at level 3): base 0, 2 (the top's cut orders the tiles),
    3, 5 (row-major base roots interleave the tiles) and 7 (all in the base)."""
    data = _photo((70, 45), 3)
    opts: dict[str, Any] = {"threshold": 2.0, "base_levels": base_levels}
    whole = wavetex.encode(data, **opts)
    tiled = encode_tiled(data, EncodeOptions(**opts), tile=16, scheduler=scheduler)
    assert tiled.manifest.base_levels == base_levels
    assert_same(whole, tiled)


@pytest.mark.parametrize("tile", [2, 4, 32, 128, 1024])
def test_tile_sizes(scheduler: str, tile: int) -> None:
    """From 2-texel tiles (a root per 4 texels) to one tile larger than the data."""
    data = _photo((45, 38), 3)
    whole = wavetex.encode(data, threshold=2.5)
    tiled = encode_tiled(data, EncodeOptions(threshold=2.5), tile=tile, scheduler=scheduler)
    assert_same(whole, tiled)


@pytest.mark.parametrize(
    ("options", "tile"),
    [({"target_ratio": 6.0}, 16), ({"target_psnr": 40.0}, 8), ({}, 8)],
)
def test_targets(scheduler: str, options: dict[str, Any], tile: int) -> None:
    """One threshold over all tiles from the reduced histograms: the target is met, and on
    this data the plan (and so the container) is the whole-array encode's."""
    data = _photo((90, 77), 3)
    whole = wavetex.encode(data, **options)
    tiled = encode_tiled(data, EncodeOptions(**options), tile=tile, scheduler=scheduler)
    stats = tiled.manifest.stats
    if "target_ratio" in options:
        assert stats["ratio"] >= options["target_ratio"]
    else:
        target = options.get("target_psnr") or stats["default_target"]["psnr"]
        assert stats["psnr"] >= target
    assert tiled.manifest.selection == whole.manifest.selection
    assert_same(whole, tiled)


def test_volume_target(scheduler: str) -> None:
    data = _photo((24, 19, 31), 1, np.uint16)
    whole = wavetex.encode(data, target_psnr=48.0)
    tiled = encode_tiled(data, EncodeOptions(target_psnr=48.0), tile=4, scheduler=scheduler)
    assert tiled.manifest.stats["psnr"] >= 48.0
    assert_same(whole, tiled)


class SlicedOnly:
    """An array-like that serves sliced reads only and records them (a stand-in for zarr):
    ``tiles`` the sizes of the reads by a tuple of slices (the tiles'), ``bands`` those by
    one slice of rows (there should be none). The records are the class's: Dask pickles a
    task's arguments even on in-process workers."""

    tiles: ClassVar[list[int]] = []
    bands: ClassVar[list[int]] = []

    def __init__(self, data: np.ndarray) -> None:
        self.data, self.shape, self.dtype = data, data.shape, data.dtype

    def __getitem__(self, index: Any) -> np.ndarray:
        part = self.data[index]
        (self.tiles if isinstance(index, tuple) else self.bands).append(part.size)
        return part

    def __array__(self, *args: Any, **kwargs: Any) -> np.ndarray:
        raise AssertionError("read whole")


def test_bool_and_one_texel(scheduler: str) -> None:
    rng = np.random.default_rng(3)
    mask = rng.random((29, 35, 1)) < 0.3
    whole = wavetex.encode(mask, threshold=0.05)
    assert_same(
        whole, encode_tiled(mask, EncodeOptions(threshold=0.05), tile=8, scheduler=scheduler)
    )
    one = np.array([[[7.0]]], np.float32)
    assert_same(wavetex.encode(one, threshold=0.0), encode_tiled(one, EncodeOptions(threshold=0.0)))


def test_no_scheduler_there(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tiled, "CONNECT_TIMEOUT", "1s")
    with pytest.raises(InputError, match="no Dask scheduler at tcp://127.0.0.1:9") as err:
        encode_tiled(np.ones((8, 8, 1), np.uint8), scheduler="tcp://127.0.0.1:9")
    assert "\n" not in str(err.value)


def test_tiles_read_their_slice(scheduler: str) -> None:
    data = _photo((70, 45), 3)
    SlicedOnly.tiles.clear()
    SlicedOnly.bands.clear()
    source = SlicedOnly(data)
    tiled = encode_tiled(source, EncodeOptions(threshold=3.0), tile=16, scheduler=scheduler)
    assert_same(wavetex.encode(data, threshold=3.0), tiled)
    assert max(source.tiles) <= 16 * 16 * 3
    assert len(source.tiles) == 2 * 15  # 5 x 3 tiles: transformed once, measured once
    assert not source.bands


@pytest.mark.parametrize("keep_bytes", [None, 0, 3 * 16 * 16 * 4 * 4])
def test_transform_once(
    scheduler: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Any, keep_bytes: int | None
) -> None:
    """Each tile is transformed once, whatever the attempts of a PSNR search (the pack
    cuts the kept transform): one pyramid per tile and one of the top. Kept in memory,
    all spilled to .npy files (0), or some of each; the spill folder is gone after."""
    monkeypatch.setattr(tiled.tempfile, "tempdir", str(tmp_path))
    built: list[tuple[int, ...]] = []
    real = tiled.build_pyramid

    def counting(data: Any, *args: Any, **kwargs: Any) -> Any:
        built.append(tuple(data.shape))
        return real(data, *args, **kwargs)

    monkeypatch.setattr(tiled, "build_pyramid", counting)
    spilled: list[str] = []
    real_spill = tiled._spill

    def spill(*args: Any) -> list[str]:
        spilled.extend(real_spill(*args))
        return spilled[-len(args[0]) :]

    monkeypatch.setattr(tiled, "_spill", spill)
    data = _photo((90, 77), 3)
    options: dict[str, Any] = {"target_psnr": 46.0}
    whole = wavetex.encode(data, **options)
    # the local cluster's in-process path: spilling is for local clusters only
    result = encode_tiled(data, EncodeOptions(**options), tile=16, workers=2, keep_bytes=keep_bytes)
    assert_same(whole, result)
    assert len(built) == 6 * 5 + 1
    tiles_spilled = len({os.path.basename(p).split("-")[0] for p in spilled})
    if keep_bytes is None:
        assert tiles_spilled == 0
    else:  # all of them, or all but the first few
        assert (tiles_spilled == 30) if keep_bytes == 0 else (20 < tiles_spilled < 30)
    assert not any(os.path.exists(p) for p in spilled)
    assert not list(tmp_path.glob("wavetex-tiles-*"))
    assert not list(tmp_path.glob(".wavetex.*"))  # nor the blob files of the attempts


def test_memmap_on_processes(tmp_path: Any) -> None:
    """A memory-mapped .npy on a local cluster of two worker processes (the default client
    path): tiles reopen the file by name, and the result is the same."""
    data = _photo((50, 61), 3)
    np.save(tmp_path / "a.npy", data)
    mm = np.load(tmp_path / "a.npy", mmap_mode="r")
    assert isinstance(tiled._reader(mm), tiled._MemmapReader)  # by name, never pickled
    result = encode_tiled(mm, EncodeOptions(target_ratio=5.0), tile=16, processes=True, workers=2)
    assert_same(wavetex.encode(data, target_ratio=5.0), result)


def _dem(shape: tuple[int, int], seed: int = 5) -> np.ndarray:
    """An int16 terrain ``(*shape, 1)`` with SRTM voids (-32768): blobs of several sizes,
    one straddling tiles, one filling a whole tile, single samples, and the last row."""
    rng = np.random.default_rng(seed)
    y, x = np.meshgrid(*(np.linspace(0, 4, s) for s in shape), indexing="ij")
    dem = 1500 + 600 * np.sin(y) * np.cos(1.3 * x) + rng.normal(0, 8, shape)
    out = dem.astype(np.int16)
    out[5:19, 9:30] = -32768  # across tiles
    out[32:48, 16:32] = -32768  # one whole 16-tile
    out[rng.random(shape) < 0.02] = -32768
    out[-1, :] = -32768
    return out[..., None]


VOIDS = [
    # (data, options, kind, tile)
    (_dem((70, 45)), {"nodata": -32768, "threshold": 4.0}, "image", 16),
    (_dem((70, 45)), {"nodata": -32768, "threshold": 4.0, "base_levels": 5}, "image", 16),
    # all in the base: the tiles' finest averages, transformed again from the kept fill
    (_dem((70, 45)), {"nodata": -32768, "threshold": 4.0, "base_levels": 7}, "image", 16),
    (_dem((61, 77), 2), {"nodata": -32768, "target_psnr": 48.0}, "image", 8),
    (_dem((70, 45)), {"nodata": -32768}, "image", 4),  # the default target
    (_dem((70, 45)), {"nodata": -32768, "lossless": True}, "array", 16),
]


@pytest.mark.parametrize(("data", "options", "kind", "tile"), VOIDS)
def test_voids_equal(
    scheduler: str, data: np.ndarray, options: dict[str, Any], kind: Any, tile: int
) -> None:
    """A DEM with voids: the tiles' pull-push gives the whole array's fill (the pull's
    partial sums of the tiles, then of their roots; pushed down from there), so the
    containers are the same, mask channel and all."""
    whole = encode(data, EncodeOptions(**options), kind=kind)
    assert whole.manifest.nodata is not None
    tiled = encode_tiled(data, EncodeOptions(**options), tile=tile, kind=kind, scheduler=scheduler)
    assert_same(whole, tiled)


def test_voids_can_differ(scheduler: str) -> None:
    """The fill is what makes the bytes equal: a tiled encode whose tiles fill their voids
    from their own pull only (no value from the top) gives other blobs."""
    data = _dem((70, 45))
    opts: dict[str, Any] = {"nodata": -32768, "threshold": 4.0}
    whole = encode(data, EncodeOptions(**opts), kind="image")
    real = tiled.push

    def local(sums: Any, counts: Any, top: Any = None) -> Any:
        return real(sums, counts)  # each tile its own root mean

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tiled, "push", local)
        other = encode_tiled(
            data, EncodeOptions(**opts), tile=16, kind="image", scheduler=scheduler
        )
    with pytest.raises(AssertionError, match="differs"):
        assert_same(whole, other)


def _hdr(shape: tuple[int, int]) -> np.ndarray:
    """Float RGB radiance over five orders of magnitude."""
    rng = np.random.default_rng(11)
    y, x = np.meshgrid(*(np.linspace(0, 1, s) for s in shape), indexing="ij")
    lum = np.exp(8 * (x * y) - 4) * (1 + 0.2 * rng.random(shape))
    return np.stack([lum, 0.8 * lum, 0.5 * lum + 0.01], axis=-1).astype(np.float32)


@pytest.mark.parametrize(
    ("options", "tile"),
    [
        ({"threshold": 0.02}, 16),
        ({}, 8),
        ({"target_ratio": 5.0}, 16),
        ({"nonfinite": 0.5, "threshold": 0.02}, 16),
    ],
)
def test_hdr_asinh_equal(scheduler: str, options: dict[str, Any], tile: int) -> None:
    """A float image codes in asinh (the auto transform): its scale, the median of the
    magnitudes, reduced over the tiles' bins, is the whole array's, and so is the rest."""
    data = _hdr((70, 45))
    if "nonfinite" in options:
        data[3, 4] = np.nan
        data[50, 40, 1] = np.inf
    whole = encode(data, EncodeOptions(**options), kind="image")
    assert whole.manifest.transform["type"] == "asinh"
    tiled = encode_tiled(
        data, EncodeOptions(**options), tile=tile, kind="image", scheduler=scheduler
    )
    assert_same(whole, tiled)


def test_hdr_with_voids(scheduler: str) -> None:
    """NaN as voids in a float image: the mask, the fill and the asinh scale together."""
    data = _hdr((45, 70))
    data[10:30, 5:20] = np.nan
    data[40, 66] = np.inf
    whole = encode(data, EncodeOptions(threshold=0.03), kind="image")
    assert whole.manifest.nodata is not None and whole.manifest.transform["type"] == "asinh"
    tiled = encode_tiled(
        data, EncodeOptions(threshold=0.03), tile=8, kind="image", scheduler=scheduler
    )
    assert_same(whole, tiled)


@pytest.mark.parametrize("seed", range(6))
def test_scale_from_bins(seed: int) -> None:
    """The asinh scale from parts' magnitude bins is default_scale's, also where the two
    middle magnitudes fall in two bins (even counts) and with voids and zeros."""
    from wavetex.encoder.transform import default_scale, magnitude_bins, scale_from_bins

    rng = np.random.default_rng(seed)
    values = (rng.lognormal(0, 3, (40, 30, 2)) * rng.choice([-1, 0, 1], (40, 30, 2))).astype(
        np.float32
    )
    step = 7
    if seed % 2:  # the two middle magnitudes in two bins (round(log2): 0 and 1), their
        # mean in bin 1
        values = np.array([0.7, 1.0, -1.3, 1.6, 2.0, 2.2, 0.0], np.float32).reshape(7, 1, 1)
        step = 2
    valid = rng.random(values.shape[:-1]) < 0.9 if seed > 3 else None
    if seed == 5:
        assert valid is not None
        valid[:] = True
        valid[6] = False
    expected = default_scale(values, valid)
    parts = [
        magnitude_bins(values[i : i + step], None if valid is None else valid[i : i + step])
        for i in range(0, values.shape[0], step)
    ]
    assert scale_from_bins(parts) == expected
    if seed == 1:
        assert expected == 2.0**-6  # the mean's power of two, not the lower middle's


@pytest.mark.parametrize(
    ("data", "options", "kind", "tile", "message"),
    [
        (np.ones((8, 8, 1), np.float32), {"nodata": math.inf}, "array", 4, "not finite"),
        (np.ones((8, 8, 3), np.float32), {"transform": "log"}, "image", 4, "unknown transform"),
        (_dem((8, 8)).repeat(4, axis=-1), {"nodata": -32768}, "array", 4, "validity mask"),
        (np.ones((8, 8, 1), np.uint8), {"threshold": 1.0}, "array", 6, "power of two"),
    ],
)
def test_refused_in_one_line(
    scheduler: str, data: np.ndarray, options: dict[str, Any], kind: Any, tile: int, message: str
) -> None:
    with pytest.raises(InputError, match=message) as err:
        encode_tiled(data, EncodeOptions(**options), tile=tile, kind=kind, scheduler=scheduler)
    assert "\n" not in str(err.value)


@pytest.mark.data
@pytest.mark.slow
def test_srtm_mosaic_with_voids(shared_data: Any) -> None:
    """The 16 SRTM tiles of ../shared/data as one 4801² DEM (sources.open_source on the
    folder): tiled equals whole. These tiles have no -32768 voids, so the samples at 1609 m
    (21606 of them, scattered) are made the nodata value."""
    from wavetex.encoder.sources import open_source

    src = open_source(shared_data / "dem")
    assert src.shape == (4801, 4801, 1)
    opts = EncodeOptions(nodata=1609.0)
    meta: dict[str, Any] = {
        "kind": src.kind,
        "name": src.name,
        "axes": src.axes,
        "channel_names": src.channel_names,
        "extra": src.extra,
    }
    whole = encode(np.asarray(src[...]), opts, **meta)
    assert whole.manifest.stats["void_samples"] == 21606
    assert_same(whole, encode_tiled(src, opts, workers=2, **meta))


class KillsItsWorker:
    """An array-like whose reads of rows from ``row`` on SIGKILL the process reading them,
    unless it is the test's own: a worker dies mid-encode, every time it retries."""

    def __init__(self, data: np.ndarray, row: int) -> None:
        self.data, self.shape, self.dtype = data, data.shape, data.dtype
        self.pid, self.row = os.getpid(), row

    def __getitem__(self, index: Any) -> np.ndarray:
        first = index[0].start if isinstance(index, tuple) else 0
        if os.getpid() != self.pid and (first or 0) >= self.row:
            os.kill(os.getpid(), signal.SIGKILL)
        return self.data[index]


@pytest.mark.slow
def test_killed_worker_fails_in_one_line(monkeypatch: pytest.MonkeyPatch, tmp_path: Any) -> None:
    """A worker process killed mid-encode (after other tiles were transformed and spilled):
    one line naming the cause, a WavetexError, and the spill folder gone."""
    import dask

    monkeypatch.setattr(tiled.tempfile, "tempdir", str(tmp_path))
    source = KillsItsWorker(_photo((64, 48), 3), row=32)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with pytest.raises(tiled.WorkerLost, match="worker died") as err:
            encode_tiled(
                source,
                EncodeOptions(threshold=3.0),
                tile=16,
                processes=True,
                workers=1,
                keep_bytes=0,
            )
    assert isinstance(err.value, WavetexError)
    assert "\n" not in str(err.value) and "_survey_tile" in str(err.value)
    assert not list(tmp_path.glob("wavetex-tiles-*"))
    assert not list(tmp_path.glob(".wavetex.*"))


# The container written as it is produced (issue 14, item 3): the client holds neither the
# merged tree nor the container; the blobs are files beside the output, the final file is
# written atomically from them.


def _same_file(whole: Encoded, path: Any, result: Encoded) -> None:
    """The written file is a valid container whose blobs and manifest (but its stats) are
    the whole encode's, and it is what ``encode_tiled`` returned (its blobs maps of it)."""
    from wavetex.encoder.container import Container

    c = Container.open(path)
    assert c.manifest == result.manifest
    read = Encoded(c.manifest, {name: c.blob(name) for name in c.manifest.blobs})
    assert_same(whole, read)
    assert_same(whole, result)
    assert all(isinstance(b, np.memmap) for b in result.blobs.values())


@pytest.mark.parametrize(
    "options",
    [
        {"threshold": 3.0},
        {"lossless": True},
        {"target_psnr": 44.0},
        {"threshold": 2.0, "quant": "f16"},
    ],
)
def test_output_written_as_produced(scheduler: str, tmp_path: Any, options: dict[str, Any]) -> None:
    data = _photo((70, 45), 3)
    whole = wavetex.encode(data, **options)
    out = tmp_path / "a.wct"
    result = encode_tiled(data, EncodeOptions(**options), tile=16, scheduler=scheduler, output=out)
    _same_file(whole, out, result)
    assert sorted(os.listdir(tmp_path)) == ["a.wct"]  # no temporary file left


def test_output_base_below_the_tiles(scheduler: str, tmp_path: Any) -> None:
    """Base levels below the tiles' roots: each tile writes several runs per level."""
    data = _photo((70, 45), 3)
    whole = wavetex.encode(data, threshold=2.0, base_levels=5)
    out = tmp_path / "b.wct"
    opts = EncodeOptions(threshold=2.0, base_levels=5)
    _same_file(whole, out, encode_tiled(data, opts, tile=8, scheduler=scheduler, output=out))


def test_output_through_the_client(
    scheduler: str, tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Workers that do not see the output's folder (another machine): the cuts come to the
    client a tile at a time and it writes them; the measurement runs in its threads."""
    seen: list[bool] = []
    real = tiled._shared_folder

    def not_shared(client: Any, folder: str) -> bool:
        seen.append(real(client, folder))
        return False

    monkeypatch.setattr(tiled, "_shared_folder", not_shared)
    data = _photo((70, 45), 3)
    whole = wavetex.encode(data, target_psnr=44.0)
    out = tmp_path / "c.wct"
    result = encode_tiled(
        data, EncodeOptions(target_psnr=44.0), tile=16, scheduler=scheduler, output=out
    )
    assert seen == [True]  # the probe itself sees the in-process workers share the folder
    _same_file(whole, out, result)


class Fails(Exception):
    pass


@pytest.mark.parametrize("where", ["pack", "measure", "final"])
def test_failure_leaves_nothing(
    scheduler: str, tmp_path: Any, monkeypatch: pytest.MonkeyPatch, where: str
) -> None:
    """A failure while the blobs are written, while they are measured, or while the final
    file is copied together: no output, no temporary file; an older file there stays."""
    from wavetex.encoder import container

    def fail(*args: Any, **kwargs: Any) -> Any:
        raise Fails(where)

    if where == "pack":
        monkeypatch.setattr(tiled, "_write_children", fail)
    elif where == "measure":
        monkeypatch.setattr(tiled, "_shared_folder", lambda client, folder: False)
        monkeypatch.setattr(tiled, "_measure_tile", fail)
    else:
        real = container._copy_file
        calls: list[int] = []

        def copy_then_fail(src: int, dst: int, nbytes: int) -> None:
            calls.append(nbytes)
            real(src, dst, nbytes)
            if len(calls) == 2:  # base and children copied, the coefficients not
                raise Fails(where)

        monkeypatch.setattr(container, "_copy_file", copy_then_fail)
    out = tmp_path / "d.wct"
    out.write_bytes(b"older")
    with pytest.raises(Fails):
        encode_tiled(
            _photo((40, 37), 3), EncodeOptions(threshold=3.0), tile=8, scheduler=scheduler,
            output=out,
        )  # fmt: skip
    assert sorted(os.listdir(tmp_path)) == ["d.wct"] and out.read_bytes() == b"older"


def test_disk_budget_transforms_again(monkeypatch: pytest.MonkeyPatch, tmp_path: Any) -> None:
    """Kept transforms over the memory budget that the disk cannot take either are not kept:
    the tiles are transformed again by each cut (twice per attempt: the survey and the
    write), never spilled; the same container."""
    monkeypatch.setattr(tiled.tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr(tiled, "DISK_RESERVE", 1 << 62)  # no disk to spare
    built: list[tuple[int, ...]] = []
    real = tiled.build_pyramid

    def counting(data: Any, *args: Any, **kwargs: Any) -> Any:
        built.append(tuple(data.shape))
        return real(data, *args, **kwargs)

    monkeypatch.setattr(tiled, "build_pyramid", counting)
    monkeypatch.setattr(tiled, "_spill", lambda *a: pytest.fail("spilled"))
    data = _photo((64, 48), 3)
    whole = wavetex.encode(data, threshold=3.0)
    result = encode_tiled(data, EncodeOptions(threshold=3.0), tile=16, workers=2, keep_bytes=0)
    assert_same(whole, result)
    assert len(built) == 12 * 3 + 1  # 12 tiles: survey, then the cut's two halves; the top
    assert not [p for p in tmp_path.iterdir() if "wavetex" in p.name]  # no spill, no blobs


def test_memory_need_refused_up_front(scheduler: str) -> None:
    """A memory limit below :func:`tiled.tiled_memory_need`: one line naming the need,
    before any tile is read; at the need itself the encode runs."""
    from wavetex.encoder.errors import MemoryLimitError

    data = _photo((70, 45), 3)
    need = tiled.tiled_memory_need((70, 45), 3, np.uint8, tile=16, scheduler=scheduler)
    SlicedOnly.tiles.clear()
    with pytest.raises(MemoryLimitError, match=r"needs about [\d.]+ MiB, over the memory") as err:
        encode_tiled(
            SlicedOnly(data), EncodeOptions(threshold=3.0), tile=16, scheduler=scheduler,
            memory_limit=need - 1,
        )  # fmt: skip
    assert "\n" not in str(err.value) and not SlicedOnly.tiles
    result = encode_tiled(
        data, EncodeOptions(threshold=3.0), tile=16, scheduler=scheduler, memory_limit=need
    )
    assert_same(wavetex.encode(data, threshold=3.0), result)


def test_memory_need_grows_with_the_tile_not_the_input() -> None:
    """The need of 65536² RGB is that of 16384² but for the surveys (16 times the tiles),
    within issue 14's 2 GiB on 2 threads; a larger tile and more workers need more."""
    need = tiled.tiled_memory_need
    small, huge = need((16384, 16384), 3, workers=2), need((65536, 65536), 3, workers=2)
    assert huge - small == 15 * 256 * tiled.SURVEY_BYTES_PER_TILE
    assert huge <= 2 << 30
    assert need((65536, 65536), 3, workers=2, tile=2048) > huge
    assert need((65536, 65536), 3, workers=4) > huge
    assert need((65536, 65536), 3, workers=2, processes=True) > huge


@pytest.mark.parametrize("parts", [1, 2, 7])
def test_histogram_sum_is_the_merge(parts: int) -> None:
    """The histograms folded one tile at a time are those merged at once, to the bit (the
    client keeps no tile's histograms); a part changed shows."""
    from wavetex.encoder.selection import level_histogram

    rng = np.random.default_rng(parts)
    hists = []
    for _ in range(parts):
        key = (rng.lognormal(0, 4, 500) * (rng.random(500) < 0.8)).astype(np.float32)
        hists.append(level_histogram(key, np.sqrt(key), 2))
    folded = tiled._HistogramSum()
    for h in hists:
        folded.add(h)
    for a, b in zip(folded.result(), tiled._merge_histograms(hists), strict=True):
        assert np.array_equal(a, b) and a.tobytes() == b.astype(a.dtype).tobytes()
    other = tiled._HistogramSum()
    for h in [*hists[:-1], (hists[-1][0], hists[-1][1], hists[-1][2] * 1.0000001)]:
        other.add(h)
    assert not np.array_equal(other.result()[2], folded.result()[2])


def test_one_blas_thread_in_process(monkeypatch: pytest.MonkeyPatch) -> None:
    """On a local cluster of threads, numpy's BLAS runs on one thread while the tiles are
    encoded (its own threads spinning on the workers' cores made the color products 15
    times slower), and gets its thread count back after."""
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads() -> set[int]:
        return {int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"}

    assert blas_threads(), "numpy's BLAS is not seen by threadpoolctl"
    seen: list[set[int]] = []
    real = tiled._tile_values

    def recording(*args: Any) -> Any:
        seen.append(blas_threads())
        return real(*args)

    monkeypatch.setattr(tiled, "_tile_values", recording)
    with threadpool_limits(limits=2, user_api="blas"):
        data = _photo((40, 37), 3)
        result = encode_tiled(data, EncodeOptions(threshold=3.0), tile=16, workers=2)
        assert blas_threads() == {2}
    assert seen and all(s == {1} for s in seen)
    assert_same(wavetex.encode(data, threshold=3.0), result)
