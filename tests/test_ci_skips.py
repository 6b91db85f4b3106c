"""The CI rule of tests/conftest.py: under WAVETEX_TEST_NO_SKIP a skip is a failure (an
expected failure stays one), so a missing install step cannot pass as a green run."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import NO_SKIP, ROOT

CASES = """
import pytest

def test_skips():
    pytest.skip("no such extra")

@pytest.mark.xfail(strict=True)
def test_fails_as_expected():
    assert False
"""


def _run(path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    clean = {k: v for k, v in os.environ.items() if k != NO_SKIP}
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "tests.conftest", "-p", "no:cacheprovider",
         "--rootdir", str(path.parent), str(path)],
        cwd=ROOT, env={**clean, **env}, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip


def test_a_skip_fails_only_under_the_ci_variable(tmp_path: Path):
    cases = tmp_path / "test_cases.py"
    cases.write_text(CASES)
    here = _run(cases)
    assert here.returncode == 0 and "1 skipped, 1 xfailed" in here.stdout, here.stdout
    ci = _run(cases, **{NO_SKIP: "1"})
    assert ci.returncode == 1 and "1 failed, 1 xfailed" in ci.stdout, ci.stdout
    assert "no such extra" in ci.stdout
