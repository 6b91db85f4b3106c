"""The encoder process: one job, from the uploaded file to a stored container.

An upload that is a ``.wct`` container already (its magic bytes) is verified (every blob
against its sha256) and stored unchanged; any other file is encoded by the rule of
``wavetex encode`` (:func:`wavetex.encoder.cli.encode_input`): whole, or in tiles on Dask
(a local cluster, or ``WAVETEX_DASK_SCHEDULER``) for inputs beyond
:data:`~wavetex.encoder.options.TILED_SAMPLES` samples or the job's memory budget, read a
region at a time (raw and ``.npy`` uploads through memory maps). The encode's memory is
computed first and a job beyond the budget fails in one line naming its need.

Runs in its own process (never on the server's event loop). Progress goes to the catalog,
at most every :data:`PROGRESS_INTERVAL` seconds or on a stage change. The container is
written under a temporary name in ``DATA/tmp``, verified by reading it back, then moved
into the store together with the dataset row (:meth:`Catalog.commit_dataset`). A process
whose server died exits at once, so nothing commits behind the back
of a restarted server.
"""

from __future__ import annotations

import multiprocessing
import os
import resource
import shutil
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path
from typing import Any

from wavetex.encoder.cli import EncodeRun, encode_input
from wavetex.encoder.container import MAGIC, Container
from wavetex.encoder.decoder import memory_limit
from wavetex.encoder.encoding import EncodeOptions
from wavetex.encoder.errors import WavetexError
from wavetex.encoder.options import option_values
from wavetex.server.catalog import Catalog
from wavetex.server.errors import storage_error
from wavetex.server.options import EncodeRequest, check_limits
from wavetex.server.storage import Store

PROGRESS_INTERVAL = 0.25  # seconds between progress writes
JOB_MEMORY_REMEDY = "this server's encoder processes have less (WAVETEX_JOB_MEMORY_BYTES)"


def _watch_parent() -> None:
    """Exit as soon as the server that started this process is gone (killed).

    multiprocessing gives the child a sentinel of its parent (the server, even through the
    fork server): the end of a pipe the parent holds open, readable when it dies."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()
        os._exit(3)

    threading.Thread(target=watch, name="wavetex-watch-parent", daemon=True).start()


def one_line(exc: BaseException, upload: Path, filename: str) -> str:
    """The job's error message: one line, naming the upload by its client-side name."""
    full = storage_error(exc)
    if isinstance(exc, WavetexError):  # a refusal names its need (MemoryLimitError too)
        text = str(exc)
    elif full is not None:  # the disk of the data dir (tmp, store or catalog) is full
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        head, _, tail = str(full).partition(":")
        text = f"{head} ({reason}):{tail}"
    elif isinstance(exc, MemoryError):
        text = "out of memory (the dataset is too large for this server)"
    else:
        text = f"internal error ({type(exc).__name__}: {exc})"
    return " ".join(text.replace(str(upload), filename).split())


def _is_container(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(len(MAGIC)) == MAGIC


def _verified_manifest(path: Path) -> dict[str, Any]:
    """The manifest of the container at ``path``, every blob checked against its sha256."""
    container = Container.open(path)
    for name in container.manifest.blobs:
        container.blob_bytes(name)
    return container.manifest.to_json()


def run_job(
    catalog: Catalog,
    store: Store,
    job_id: str,
    upload: Path,
    filename: str,
    tmp_dir: Path,
    limits: tuple[int, int],
    memory: int | None = None,
    run: dict[str, Any] | None = None,
) -> None:
    """Encode the job's upload; the outcome (done or failed) is written to the catalog.
    ``memory``: this process's address-space limit in bytes (beyond: "out of memory"),
    and so the budget the encode's computed need is held to before any pixel is read.
    ``run``: how it runs (:attr:`wavetex.server.settings.Settings.job_run`), by the rule
    of ``wavetex encode`` (:func:`wavetex.encoder.cli.encode_input`): whole, or in tiles
    on a local Dask cluster or the named scheduler."""
    if memory is not None:
        resource.setrlimit(resource.RLIMIT_AS, (memory, memory))
    _watch_parent()
    if not catalog.start_job(job_id, os.getpid()):
        return
    tmp = tmp_dir / f"{job_id}.wct"
    work = tmp_dir / f"{job_id}.work"
    last_time, last_stage = 0.0, ""

    def progress(fraction: float, stage: str) -> None:
        nonlocal last_time, last_stage
        now = time.monotonic()
        if stage != last_stage or now - last_time >= PROGRESS_INTERVAL:
            last_time, last_stage = now, stage
            catalog.report_progress(job_id, 0.05 + 0.9 * fraction, stage)

    try:
        if _is_container(upload):  # encoded already: checked and stored as it is
            catalog.report_progress(job_id, 0.5, "verify")
            manifest = _verified_manifest(upload)
            check_limits(tuple(manifest["shape"]), *limits)
            catalog.commit_dataset(job_id, store, upload, manifest)
            return
        request = EncodeRequest.from_json(catalog.job_params(job_id))
        reader, given = option_values(request)
        how = EncodeRun(
            **(run or {}),
            limit=memory_limit(),
            bound=JOB_MEMORY_REMEDY,
            flags=False,
        )
        work.mkdir()  # the tiled encode's temporary files (spilled tiles, Dask's scratch)
        tempfile.tempdir = str(work)
        catalog.report_progress(job_id, 0.05, "read")
        done = encode_input(
            str(upload),
            tmp,
            reader,
            EncodeOptions(**given),
            how,
            progress=progress,
            check_shape=lambda shape: check_limits(shape, *limits),
        )
        catalog.report_progress(job_id, 0.95, "store")
        if done.tiled:
            print(f"job {job_id}: {filename}{done.note.replace(';', ':', 1)}", file=sys.stderr)
        catalog.commit_dataset(job_id, store, tmp, _verified_manifest(tmp))
    except BaseException as exc:  # the job records every failure; the process exits cleanly
        if not isinstance(exc, WavetexError | MemoryError) and storage_error(exc) is None:
            traceback.print_exc(file=sys.stderr)  # a bug: its traceback goes to the log
        catalog.fail_job(job_id, one_line(exc, upload, filename))
    finally:
        tmp.unlink(missing_ok=True)
        shutil.rmtree(work, ignore_errors=True)
