"""``wavetex demo``: the whole path on this machine, from raw files to rendered frames.

1. starts ``wavetex serve`` on a free loopback port with a fresh data directory
   (``OUT/server``);
2. uploads the samples (:func:`wavetex.encoder.demo.samples`): files as they are,
   in-memory samples as ``.npy``; the analytic BRDF is encoded here and uploaded as a
   ``.wct`` (a plain array cannot carry its axis convention);
3. follows the jobs and prints each dataset (shape, ratio, PSNR, seconds);
4. renders from the server, fetching only what each view needs: the photo whole and a
   close-up (quad), the photo on a DEM (terrain), the volume, the BRDF; PNGs in ``OUT/``;
5. stops the server.

``--quick``: the samples every machine has (no ``../shared/data``) and small frames.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from wavetex.client.api import LocalServer, http_client, request_json, wait_for
from wavetex.encoder.cli import CommandParser, run_command
from wavetex.encoder.demo import DEFAULT_SHARED, Sample, samples
from wavetex.encoder.encoding import EncodeOptions, encode_dataset
from wavetex.encoder.errors import InputError


def _upload_file(sample: Sample, folder: Path) -> tuple[Path, dict[str, Any]]:
    """The file to upload for ``sample`` and its query parameters."""
    params: dict[str, Any] = {"target_psnr": 40}
    if sample.path is not None:
        return sample.path, params
    ds = sample.load()
    if ds.kind == "brdf":  # encoded here: the manifest carries the BRDF convention
        path = folder / f"{ds.name.replace(':', '-')}.wct"
        encode_dataset(ds, EncodeOptions(target_psnr=40)).write(str(path))
        return path, {}
    path = folder / f"{ds.name.replace(':', '-')}.npy"
    np.save(path, ds.data)
    return path, {**params, "kind": ds.kind, "channels_last": "true"}


def demo_main(argv: Sequence[str]) -> int:
    p = CommandParser(
        prog="wavetex demo",
        description="The whole path on this machine: serve, upload and encode the samples,"
        " then render them from the server (frames and server data in --out).",
    )
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="frames, server data")
    p.add_argument("--data", type=Path, default=DEFAULT_SHARED, help="shared data folder")
    p.add_argument("--quick", action="store_true", help="built-in samples, small frames")
    args = p.parse_args(argv)

    def body() -> int:
        from wavetex.client.cli import render_main

        shared = None if args.quick else args.data
        out = args.out
        shutil.rmtree(out / "server", ignore_errors=True)
        (out / "uploads").mkdir(parents=True, exist_ok=True)
        width, height = (320, 240) if args.quick else (640, 480)
        os.environ.setdefault("WAVETEX_CACHE_DIR", str(out / "cache"))
        with LocalServer(out / "server", out / "server.log").start() as server:
            print(f"wavetex serve on {server.url} (data in {out / 'server'})\n")
            jobs = []
            with http_client(server.url) as http:
                for sample in samples(shared):
                    path, params = _upload_file(sample, out / "uploads")
                    params["filename"] = path.name
                    with open(path, "rb") as f:
                        job = request_json(http, "POST", "/v1/datasets", params=params, content=f)
                    jobs.append((sample, job, time.perf_counter()))
                header = f"{'dataset':46} {'shape':>16} {'ratio':>7} {'PSNR dB':>8} {'s':>6}"
                print(header + "\n" + "-" * len(header))
                urls: dict[str, str] = {}
                for sample, job, _ in jobs:
                    job = wait_for(http, job, quiet=True)
                    if job["state"] != "done":
                        raise InputError(f"{sample.label}: encoding failed: {job['error']}")
                    info = request_json(http, "GET", f"/v1/datasets/{job['dataset_id']}")
                    s, m = info["stats"], info["manifest"]
                    shape = "x".join(map(str, [*m["shape"], m["channels"]]))
                    psnr = "exact" if s["psnr"] is None else f"{s['psnr']:.2f}"
                    seconds = job["updated"] - job["created"]
                    print(
                        f"{sample.label[:46]:46} {shape:>16} {s['ratio']:7.2f} {psnr:>8}"
                        f" {seconds:6.2f}"
                    )
                    urls[sample.role] = f"{server.url}/v1/datasets/{info['id']}"
            print()
            size = ["--width", str(width), "--height", str(height), "--frames", "3"]
            renders = [
                ("photo-overview", urls["photo"], ["--scene", "quad", *size]),
                ("photo-closeup", urls["photo"], ["--region", "0.4,0.45,0.6,0.6", *size]),
                ("terrain", urls["photo"], ["--scene", "terrain", *size]),
                ("volume", urls["volume"], ["--scene", "volume", *size]),
                ("brdf", urls["brdf"], ["--scene", "brdf", *size]),
            ]
            for name, url, extra in renders:
                if render_main([url, "-o", str(out / f"{name}.png"), *extra]) != 0:
                    raise InputError(f"rendering {name} from {url} failed")
        print(f"\nframes in {out}/; server stopped (its data stays in {out / 'server'})")
        return 0

    return run_command(body)
