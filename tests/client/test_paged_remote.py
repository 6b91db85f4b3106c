"""Paged rendering from a real loopback ``wavetex serve``: the pages a frame lacks are
fetched as Range requests (adjacent pages in one), verified, loaded, and the converged
frame equals the local unpaged render bit for bit; and ``wavetex render --gpu-budget``."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from tests.server.conftest import Server, encode_file, start_server
from wavetex.client.remote import RemoteContainer
from wavetex.encoder.cli import main
from wavetex.encoder.container import Container
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.plan import PageLayout, level_prefix

CLOSE_UP = (0.5, 0.25, 0.5625, 0.3125)
BUDGET = 256 << 10


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, str, Path]]:
    """A 512^2 noise container (level prefix ~1.5 MB, several times BUDGET) on a server."""
    data = np.random.default_rng(5).random((512, 512, 3)).astype(np.float32)
    path = tmp_path_factory.mktemp("wct") / "noise.wct"
    encode(data, EncodeOptions(threshold=0.02, quant="f16", base_levels=3)).write(str(path))
    server = start_server(tmp_path_factory.mktemp("serve") / "data")
    with server.client() as client:
        dataset = encode_file(client, path.read_bytes(), "noise.wct")
    yield server, f"{server.url}/v1/datasets/{dataset}", path
    server.stop()


def test_adjacent_pages_are_one_range():
    data = np.random.default_rng(1).random((64, 64, 1)).astype(np.float32)
    m = encode(data, EncodeOptions(threshold=0.01, quant="u8", base_levels=1)).manifest
    layout = PageLayout(m, 32)
    ranges = layout.ranges([0, 1, 2, 5, 7, 8])
    for blob, spans in ranges.items():
        size = layout.page_bytes(blob)
        assert spans == [(0, 3 * size), (5 * size, 6 * size), (7 * size, 9 * size)], blob


@pytest.mark.gl
def test_paged_remote_close_up_fetches_only_its_pages(
    quad: ModuleType, served: tuple[Server, str, Path], tmp_path: Path
):
    _, url, path = served
    local = Container.open(str(path))
    m = local.manifest
    size = (64, 64)
    remote = RemoteContainer.open(url, tmp_path / "cache")
    try:
        with quad.QuadRenderer(remote, budget=BUDGET) as paged:
            got, stats = paged.refine(size, m.levels, (), CLOSE_UP)
            again, second = paged.refine(size, m.levels, (), CLOSE_UP)
        assert stats.converged and stats.rounds >= 2 and stats.requests > 0
        prefix = level_prefix(m, m.levels).nbytes
        assert 0 < stats.fetched_bytes < prefix / 4  # the close-up's pages, not the prefix
        assert second.rounds == 1 and second.fetched_bytes == 0 and second.requests == 0
    finally:
        remote.close()
    with quad.QuadRenderer(local) as flat:
        want = flat.render(size, m.levels, (), CLOSE_UP)
    assert np.array_equal(got, want) and np.array_equal(again, want)


@pytest.mark.gl
def test_render_cli_gpu_budget_prints_each_frame(
    gl: object, served: tuple[Server, str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    """--gpu-budget: paged when the prefix exceeds it, the same PNG as the unpaged render;
    --path with --frames: one line per frame; --json: the frames' records."""
    _, url, path = served
    region = ",".join(map(str, CLOSE_UP))
    cache = tmp_path / "cache"
    paged, flat = tmp_path / "paged.png", tmp_path / "flat.png"
    args = ["--region", region, "--width", "64", "--height", "64"]
    env = pytest.MonkeyPatch()
    env.setenv("WAVETEX_CACHE_DIR", str(cache))
    try:
        assert main(["render", url, "-o", str(paged), "--gpu-budget", "0.25", *args]) == 0
        out = capsys.readouterr().out
        assert out.startswith("frame 0: level 9/9, ") and "converged" in out, out
        assert main(["render", str(path), "-o", str(flat), *args]) == 0
        capsys.readouterr()
        assert paged.read_bytes() == flat.read_bytes()
        fly = ["--path", "0.5,0.25,0.5078125,0.2578125", "--frames", "5", "--json", "--width", "64"]
        fly_png = tmp_path / "fly.png"
        assert main(["render", url, "-o", str(fly_png), "--gpu-budget", "0.25", *fly]) == 0
        record = json.loads(capsys.readouterr().out)
        frames = record["frames"]
        assert len(frames) == 5 and all(f["converged"] for f in frames)
        assert [f["level"] for f in frames] == sorted(f["level"] for f in frames)
        assert all(f["resident_bytes"] <= BUDGET for f in frames)
        assert main(["render", url, "-o", str(fly_png), "--gpu-budget", "64", *args]) == 0
        assert "paged" not in capsys.readouterr().out  # the prefix fits: unpaged
        assert main(["render", str(path), "-o", str(fly_png), "--path", region]) == 2
        assert "--path needs --gpu-budget" in capsys.readouterr().err
    finally:
        env.undo()


@pytest.mark.gl
def test_render_cli_paged_terrain_equals_unpaged(
    gl: object, served: tuple[Server, str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    """--scene terrain --gpu-budget below the finest level's prefix, from the server: one
    frame line, converged, the same PNG bytes as the unpaged terrain of the local file."""
    pytest.importorskip("pyrender")
    _, url, path = served
    paged, flat = tmp_path / "paged.png", tmp_path / "flat.png"
    args = ["--scene", "terrain", "--level", "9", "--width", "160", "--height", "120"]
    args += ["--camera", "0.0,-0.25,0.3,0.0,0.0,0.0"]  # a close-up: half the pages
    env = pytest.MonkeyPatch()
    env.setenv("WAVETEX_CACHE_DIR", str(tmp_path / "cache"))
    try:
        assert main(["render", url, "-o", str(paged), "--gpu-budget", "0.75", *args]) == 0
        out = capsys.readouterr().out
        assert out.startswith("frame 0: level 9/9, ") and " converged, fetched " in out, out
        assert "paged" in out
        assert main(["render", str(path), "-o", str(flat), *args]) == 0
        assert "frame 0" not in capsys.readouterr().out
        assert paged.read_bytes() == flat.read_bytes()
    finally:
        env.undo()
