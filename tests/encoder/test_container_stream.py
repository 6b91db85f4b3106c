"""The streamed container writer (issue 14, item 3): ``write_container_files`` writes, from
blob files read a chunk at a time, the bytes ``write_container`` writes from the same blobs
as arrays, atomically (nothing left on failure)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import wavetex
from wavetex.encoder import container
from wavetex.encoder.container import Container, write_container, write_container_files


def _encoded(**options: Any) -> Any:
    rng = np.random.default_rng(3)
    data = (rng.random((300, 257, 3)) * 255).astype(np.uint8)
    return wavetex.encode(data, **options)


def _files(folder: Path, blobs: dict[str, np.ndarray]) -> dict[str, Path]:
    out = {}
    for name, blob in blobs.items():
        out[name] = folder / f"{name}.blob"
        out[name].write_bytes(np.ascontiguousarray(blob).tobytes())
    return out


@pytest.mark.parametrize(
    "options", [{"threshold": 2.0}, {"lossless": True}, {"threshold": 1.0, "quant": "f16"}]
)
def test_same_bytes_as_write_container(tmp_path: Path, options: dict[str, Any]) -> None:
    e = _encoded(**options)
    write_container(tmp_path / "a.wct", e.manifest, e.blobs)
    written = write_container_files(tmp_path / "b.wct", e.manifest, _files(tmp_path, e.blobs))
    assert (tmp_path / "a.wct").read_bytes() == (tmp_path / "b.wct").read_bytes()
    assert written == Container.open(tmp_path / "b.wct").manifest


def test_same_bytes_can_differ(tmp_path: Path) -> None:
    """The comparison above can fail: one byte of one blob changed shows."""
    e = _encoded(threshold=2.0)
    write_container(tmp_path / "a.wct", e.manifest, e.blobs)
    files = _files(tmp_path, e.blobs)
    raw = bytearray(files["coeffs0"].read_bytes())
    raw[5] ^= 1
    files["coeffs0"].write_bytes(bytes(raw))
    write_container_files(tmp_path / "b.wct", e.manifest, files)
    assert (tmp_path / "a.wct").read_bytes() != (tmp_path / "b.wct").read_bytes()


def test_chunks_and_the_copy_fallback(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Hashes over several chunks (a chunk smaller than the blobs) and the copy through a
    buffer (no copy_file_range between these files): the same bytes."""
    e = _encoded(lossless=True)
    write_container(tmp_path / "a.wct", e.manifest, e.blobs)
    page = e.manifest.page_size or 4096
    monkeypatch.setattr(container, "STREAM_CHUNK", page * 3)

    def no_kernel_copy(*args: Any) -> int:
        raise OSError(18, "Invalid cross-device link")

    monkeypatch.setattr(os, "copy_file_range", no_kernel_copy)
    assert max(np.asarray(b).nbytes for b in e.blobs.values()) > page * 3
    write_container_files(tmp_path / "b.wct", e.manifest, _files(tmp_path, e.blobs))
    assert (tmp_path / "a.wct").read_bytes() == (tmp_path / "b.wct").read_bytes()


def test_short_file_or_failure_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A blob file that changes under the writer (shorter than hashed) and a failure in the
    middle of the copy: an error, no output, no temporary file."""
    e = _encoded(threshold=2.0)
    blobs = tmp_path / "blobs"
    blobs.mkdir()
    out = tmp_path / "out"
    out.mkdir()
    files = _files(blobs, e.blobs)
    real = container._copy_file

    def shrink_then_copy(src: int, dst: int, nbytes: int) -> None:
        os.truncate(files["coeffs0"], 10)
        real(src, dst, nbytes)

    monkeypatch.setattr(container, "_copy_file", shrink_then_copy)
    with pytest.raises(OSError, match="short"):
        write_container_files(out / "c.wct", e.manifest, files)
    assert not list(out.iterdir())

    def fail(src: int, dst: int, nbytes: int) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(container, "_copy_file", fail)
    with pytest.raises(KeyboardInterrupt):
        write_container_files(out / "c.wct", e.manifest, _files(blobs, e.blobs))
    assert not list(out.iterdir())
