"""``wavetex encode`` past one machine's memory (issue 14, items 1 and 4): the tiled path on
Dask chosen by ``--tile``/``--workers``/``--scheduler`` (or by size), its container the
whole-array encode's, and its memory computed up front and refused beyond --max-memory in
one line. Real files, a real ``wavetex`` process, a real scheduler on 127.0.0.1."""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from wavetex.encoder import cli
from wavetex.encoder.cli import (
    ENCODE_BYTES_PER_SAMPLE,
    TiledRun,
    check_tiled_memory,
    choose_tiled,
    tiled_memory,
    tiles_asked,
)
from wavetex.encoder.container import Container
from wavetex.encoder.errors import MemoryLimitError
from wavetex.encoder.options import (
    ENCODE_OPTIONS,
    RUN_OPTIONS,
    TILED_SAMPLES,
    add_encode_arguments,
    add_run_arguments,
    parse_tile,
    query_params,
    run_values,
)

distributed = pytest.importorskip("distributed")


def wavetex(*args: object, cwd: Path, env: dict[str, str] | None = None) -> Any:
    cmd = [sys.executable, "-m", "wavetex.encoder", *map(str, args)]
    base = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST", "WAVETEX_DASK"))}
    return subprocess.run(
        cmd, cwd=cwd, capture_output=True, text=True, timeout=240, env={**base, **(env or {})}
    )


def _photo(shape: tuple[int, ...], channels: int) -> np.ndarray:
    rng = np.random.default_rng(11)
    grids = np.meshgrid(*(np.linspace(0, 3, s) for s in shape), indexing="ij")
    base = sum(np.sin((i + 1) * g) for i, g in enumerate(grids))
    out = np.stack([base * (c + 1) for c in range(channels)], axis=-1)
    return np.clip(100 + 40 * out + rng.normal(0, 6, out.shape), 0, 255).astype(np.uint8)


@pytest.fixture
def npy(tmp_path: Path) -> Path:
    np.save(tmp_path / "photo.npy", _photo((70, 45), 3))
    return tmp_path / "photo.npy"


def _without_stats(path: Path) -> dict[str, Any]:
    m = Container.open(path).manifest.to_json()
    m.pop("stats")
    return m  # every blob's sha256 in it: equal manifests, equal bytes


# --- the flags ------------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "value"), [("auto", "auto"), ("none", "none"),
                                             ("1024", 1024), ("2^10", 1024), ("2", 2)])  # fmt: skip
def test_tile_values(text: str, value: Any) -> None:
    assert parse_tile(text) == value


@pytest.mark.parametrize("text", ["3", "0", "1", "-4", "2^x", "3^2", "big", "2^31"])
def test_tile_refusals(text: str) -> None:
    with pytest.raises(ValueError, match="power of two"):
        parse_tile(text)


def test_run_options_are_not_sent_by_upload() -> None:
    """How the encode runs is the command's business: no name shared with the encode
    options (the upload query and the server's query model), none in query_params."""
    assert not {s.name for s in RUN_OPTIONS} & {s.name for s in ENCODE_OPTIONS}
    p = argparse.ArgumentParser(exit_on_error=False)
    add_encode_arguments(p)
    add_run_arguments(p)
    args = p.parse_args(["--tile", "2^8", "--workers", "3", "--scheduler", "tcp://h:1"])
    assert run_values(args) == {"tile": 256, "workers": 3, "processes": False,
                                "scheduler": "tcp://h:1", "memory_limit": None}  # fmt: skip
    assert query_params(args) == {}


# --- the rule -------------------------------------------------------------------------------


def test_the_default_rule() -> None:
    big = 1 << 40
    small = 1000
    assert not choose_tiled("auto", False, small, big, 1)  # small: as it always was
    assert choose_tiled("auto", False, TILED_SAMPLES + 1, big, None)  # large: tiles
    assert not choose_tiled("auto", False, TILED_SAMPLES, big, None)
    assert not choose_tiled("auto", False, None, big, None)  # nothing declared
    # the whole encode beyond the bound: tiles only where they fit
    limit = small * ENCODE_BYTES_PER_SAMPLE - 1
    assert choose_tiled("auto", False, small, limit, limit)
    assert not choose_tiled("auto", False, small, limit, limit + 1)
    assert not choose_tiled("none", False, TILED_SAMPLES * 2, big, None)
    assert choose_tiled(64, True, small, big, None)
    assert tiles_asked({"tile": 64, "workers": None, "processes": False, "scheduler": None})
    assert tiles_asked({"tile": "auto", "workers": 2, "processes": False, "scheduler": None})
    assert not tiles_asked({"tile": "auto", "workers": None, "processes": False,
                            "scheduler": None})  # fmt: skip


def test_the_memory_model_grows_with_what_it_names() -> None:
    run = TiledRun(tile=1024, workers=2, processes=False, scheduler=None)
    shape = (16384, 16384)
    need = tiled_memory(shape, 3, run)
    assert tiled_memory(shape, 3, TiledRun(tile=2048, workers=2, processes=False,
                                           scheduler=None)) > need  # fmt: skip
    assert tiled_memory(shape, 3, TiledRun(tile=1024, workers=4, processes=False,
                                           scheduler=None)) > need  # fmt: skip
    assert tiled_memory(shape, 3, TiledRun(tile=1024, workers=2, processes=True,
                                           scheduler=None)) > need  # fmt: skip
    assert tiled_memory(shape, 3, run, held=1 << 30) == need + (1 << 30)
    remote = TiledRun(tile=1024, workers=2, processes=False, scheduler="tcp://h:1")
    assert tiled_memory(shape, 3, remote) < need  # the cluster's workers are not here


def test_a_refusal_names_what_fits() -> None:
    shape, channels = (4096, 4096), 3
    run = TiledRun(tile=2048, workers=4, processes=True, scheduler=None)
    fits = TiledRun(tile=2048, workers=1, processes=True, scheduler=None)
    limit = tiled_memory(shape, channels, fits)
    assert tiled_memory(shape, channels, run) > limit  # the checker can fail
    with pytest.raises(MemoryLimitError) as err:
        check_tiled_memory("in.npy", shape, channels, run, limit)
    line = str(err.value)
    assert "\n" not in line and "needs about" in line
    found = re.search(r"--tile (\d+) --workers (\d+) fits", line)
    assert found, line
    named = TiledRun(tile=int(found[1]), workers=int(found[2]), processes=True, scheduler=None)
    assert tiled_memory(shape, channels, named) <= limit  # what it names does fit
    check_tiled_memory("in.npy", shape, channels, fits, limit)  # no refusal
    with pytest.raises(MemoryLimitError, match="no tile fits"):
        check_tiled_memory("in.npy", shape, channels, run, 1 << 20)


# --- the command ----------------------------------------------------------------------------


def test_tiled_equals_whole_from_the_command(npy: Path) -> None:
    """--tile 16 --workers 2 (a .npy read as a memory map, a region a tile) gives the
    container of --tile none, blob for blob; the line says it went tiled."""
    cwd = npy.parent
    whole = wavetex("encode", npy.name, "-o", "w.wct", "--channels-last", "--kind", "image",
                    "--threshold", "3", "--tile", "none", cwd=cwd)  # fmt: skip
    tiled = wavetex("encode", npy.name, "-o", "t.wct", "--channels-last", "--kind", "image",
                    "--threshold", "3", "--tile", "16", "--workers", "2", cwd=cwd)  # fmt: skip
    assert whole.returncode == 0 and tiled.returncode == 0, (whole.stderr, tiled.stderr)
    assert "tiled:" not in whole.stdout
    assert "tiled: 15 tiles of 16 texels per axis on 2 local threads" in tiled.stdout
    assert _without_stats(cwd / "w.wct") == _without_stats(cwd / "t.wct")
    other = wavetex("encode", npy.name, "-o", "o.wct", "--channels-last", "--kind", "image",
                    "--threshold", "6", "--tile", "16", cwd=cwd)  # fmt: skip
    assert other.returncode == 0, other.stderr
    assert _without_stats(cwd / "o.wct") != _without_stats(cwd / "w.wct")  # it can fail


def test_tiled_default_target_on_processes(npy: Path) -> None:
    """The default target (one threshold over all tiles) on two worker processes."""
    cwd = npy.parent
    whole = wavetex("encode", npy.name, "-o", "w.wct", "--channels-last", cwd=cwd)
    tiled = wavetex("encode", npy.name, "-o", "t.wct", "--channels-last", "--tile", "32",
                    "--workers", "2", "--processes", cwd=cwd)  # fmt: skip
    assert whole.returncode == 0 and tiled.returncode == 0, tiled.stderr
    assert "on 2 local processes" in tiled.stdout
    assert _without_stats(cwd / "w.wct") == _without_stats(cwd / "t.wct")


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    with distributed.LocalCluster(  # tcp on 127.0.0.1: the command is another process
        n_workers=1,
        threads_per_worker=2,
        processes=False,
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address=":0",
    ) as cluster:
        yield cluster.scheduler_address


def test_on_a_named_scheduler(npy: Path, scheduler: str) -> None:
    """--scheduler, and WAVETEX_DASK_SCHEDULER for a tiled encode that names none."""
    cwd = npy.parent
    ref = wavetex("encode", npy.name, "-o", "w.wct", "--channels-last", "--threshold", "3",
                  cwd=cwd)  # fmt: skip
    by_flag = wavetex("encode", npy.name, "-o", "f.wct", "--channels-last", "--threshold",
                      "3", "--scheduler", scheduler, cwd=cwd)  # fmt: skip
    env = {"WAVETEX_DASK_SCHEDULER": scheduler}
    by_env = wavetex("encode", npy.name, "-o", "e.wct", "--channels-last", "--threshold", "3",
                     "--tile", "16", cwd=cwd, env=env)  # fmt: skip
    for r in (ref, by_flag, by_env):
        assert r.returncode == 0, r.stderr
    assert f"on {scheduler}" in by_flag.stdout and f"on {scheduler}" in by_env.stdout
    for name in ("f.wct", "e.wct"):
        assert _without_stats(cwd / name) == _without_stats(cwd / "w.wct")
    # the variable alone does not ask for tiles: a small input is encoded whole
    small = wavetex("encode", npy.name, "-o", "s.wct", "--channels-last", cwd=cwd,
                    env={"WAVETEX_DASK_SCHEDULER": "tcp://127.0.0.1:9"})  # fmt: skip
    assert small.returncode == 0 and "tiled" not in small.stdout, small.stderr


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--scheduler", "tcp://127.0.0.1:9"], "no Dask scheduler at tcp://127.0.0.1:9"),
        (["--tile", "16", "--max-memory", "64M"], "needs about"),
        (["--tile", "none", "--workers", "2"], "--tile none encodes the whole array"),
        (["--tile", "12"], "power of two"),
        (["--workers", "0"], "below 1"),
        (["--scheduler", "inproc://x"], "tcp://HOST:PORT"),
    ],
)
def test_refused_in_one_line_and_nothing_written(npy: Path, flags: list[str],
                                                 message: str) -> None:  # fmt: skip
    r = wavetex("encode", npy.name, "-o", "x.wct", "--channels-last", *flags, cwd=npy.parent)
    assert r.returncode == 2, r
    assert r.stderr.startswith("wavetex: error: ") and r.stderr.count("\n") == 1, r.stderr
    assert message in r.stderr
    assert sorted(p.name for p in npy.parent.iterdir()) == ["photo.npy"]


def test_refusal_from_the_command_names_the_bound(npy: Path) -> None:
    """The need the line names is tiled_memory's, and a bound just above it encodes."""
    from wavetex.encoder.decoder import format_bytes

    run = TiledRun(tile=16, workers=1, processes=False, scheduler=None)
    need = tiled_memory((70, 45), 3, run)
    r = wavetex("encode", npy.name, "-o", "x.wct", "--channels-last", "--tile", "16",
                "--workers", "1", "--max-memory", str(need - 1), cwd=npy.parent)  # fmt: skip
    assert r.returncode == 2 and f"needs about {format_bytes(need)}" in r.stderr, r.stderr
    ok = wavetex("encode", npy.name, "-o", "x.wct", "--channels-last", "--tile", "16",
                 "--workers", "1", "--max-memory", str(need), cwd=npy.parent)  # fmt: skip
    assert ok.returncode == 0, ok.stderr


def test_auto_takes_tiles_when_only_they_fit(npy: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A bound below the whole encode's least need but above the tiled need: the default
    --tile auto encodes in tiles (in-process, the tiled need made tiny for the tiny input:
    its constants also bound the bases tried, so they stay)."""
    from wavetex.encoder import tiled

    monkeypatch.setattr(tiled, "tiled_memory_need", lambda *args, **kwargs: 1)
    samples = 70 * 45 * 3
    limit = samples * ENCODE_BYTES_PER_SAMPLE - 1
    out = npy.parent / "a.wct"
    argv = [str(npy), "-o", str(out), "--channels-last", "--threshold", "3",
            "--max-memory", str(limit)]  # fmt: skip
    assert cli.encode_main(argv) == 0
    assert _without_stats(out) == _without_stats(_whole(npy))


def _whole(npy: Path) -> Path:
    out = npy.parent / "whole.wct"
    assert cli.encode_main([str(npy), "-o", str(out), "--channels-last", "--threshold", "3"]) == 0
    return out


def test_the_whole_bound_is_unchanged_when_tiles_do_not_fit(npy: Path, capsys: Any) -> None:
    """Beyond --max-memory for both: the whole-array encode's refusal, as before."""
    assert cli.encode_main([str(npy), "-o", str(npy.parent / "x.wct"), "--channels-last",
                            "--max-memory", "1K"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "whose encode needs at least" in err and err.count("\n") == 1


class _KillOnFirstTask(distributed.diagnostics.plugin.SchedulerPlugin):  # type: ignore[misc]
    """A scheduler plugin that SIGKILLs the worker process the first task goes to: a Dask
    worker killed mid-encode, at the moment it has work, without waiting on a clock."""

    name = "kill-on-first-task"

    def __init__(self, scheduler: Any, pids: dict[str, int]) -> None:
        self.scheduler, self.pids = scheduler, pids
        self.killed: list[str] = []

    def transition(self, key: Any, start: str, finish: str, *args: Any, **kwargs: Any) -> None:
        task = self.scheduler.tasks.get(key) if finish == "processing" else None
        worker = getattr(getattr(task, "processing_on", None), "address", None)
        if worker in self.pids and not self.killed:
            self.killed.append(worker)
            os.kill(self.pids[worker], signal.SIGKILL)


def test_a_killed_worker_fails_the_encode_in_one_line(npy: Path) -> None:
    """Its worker process SIGKILLed at the first task (no retries allowed): the command
    says so in one line, status 2, and leaves no output file."""
    import dask

    with (
        dask.config.set({"distributed.scheduler.allowed-failures": 0}),
        distributed.LocalCluster(
            n_workers=1,
            threads_per_worker=1,
            processes=True,
            protocol="tcp",
            host="127.0.0.1",
            dashboard_address=":0",
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        pids = client.run(os.getpid)
        plugin = _KillOnFirstTask(cluster.scheduler, pids)
        cluster.scheduler.add_plugin(plugin)
        r = wavetex("encode", npy.name, "-o", "x.wct", "--channels-last", "--scheduler",
                    cluster.scheduler_address, cwd=npy.parent)  # fmt: skip
    assert plugin.killed, "the plugin never saw a task: the test proved nothing"
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("wavetex: error: ") and r.stderr.count("\n") == 1, r.stderr
    assert "a Dask worker died" in r.stderr
    assert sorted(p.name for p in npy.parent.iterdir()) == ["photo.npy"]


def test_a_zarr_array_whole_and_tiled(tmp_path: Path) -> None:
    """A Zarr array (only the chunked reader reads it): --tile none reads it whole through
    the source, --tile 16 a chunk at a time; the same container."""
    zarr = pytest.importorskip("zarr")
    data = _photo((70, 45), 3)
    array = zarr.create_array(tmp_path / "a.zarr", shape=data.shape, chunks=(16, 16, 3),
                              dtype=data.dtype)  # fmt: skip
    array[...] = data
    whole = wavetex("encode", "a.zarr", "-o", "w.wct", "--channels-last", "--threshold", "3",
                    "--tile", "none", cwd=tmp_path)  # fmt: skip
    tiled = wavetex("encode", "a.zarr", "-o", "t.wct", "--channels-last", "--threshold", "3",
                    "--tile", "16", "--workers", "1", cwd=tmp_path)  # fmt: skip
    assert whole.returncode == 0 and tiled.returncode == 0, (whole.stderr, tiled.stderr)
    assert _without_stats(tmp_path / "w.wct") == _without_stats(tmp_path / "t.wct")


def test_the_srtm_mosaic_folder(shared_data: Path, tmp_path: Path) -> None:
    """The 16 SRTM tiles as one folder: the whole-array path reads the mosaic source."""
    r = wavetex("encode", shared_data / "dem", "-o", "dem.wct", "--threshold", "8",
                cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert Container.open(tmp_path / "dem.wct").manifest.shape == (4801, 4801)
