"""Encode jobs on Dask (issue 14): the server's jobs follow the rule of ``wavetex encode``
(:func:`wavetex.encoder.cli.encode_input`), run their tiles on the scheduler that
``WAVETEX_DASK_SCHEDULER`` names, are held to the job's memory budget up front, and a
Dask worker killed mid-encode fails the job in one line, leaving nothing behind.

The scheduler is a real ``dask.distributed`` cluster of worker processes started by the
test on 127.0.0.1; the servers are real ``wavetex serve`` processes.
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.server.conftest import Server, follow_job, npy_bytes, start_server, upload
from wavetex.encoder.container import Container

distributed = pytest.importorskip("distributed")  # the scale extra; CI installs it


def _photo(shape: tuple[int, ...], channels: int) -> np.ndarray:
    """Smooth data with noise: thresholds cut somewhere in the middle."""
    rng = np.random.default_rng(3)
    grids = np.meshgrid(*(np.linspace(0, 3, s) for s in shape), indexing="ij")
    base = sum(np.sin((i + 1) * g) for i, g in enumerate(grids))
    out = np.stack([base * (c + 1) for c in range(channels)], axis=-1)
    return np.clip(100 + 40 * out + rng.normal(0, 6, out.shape), 0, 255).astype(np.uint8)


class _Tasks(distributed.diagnostics.plugin.SchedulerPlugin):  # type: ignore[misc]
    """Counts the tasks the scheduler hands to a worker; with ``kill`` set, SIGKILLs the
    worker process the first one goes to (a worker killed mid-encode, at the moment it
    has work, without waiting on a clock)."""

    name = "wavetex-test-tasks"

    def __init__(self, scheduler: Any, pids: dict[str, int], kill: bool) -> None:
        self.scheduler, self.pids, self.kill = scheduler, pids, kill
        self.started = 0
        self.killed: list[str] = []

    def transition(self, key: Any, start: str, finish: str, *args: Any, **kwargs: Any) -> None:
        if finish != "processing":
            return
        self.started += 1
        task = self.scheduler.tasks.get(key)
        worker = getattr(getattr(task, "processing_on", None), "address", None)
        if self.kill and worker in self.pids and not self.killed:
            self.killed.append(worker)
            os.kill(self.pids[worker], signal.SIGKILL)


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    """One local cluster of a worker process on 127.0.0.1 (tcp): the servers' scheduler.
    No retries, so a killed worker fails the encode at once."""
    import dask

    with (
        dask.config.set({"distributed.scheduler.allowed-failures": 0}),
        distributed.LocalCluster(
            n_workers=1,
            threads_per_worker=2,
            processes=True,
            protocol="tcp",
            host="127.0.0.1",
            dashboard_address=":0",
        ) as made,
    ):
        yield made


@pytest.fixture
def tasks(cluster: Any) -> Iterator[_Tasks]:
    """A fresh task counter on the cluster's scheduler (removed after the test)."""
    with distributed.Client(cluster) as client:
        plugin = _Tasks(cluster.scheduler, client.run(os.getpid), kill=False)
    cluster.scheduler.add_plugin(plugin)
    yield plugin
    cluster.scheduler.remove_plugin(name=plugin.name)


@pytest.fixture
def dask_server(tmp_path: Path, cluster: Any) -> Iterator[Server]:
    """A server whose jobs go in tiles of 16 texels (``WAVETEX_JOB_TILE``, as ``--tile
    16``) to the cluster's scheduler."""
    s = start_server(
        tmp_path / "data",
        max_upload_bytes="10000000",
        dask_scheduler=cluster.scheduler_address,
        job_tile="16",
    )
    yield s
    s.stop()


def _stored(data: Path) -> list[Path]:
    return sorted((data / "containers").rglob("*.wct"))


def _blobs(raw: bytes) -> dict[str, bytes]:
    c = Container.from_buffer(raw)
    return {name: bytes(c.blob_bytes(name)) for name in c.manifest.blobs}


def test_a_job_runs_its_tiles_on_the_named_scheduler(
    dask_server: Server, tasks: _Tasks, tmp_path: Path
) -> None:
    """The job's tiles are the scheduler's tasks, and its container is the whole-array
    encode's (blobs byte for byte, as ``wavetex encode --tile none`` makes it)."""
    pixels = _photo((70, 45), 3)
    body = npy_bytes(pixels)
    with dask_server.client() as c:
        job, _ = follow_job(
            c, upload(c, body, "photo.npy", channels_last="true", threshold=3)["id"]
        )
        assert job["state"] == "done", job
        sha = c.get(f"/v1/datasets/{job['dataset_id']}").json()["sha256"]
    assert tasks.started >= 5 * 3, "the tiles (5x3 of them) did not run on the scheduler"
    assert "tiled: 15 tiles of 16 texels per axis on tcp://127.0.0.1" in dask_server.log.read_text()
    (tmp_path / "photo.npy").write_bytes(body)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST", "WAVETEX_"))}
    cmd = [sys.executable, "-m", "wavetex.encoder", "encode", "photo.npy", "-o", "w.wct",
           "--channels-last", "--threshold", "3", "--tile", "none"]  # fmt: skip
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    (stored,) = _stored(dask_server.data)
    assert stored.stem == sha
    assert _blobs(stored.read_bytes()) == _blobs((tmp_path / "w.wct").read_bytes())


def test_a_small_job_under_auto_is_encoded_whole(
    tmp_path: Path, cluster: Any, tasks: _Tasks
) -> None:
    """``--tile auto`` (the default): a small upload is encoded whole, as by the command;
    the scheduler sees no task."""
    with start_server(tmp_path / "data", dask_scheduler=cluster.scheduler_address) as s:
        with s.client() as c:  # type: ignore[attr-defined]
            job, _ = follow_job(c, upload(c, npy_bytes(_photo((40, 30), 1)), "small.npy")["id"])
    assert job["state"] == "done", job
    assert tasks.started == 0


def _npy_header_only(shape: tuple[int, ...]) -> bytes:
    """A ``.npy`` file whose header declares ``shape`` (uint8) and holds no data: what
    the job's memory rule must refuse from the header alone."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "|u1", "fortran_order": False, "shape": shape}
    )
    return buf.getvalue() + b"\0" * 64


def test_a_job_beyond_its_memory_budget_is_refused_up_front(tmp_path: Path) -> None:
    """WAVETEX_JOB_MEMORY_BYTES is the job's budget: a job whose tiled encode would need
    more fails before any pixel is read, in one line naming the need and the setting."""
    with start_server(
        tmp_path / "data", job_memory_bytes=str(1 << 30), max_samples=str(1 << 30)
    ) as s:
        with s.client() as c:  # type: ignore[attr-defined]
            shape = (20000, 20000)  # 4e8 samples: beyond TILED_SAMPLES, so tiled
            job, _ = follow_job(c, upload(c, _npy_header_only(shape), "huge.npy")["id"])
            assert job["state"] == "failed", job
            error = job["error"]
            assert error.startswith("huge.npy: a tiled encode of 400000000 samples"), error
            assert "needs about" in error and "over the bound of" in error, error
            assert "WAVETEX_JOB_MEMORY_BYTES" in error and "\n" not in error, error
            assert "--tile" not in error  # the uploader sets no flags
            assert c.get("/v1/datasets").json()["total"] == 0
    assert not _stored(s.data) and not list((s.data / "tmp").iterdir())


def test_a_killed_dask_worker_fails_the_job_and_leaves_nothing(
    dask_server: Server, cluster: Any, tasks: _Tasks
) -> None:
    """The worker process running the job's first tile is SIGKILLed (a scheduler plugin):
    the job fails in one line naming the cause; no dataset, no stored container, no temp
    file, and the upload is discarded (as for every failed job)."""
    tasks.kill = True
    with dask_server.client() as c:
        body = npy_bytes(_photo((64, 48), 3))
        job, _ = follow_job(c, upload(c, body, "photo.npy", channels_last="true")["id"])
        assert tasks.killed, "the plugin never saw a task: the test proved nothing"
        assert job["state"] == "failed", job
        assert "Dask worker died" in job["error"] and "\n" not in job["error"], job
        assert c.get("/v1/datasets").json()["total"] == 0
        r = c.get("/v1/health")
        assert r.status_code == 200  # the server itself is fine
    data = dask_server.data
    assert not _stored(data)
    assert not list((data / "tmp").iterdir())
    assert not list((data / "uploads").iterdir())
    assert "Traceback" not in dask_server.log.read_text()


def test_a_bad_scheduler_setting_stops_the_server_with_one_line(tmp_path: Path) -> None:
    from wavetex.encoder.errors import InputError

    with pytest.raises(InputError, match="exited") as caught:
        start_server(tmp_path / "data", dask_scheduler="localhost:8786")
    assert "WAVETEX_DASK_SCHEDULER" in str(caught.value)
    with pytest.raises(InputError, match="exited") as caught:
        start_server(tmp_path / "data", job_tile="17")
    assert "WAVETEX_JOB_TILE" in str(caught.value)


def test_a_job_on_the_local_cluster_leaves_no_temporary_file(tmp_path: Path) -> None:
    """No scheduler named: the job's tiles run on a local cluster of processes in its
    encoder process; once done, nothing of it is left in DATA/tmp (its spilled tiles and
    Dask's scratch space went with the job)."""
    with start_server(tmp_path / "data", job_tile="16", job_workers="1", job_processes="true") as s:
        with s.client() as c:  # type: ignore[attr-defined]
            body = npy_bytes(_photo((40, 36), 3))
            job, _ = follow_job(c, upload(c, body, "photo.npy", channels_last="true")["id"])
            assert job["state"] == "done", job
    assert "tiled: 9 tiles of 16 texels per axis on 1 local processes" in s.log.read_text()
    assert not list((s.data / "tmp").iterdir())
