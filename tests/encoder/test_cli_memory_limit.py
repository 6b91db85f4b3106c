"""``wavetex encode --memory-limit BYTES`` (issue 14 item 4): the encode's budget, one
option of the run table (``--max-memory`` is its older name, the same option), and a
refusal names the flag as it was given."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from wavetex.encoder.options import RUN_OPTIONS, add_run_arguments, parse_byte_count


def wavetex(*args: object, cwd: Path) -> Any:
    cmd = [sys.executable, "-m", "wavetex.encoder", *map(str, args)]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST", "WAVETEX_"))}
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=120, env=env)


def test_memory_limit_is_one_run_option_with_its_older_name() -> None:
    (spec,) = [s for s in RUN_OPTIONS if s.name == "memory_limit"]
    assert spec.flag == "--memory-limit" and spec.aliases == ("--max-memory",)
    p = argparse.ArgumentParser(exit_on_error=False)
    add_run_arguments(p)
    assert p.parse_args(["--memory-limit", "512M"]).memory_limit == 512 << 20
    assert p.parse_args(["--max-memory", "1G"]).memory_limit == 1 << 30
    assert p.parse_args([]).memory_limit is None
    with pytest.raises(ValueError, match="not a byte count"):
        parse_byte_count("lots")


@pytest.fixture
def npy(tmp_path: Path) -> Path:
    path = tmp_path / "a.npy"
    np.save(path, (np.arange(96 * 80 * 3) % 251).astype(np.uint8).reshape(96, 80, 3))
    return path


@pytest.mark.parametrize("flag", ["--memory-limit", "--max-memory"])
def test_a_whole_encode_beyond_the_limit_names_the_flag_given(npy: Path, flag: str) -> None:
    r = wavetex("encode", npy.name, "-o", "a.wct", "--channels-last", flag, "1K", cwd=npy.parent)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("wavetex: error: a.npy: declares 23040 samples")
    assert r.stderr.endswith(f"raise the bound with {flag}\n") and r.stderr.count("\n") == 1
    assert not (npy.parent / "a.wct").exists()


def test_a_tiled_encode_beyond_the_limit_names_its_need(npy: Path) -> None:
    pytest.importorskip("distributed")
    r = wavetex("encode", npy.name, "-o", "a.wct", "--channels-last", "--tile", "16",
                "--workers", "1", "--memory-limit", "64M", cwd=npy.parent)  # fmt: skip
    assert r.returncode == 2, r.stderr
    line = r.stderr
    assert "a tiled encode of 23040 samples" in line and "needs about" in line, line
    assert "over the bound of 64 MiB" in line and line.endswith("with --memory-limit\n"), line
    assert not (npy.parent / "a.wct").exists()
