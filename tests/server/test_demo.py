"""``wavetex demo --quick``: the README's main job, end to end in a subprocess: a server on
loopback, uploads, jobs, renders from the server, and the server stopped afterwards."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest


@pytest.mark.gl
@pytest.mark.slow
def test_quick_demo_runs_the_whole_path(tmp_path: Path, gl_session: object):
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "wavetex.encoder", "demo", "--quick", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    text = done.stdout
    url = re.search(r"wavetex serve on (http://127\.0\.0\.1:\d+)", text)
    assert url, text
    for label in ("photo", "DEM", "MRI slice", "volume", "BRDF"):
        assert re.search(rf"^{label}.*\d+\.\d\d\s+\d+\.\d\d\s+\d+\.\d\d$", text, re.M), label
    for name in ("photo-overview", "photo-closeup", "terrain", "volume", "brdf"):
        assert (out / f"{name}.png").stat().st_size > 1000, name
    fetched = [int(f) for f, _ in re.findall(r"fetched (\d+) of (\d+) bytes", text)]
    assert len(fetched) == 5 and all(f > 0 for f in fetched)
    with pytest.raises(httpx.TransportError):  # stopped
        httpx.get(f"{url[1]}/v1/health", timeout=2)
