"""Scheduling encode jobs: one encoder process per job, at most ``max_concurrent_jobs`` at
once, started from a fork server that has the encoder imported already (so a job starts in
milliseconds, and no process is forked from the threaded server itself).

The server never blocks its event loop on a job: each job is an asyncio task that waits for
a slot, starts the process and waits for it to exit on the loop (its sentinel), holding no
thread. A process that dies without recording an outcome (killed, out of memory) fails its
job here. Every failed job is logged (one line: its id, file name and reason).
"""

from __future__ import annotations

import asyncio
import fcntl
import logging
import multiprocessing
import os
import shutil
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any

from wavetex.encoder.errors import InputError
from wavetex.server.catalog import INTERRUPTED, Catalog
from wavetex.server.settings import Settings
from wavetex.server.storage import Store
from wavetex.server.uploads import DiskBudget, Upload

log = logging.getLogger("wavetex.server")
_CONTEXT = multiprocessing.get_context("forkserver")
_CONTEXT.set_forkserver_preload(["wavetex.server.worker"])


def _run_job(*args: Any, **kwargs: Any) -> None:
    """In the encoder process: :func:`wavetex.server.worker.run_job` (preloaded by the fork
    server; the server itself never imports the encoder)."""
    from wavetex.server.worker import run_job

    run_job(*args, **kwargs)


async def _exited(process: BaseProcess) -> None:
    """Wait until ``process`` exits, on the event loop: its sentinel becomes readable then.
    No thread is held, so any number of running jobs leave the threads the requests use
    (the loop's default executor) free."""
    loop = asyncio.get_running_loop()
    exited: asyncio.Future[None] = loop.create_future()
    fd = process.sentinel

    def readable() -> None:
        if not exited.done():
            exited.set_result(None)

    loop.add_reader(fd, readable)
    try:
        await exited
    finally:
        loop.remove_reader(fd)
    process.join()  # reaps it at once: it has exited


def own_data_dir(data_dir: Path) -> int:
    """Take this process's exclusive hold of ``data_dir`` (an ``flock`` of
    ``DATA/server.lock``, let go when the process ends, even by ``kill -9``) and return
    its file descriptor; one :class:`InputError` line when another live server holds it.
    A server clears the uploads and interrupts the jobs it finds at its start: those of a
    server that is gone, never those of one still running."""
    path = data_dir / "server.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise InputError(
            f"{data_dir}: another wavetex serve uses this data directory; give each server"
            " its own WAVETEX_DATA_DIR (servers share datasets through one"
            " WAVETEX_STORE=s3://BUCKET/PREFIX)"
        ) from None
    return fd


class JobRunner:
    """Runs the encoder processes of the jobs submitted to it. Holds the data directory
    (:func:`own_data_dir`) from its creation, before the app's startup interrupts the
    jobs a previous server left, and makes the catalog serve a shared store's datasets
    (:meth:`Catalog.share`)."""

    def __init__(self, catalog: Catalog, store: Store, settings: Settings) -> None:
        self.catalog, self.store, self.settings = catalog, store, settings
        self._owner = own_data_dir(settings.data_dir)
        catalog.share(store, settings.store_grace_s)
        self.uploads = settings.data_dir / "uploads"
        self.tmp = settings.data_dir / "tmp"
        self._slots: asyncio.Semaphore | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._processes: dict[str, BaseProcess] = {}
        self._reserved = 0  # jobs reserved by reserve(): being uploaded, queued or running
        self.disk = DiskBudget(settings.max_upload_disk_bytes)  # their upload folders

    def reserve(self) -> bool:
        """Take one of the ``max_queued_jobs`` places for a job about to be uploaded, or
        return False when all are taken. The check and the count are one step on the event
        loop (no await between them), so concurrent uploads cannot overrun the limit. The
        place is handed to :meth:`submit`, or given back with :meth:`release`."""
        if self._reserved >= self.settings.max_queued_jobs:
            return False
        self._reserved += 1
        return True

    def release(self) -> None:
        """Give back a place taken by :meth:`reserve` (an upload that failed)."""
        self._reserved -= 1

    def upload_dir(self, job_id: str) -> Path:
        return self.uploads / job_id

    def discard_upload(self, folder: Path) -> None:
        shutil.rmtree(folder, ignore_errors=True)

    def discard_job_files(self, job_id: str) -> None:
        """Remove what a job's encoder process may leave in ``DATA/tmp`` when it dies
        (killed, out of memory) before its own cleanup: its container being written
        (``JOB.wct``, the tiled encoder's ``.JOB.wct.*`` parts) and its work folder
        (``JOB.work``: spilled tiles, a local Dask cluster's scratch space)."""
        (self.tmp / f"{job_id}.wct").unlink(missing_ok=True)
        for path in [self.tmp / f"{job_id}.work", *self.tmp.glob(f".{job_id}.wct.*")]:
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)

    async def start(self) -> None:
        """Clear what a previous server left half done and start the fork server."""
        for folder in (self.uploads, self.tmp):
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir(parents=True)
        self._slots = asyncio.Semaphore(self.settings.max_concurrent_jobs)
        from multiprocessing import forkserver

        await asyncio.to_thread(forkserver.ensure_running)

    def new_upload(self) -> Upload:
        """An upload that takes its bytes from :attr:`disk` (given back by
        :meth:`submit`'s job when it ends, or by the caller's ``release`` on failure)."""
        return Upload(self.disk)

    def submit(self, job_id: str, upload: Path, filename: str, held: Upload) -> None:
        """Queue a job in the place :meth:`reserve` took for it, with its upload (the
        place and the upload's disk budget ``held`` are released when it ends)."""
        task = asyncio.get_running_loop().create_task(self._run(job_id, upload, filename, held))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        task.add_done_callback(lambda _: self.release())
        task.add_done_callback(lambda _: held.release())  # also if cancelled before it ran

    async def _run(self, job_id: str, upload: Path, filename: str, held: Upload) -> None:
        assert self._slots is not None, "JobRunner.start() was not awaited"
        s = self.settings
        try:
            async with self._slots:
                process = _CONTEXT.Process(
                    target=_run_job,
                    args=(self.catalog, self.store, job_id, upload, filename, self.tmp),
                    kwargs={
                        "limits": (s.max_axis, s.max_samples),
                        "memory": s.job_memory_bytes,
                        "run": s.job_run,
                    },
                    name=f"wavetex-job-{job_id}",
                )
                self._processes[job_id] = process
                await asyncio.to_thread(process.start)
                await _exited(process)
                if process.exitcode != 0:
                    code = process.exitcode
                    how = f"killed by signal {-code}" if code and code < 0 else f"status {code}"
                    await asyncio.to_thread(
                        self.catalog.fail_job, job_id, f"the encoder process died ({how})"
                    )
                    # it may have died between storing its container and the commit
                    await asyncio.to_thread(self.catalog.sweep_orphans, self.store)
            job = await asyncio.to_thread(self.catalog.job, job_id)
            if job["state"] == "failed":
                reason = " ".join(str(job["error"]).split())  # one line
                log.error("job %s (%s) failed: %s", job_id, filename, reason)
        finally:
            self._processes.pop(job_id, None)
            self.discard_job_files(job_id)
            self.discard_upload(upload.parent)
            held.release()  # in the same step: once the folder is gone, so are its bytes

    async def stop(self) -> None:
        """Stop every running encoder process; their and the queued jobs fail (interrupted)."""
        for job_id, process in list(self._processes.items()):
            self.catalog.fail_job(job_id, INTERRUPTED)
            if process.is_alive():
                process.terminate()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.wait(self._tasks, timeout=10)
        self.catalog.interrupt_unfinished()
