"""Service benchmark: ``wavetex serve`` against nginx on loopback, side by side in one run.

1. **Range GETs.** A dataset is uploaded and encoded; the blobs of its container are also
   written as plain files that nginx (Debian's package: sendfile on, one worker per core)
   serves. wrk (Debian's package) sends ``Range`` requests of 64 KiB at random 64 KiB-aligned
   offsets of the largest blob over C keep-alive connections for D seconds, alternating
   between the two servers for R rounds; reported: requests/s and MiB/s (median of the
   rounds), latency p50 / p99 (of the median round), non-2xx answers.
2. **Streamed upload.** A 1 GiB raw volume (uint8, 1024^3) is uploaded with a streaming
   client while the server process's RSS is sampled from /proc every 20 ms (the encoder
   runs in its own process, reported apart); then the job is followed to its end.
3. **Compressed transfer.** The bytes on the wire for every blob of the dataset, whole,
   with ``Accept-Encoding: zstd`` and ``gzip`` against identity.

    .venv/bin/python -m wavetex.bench.service [--data ../shared/data] [--seconds 10]
        [--rounds 3] [--connections 16] [--no-upload] [--out benchmarks/results]

Needs nginx and wrk on PATH (``apt-get install nginx-light wrk``). Writes service.md and
service.json.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from wavetex.bench import probe
from wavetex.bench.datasets import DEFAULT_DATA
from wavetex.bench.harness import RESULTS, write_results
from wavetex.client.api import LocalServer

CHUNK = 64 * 1024
NGINX_CONF = """
worker_processes auto;
pid {dir}/nginx.pid;
error_log {dir}/error.log;
events {{ worker_connections 1024; }}
http {{
    access_log off;
    sendfile on;
    tcp_nopush on;
    keepalive_requests 1000000;
    default_type application/octet-stream;
    proxy_cache_path {dir}/cache keys_zone=wavetex:10m max_size=2g use_temp_path=off;
    server {{
        listen 127.0.0.1:{port};
        root {root};
    }}
    server {{
        listen 127.0.0.1:{proxy_port};
        location / {{
            proxy_pass {upstream};
            proxy_http_version 1.1;
            proxy_set_header Connection "";
            proxy_set_header Accept-Encoding "";  # one variant, identity: ranges from it
            proxy_ignore_headers Vary;
            proxy_cache wavetex;
            add_header X-Cache $upstream_cache_status;
            tcp_nopush off;  # with it, ranges of cached files stall on delayed ACKs (40 ms)
        }}
    }}
}}
"""
# The ceiling of the Python side: a minimal ASGI app on the same uvicorn (uvloop,
# httptools) answering the same Range requests from memory with the same headers.
CEILING_APP = """
import os
data = open(os.environ["BLOB"], "rb").read()
HEADERS = [(b"etag", b'"' + b"0" * 64 + b'"'),
           (b"cache-control", b"public, max-age=31536000, immutable"),
           (b"accept-ranges", b"bytes"), (b"vary", b"Accept-Encoding"),
           (b"content-type", b"application/octet-stream")]
async def app(scope, receive, send):
    if scope["type"] != "http":
        return
    spec = dict(scope["headers"])[b"range"].decode()[6:]
    a, b = (int(v) for v in spec.split("-"))
    head = [(b"content-length", str(b + 1 - a).encode()),
            (b"content-range", f"bytes {a}-{b}/{len(data)}".encode())]
    await send({"type": "http.response.start", "status": 206, "headers": HEADERS + head})
    await send({"type": "http.response.body", "body": data[a : b + 1]})
"""
SERVERS = {
    "wavetex": "wavetex serve (fast read path, uvicorn with uvloop + httptools, 1 process)",
    "nginx": "nginx serving the same bytes as static files (sendfile, 2 workers)",
    "ceiling": "a minimal ASGI app on the same uvicorn, answering from memory (context)",
    "nginx cache + wavetex": "nginx proxy_cache in front of wavetex serve (the CDN path)",
}
WRK_SCRIPT = """
local size, chunk, path = {size}, {chunk}, "{path}"
local blocks = math.floor(size / chunk)
local threads = 0
setup = function(thread) threads = threads + 1; thread:set("seed", threads) end
init = function(args) math.randomseed(os.time() * 100 + seed) end
request = function()
  local offset = math.random(0, blocks - 1) * chunk
  local range = "bytes=" .. offset .. "-" .. (offset + chunk - 1)
  return wrk.format("GET", path, {{["Range"] = range}})
end
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from /proc: the encoder runs under the fork server)."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parents[int(stat.parent.name)] = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
    out, frontier = [], [pid]
    while frontier:
        kids = [p for p, parent in parents.items() if parent in frontier]
        out += kids
        frontier = kids
    return out


class Sampler(threading.Thread):
    """Peak RSS of ``pid`` (and, apart, of all its descendants together) every
    ``interval`` seconds."""

    def __init__(self, pid: int, interval: float = 0.05) -> None:
        super().__init__(daemon=True)
        self.pid, self.interval = pid, interval
        self.peak = self.children_peak = 0.0
        self.stop_event = threading.Event()

    def run(self) -> None:
        while not self.stop_event.is_set():
            try:
                self.peak = max(self.peak, rss_mib(self.pid))
                kids = sum(rss_mib(c) for c in descendants(self.pid))
                self.children_peak = max(self.children_peak, kids)
            except OSError:
                pass
            time.sleep(self.interval)

    def stop(self) -> None:
        self.stop_event.set()
        self.join()


def start_nginx(work: Path, root: Path, upstream: str) -> tuple[subprocess.Popen[bytes], str, str]:
    port, proxy_port = free_port(), free_port()
    conf = work / "nginx.conf"
    conf.write_text(
        NGINX_CONF.format(dir=work, port=port, root=root, proxy_port=proxy_port, upstream=upstream)
    )
    process = subprocess.Popen(["nginx", "-c", str(conf), "-g", "daemon off;"])
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            httpx.get(url, timeout=1)
            return process, url, f"http://127.0.0.1:{proxy_port}"
        except httpx.TransportError:
            time.sleep(0.1)
    process.kill()
    raise RuntimeError("nginx did not start")


def stop(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def _found(pattern: str, text: str, flags: int = 0) -> re.Match[str]:
    """The match of ``pattern`` in wrk's output; RuntimeError (with the output) if none."""
    found = re.search(pattern, text, flags)
    if found is None:
        raise RuntimeError(f"wrk's output has no {pattern!r}:\n{text}")
    return found


def wrk(url: str, path: str, size: int, seconds: float, connections: int, work: Path) -> dict:
    script = work / "range.lua"
    script.write_text(WRK_SCRIPT.format(size=size, chunk=CHUNK, path=path))
    cmd = ["wrk", "-t2", f"-c{connections}", f"-d{round(seconds)}s", "--latency", "-s", str(script)]
    out = subprocess.run([*cmd, url], capture_output=True, text=True, check=True).stdout
    rps = float(_found(r"Requests/sec:\s+([\d.]+)", out)[1])
    transfer = _found(r"Transfer/sec:\s+([\d.]+)([KMG]B)", out)
    scale = {"KB": 1 / 1024, "MB": 1.0, "GB": 1024.0}[transfer[2]]
    non2xx = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", out)
    errors = re.search(r"Socket errors:.*", out)

    def latency(q: str) -> float:
        found = _found(rf"^\s+{q}%\s+([\d.]+)(us|ms|s)", out, re.M)
        value, unit = float(found[1]), found[2]
        return value * {"us": 1e-3, "ms": 1.0, "s": 1e3}[unit]

    return {
        "requests_per_second": rps,
        "mib_per_second": float(transfer[1]) * scale,
        "p50_ms": latency("50"),
        "p99_ms": latency("99"),
        "non_2xx": int(non2xx[1]) if non2xx else 0,
        "socket_errors": errors[0] if errors else "",
    }


def upload_and_wait(url: str, path: Path, params: dict[str, Any]) -> dict[str, Any]:
    def chunks() -> Any:
        with open(path, "rb") as f:
            while block := f.read(1 << 20):
                yield block

    headers = {"Content-Length": str(path.stat().st_size)}
    with httpx.Client(base_url=url, timeout=600) as http:
        started = time.perf_counter()
        r = http.post("/v1/datasets", params=params, content=chunks(), headers=headers)
        uploaded = time.perf_counter() - started
        r.raise_for_status()
        job = r.json()
        while job["state"] not in ("done", "failed"):
            time.sleep(0.2)
            job = http.get(f"/v1/jobs/{job['id']}").json()
    return {"job": job, "upload_seconds": uploaded, "total_seconds": time.perf_counter() - started}


def dataset_source(data: Path, work: Path) -> tuple[Path, dict[str, Any], str]:
    photo = data / "aerial" / "IMG_2168.JPG"
    if photo.exists():
        return photo, {"target_ratio": 3, "quant": "u8"}, f"{photo.name} at ratio 3, u8"
    rng = np.random.default_rng(0)
    field = np.cumsum(np.cumsum(rng.standard_normal((2048, 2048)), 0), 1)
    image = ((field - field.min()) / np.ptp(field) * 255).astype(np.uint8)
    path = work / "synthetic.npy"
    np.save(path, image)
    return path, {"target_ratio": 3, "quant": "u8"}, "synthetic 2048^2 at ratio 3, u8"


def compression(url: str, dataset: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    with httpx.Client(timeout=60) as http:
        for name, link in dataset["links"]["blobs"].items():
            row: dict[str, Any] = {"blob": name}
            for coding in ("identity", "zstd", "gzip"):
                started = time.perf_counter()
                r = http.get(f"{url}{link}", headers={"Accept-Encoding": coding})
                r.raise_for_status()
                row[coding] = r.num_bytes_downloaded
                row[f"{coding}_seconds"] = time.perf_counter() - started
            rows.append(row)
    return rows


def tool_versions() -> str:
    """nginx's, wrk's, uvicorn's and FastAPI's versions, in one line."""
    nginx = subprocess.run(["nginx", "-v"], capture_output=True, text=True).stderr.strip()
    wrk_v = subprocess.run(["wrk", "-v"], capture_output=True, text=True).stdout.split("\n")[0]
    packages = probe.versions(("uvicorn", "fastapi"))
    return f"{nginx}; {wrk_v.strip()}; uvicorn {packages['uvicorn']}; fastapi {packages['fastapi']}"


def report(result: dict[str, Any]) -> str:
    lines = [
        "# wavetex service benchmark",
        "",
        f"Machine: {result['machine']}. Date: {result['date']}. Commit: {result['commit']}.",
        f"Versions: {result['versions']}.",
        f"Regenerate: `{result['command']}`. Wall time: {result['wall_seconds']:.0f} s. "
        f"Load average at start / end: {result['load_start']} / {result['load_end']}.",
        "",
        "## Range GETs of 64 KiB (random aligned offsets), loopback",
        "",
        f"Dataset: {result['dataset']}; blob `{result['blob']}`, {result['blob_bytes']} bytes. "
        f"wrk -t2 -c{result['connections']}, {result['seconds']} s per round, "
        f"{result['rounds']} rounds alternating; the load generator shares the 2 cores.",
        "",
        "| server | req/s (median) | MiB/s | p50 ms | p99 ms | non-2xx | rounds req/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in result["ranges"]:
        rounds = result["ranges"][name]
        rps = [r["requests_per_second"] for r in rounds]
        mid = sorted(rounds, key=lambda r: r["requests_per_second"])[len(rounds) // 2]
        lines.append(
            f"| {name} | {statistics.median(rps):.0f} | {mid['mib_per_second']:.1f} | "
            f"{mid['p50_ms']:.2f} | {mid['p99_ms']:.2f} | "
            f"{sum(r['non_2xx'] for r in rounds)} | {', '.join(f'{v:.0f}' for v in rps)} |"
        )
    ratio = result["ranges_ratio"]
    verdict = "met" if ratio >= 0.5 else "MISSED"
    lines += ["", f"wavetex / nginx requests per second: {ratio:.3f} (target >= 0.5: {verdict})."]
    lines += [""] + [f"- {name}: {text}" for name, text in result["servers"].items()]
    if "upload" in result:
        u = result["upload"]
        lines += [
            "",
            "## Streamed upload of 1 GiB",
            "",
            f"{u['bytes']} bytes (raw uint8 volume {u['shape']}), streamed in 1 MiB chunks.",
            "",
            "| measure | value |",
            "|---|---|",
            f"| server RSS before | {u['rss_before_mib']:.0f} MiB |",
            f"| server peak RSS during upload and encode | {u['rss_peak_mib']:.0f} MiB |",
            f"| server RSS growth | {u['rss_peak_mib'] - u['rss_before_mib']:.0f} MiB |",
            f"| encoder side peak RSS (fork server + encoder) | {u['worker_peak_mib']:.0f} MiB |",
            f"| upload seconds | {u['upload_seconds']:.1f} ({u['upload_mib_s']:.0f} MiB/s) |",
            f"| upload + encode seconds | {u['total_seconds']:.1f} |",
            f"| job | {u['state']}; ratio {u['ratio']}, PSNR {u['psnr']} |",
        ]
    lines += [
        "",
        "## Compressed transfer of whole blobs",
        "",
        "| blob | identity bytes | zstd bytes | zstd ratio | gzip bytes | gzip ratio |",
        "|---|---|---|---|---|---|",
    ]
    total = {"identity": 0, "zstd": 0, "gzip": 0}
    for row in result["compression"]:
        for k in total:
            total[k] += row[k]
        lines.append(
            f"| {row['blob']} | {row['identity']} | {row['zstd']} | "
            f"{row['identity'] / row['zstd']:.2f} | {row['gzip']} | "
            f"{row['identity'] / row['gzip']:.2f} |"
        )
    lines.append(
        f"| all | {total['identity']} | {total['zstd']} | {total['identity'] / total['zstd']:.2f}"
        f" | {total['gzip']} | {total['identity'] / total['gzip']:.2f} |"
    )
    return "\n".join(lines) + "\n"


def publish_blobs(url: str, dataset_id: str, blobs: dict[str, Any], work: Path) -> Path:
    """The dataset's blobs, as the server answers them, as plain files for nginx."""
    files = work / "www"
    files.mkdir()
    for name in blobs:
        (files / name).write_bytes(
            httpx.get(
                f"{url}/v1/datasets/{dataset_id}/blobs/{name}",
                headers={"Accept-Encoding": "identity"},
            ).content
        )
    for path in (work, files, *files.iterdir()):  # nginx's workers run as www-data
        path.chmod(0o755)
    return files


def start_ceiling(work: Path, blob: Path) -> tuple[subprocess.Popen[bytes], str]:
    """The ceiling app (``CEILING_APP``) on uvicorn, answering from ``blob``: (process, URL)."""
    (work / "ceiling.py").write_text(CEILING_APP)
    port = free_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "ceiling:app", "--app-dir", str(work),
         "--port", str(port), "--log-level", "warning", "--no-access-log"],
        env={**os.environ, "BLOB": str(blob)},
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 20
    while True:
        try:
            httpx.get(url, headers={"Range": "bytes=0-1"}, timeout=1)
            return process, url
        except httpx.TransportError:
            if time.monotonic() > deadline:
                stop(process)
                raise RuntimeError("the ceiling app did not start") from None
            time.sleep(0.1)


def check_answers(paths: dict[str, tuple[str, str]]) -> None:
    """Fill nginx's cache (a miss answers 200), then every server answers the same range."""
    base, path = paths["nginx cache + wavetex"]
    assert httpx.get(f"{base}{path}").status_code == 200
    for name, (base, path) in paths.items():
        r = httpx.get(f"{base}{path}", headers={"Range": f"bytes={CHUNK}-{2 * CHUNK - 1}"})
        assert r.status_code == 206 and len(r.content) == CHUNK, (name, r.status_code)


def compare_ranges(url: str, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    """Parts 1 and 3: a dataset uploaded to ``url``, its largest blob read in ranges from
    every server of ``SERVERS`` for ``args.rounds`` alternating rounds; every blob's bytes
    on the wire per coding."""
    source, params, label = dataset_source(args.data, work)
    done = upload_and_wait(url, source, {**params, "filename": source.name})
    if done["job"]["state"] != "done":
        raise RuntimeError(f"encode failed: {done['job']}")
    dataset_id = done["job"]["dataset_id"]
    info = httpx.get(f"{url}/v1/datasets/{dataset_id}").json()
    blobs = info["manifest"]["blobs"]
    blob = max(blobs, key=lambda n: blobs[n]["nbytes"])
    size = blobs[blob]["nbytes"]
    files = publish_blobs(url, dataset_id, blobs, work)
    processes: list[subprocess.Popen[bytes]] = []
    try:
        nginx, nginx_url, proxy_url = start_nginx(work, files, url)
        processes.append(nginx)
        ceiling, ceiling_url = start_ceiling(work, files / blob)
        processes.append(ceiling)
        blob_path = f"/v1/datasets/{dataset_id}/blobs/{blob}"
        paths = {
            "wavetex": (url, blob_path),
            "nginx": (nginx_url, f"/{blob}"),
            "ceiling": (ceiling_url, "/"),
            "nginx cache + wavetex": (proxy_url, blob_path),
        }
        check_answers(paths)
        ranges: dict[str, list[dict[str, Any]]] = {name: [] for name in paths}
        for _ in range(args.rounds):
            for name, (base, path) in paths.items():
                ranges[name].append(wrk(base, path, size, args.seconds, args.connections, work))
                print(name, ranges[name][-1], flush=True)
    finally:
        for process in processes:
            stop(process)
    medians = {
        n: statistics.median(r["requests_per_second"] for r in rs) for n, rs in ranges.items()
    }
    return {
        "dataset": label,
        "blob": blob,
        "blob_bytes": size,
        "servers": SERVERS,
        "ranges": ranges,
        "ranges_ratio": medians["wavetex"] / medians["nginx"],
        "compression": compression(url, info),
    }


def streamed_upload(server: LocalServer, work: Path) -> dict[str, Any]:
    """Part 2: a 1 GiB raw volume streamed to ``server`` while its RSS is sampled."""
    volume = work / "volume.raw"
    with open(volume, "wb") as f:
        rng = np.random.default_rng(1)
        base = np.linspace(0, 200, 1024, dtype=np.float32)
        for z in range(1024):  # a smooth ramp with noise: 1 MiB per slice
            plane = base[None, :] + base[:, None] * 0.2 + z * 0.05
            noise = rng.integers(0, 8, (1024, 1024))
            f.write(np.clip(plane + noise, 0, 255).astype(np.uint8).tobytes())
    assert server.process is not None
    sampler = Sampler(server.process.pid)
    before = rss_mib(server.process.pid)
    sampler.start()
    params = {"filename": "volume.raw", "kind": "volume", "shape": "1024,1024,1024",
              "dtype": "uint8", "target_ratio": 6}  # fmt: skip
    up = upload_and_wait(server.url, volume, params)
    sampler.stop()
    job = up["job"]
    stats = {}
    if job["state"] == "done":
        stats = httpx.get(f"{server.url}/v1/datasets/{job['dataset_id']}").json()["stats"]
    return {
        "bytes": volume.stat().st_size,
        "shape": "1024^3",
        "rss_before_mib": before,
        "rss_peak_mib": sampler.peak,
        "worker_peak_mib": sampler.children_peak,
        "upload_seconds": up["upload_seconds"],
        "upload_mib_s": volume.stat().st_size / 2**20 / up["upload_seconds"],
        "total_seconds": up["total_seconds"],
        "state": job["state"] if job["state"] == "done" else f"failed: {job['error']}",
        "ratio": f"{stats.get('ratio', float('nan')):.2f}",
        "psnr": f"{stats.get('psnr', float('nan')):.2f}",
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--seconds", type=int, default=10)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--connections", type=int, default=16)
    p.add_argument("--no-upload", action="store_true", help="skip the 1 GiB upload")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    for tool in ("nginx", "wrk"):
        if shutil.which(tool) is None:
            print(f"wavetex.bench.service needs {tool}: apt-get install nginx-light wrk",
                  file=sys.stderr)  # fmt: skip
            return 2
    started = time.perf_counter()
    given = argv if argv is not None else sys.argv[1:]
    result: dict[str, Any] = {
        "machine": probe.machine(),
        "versions": tool_versions(),
        "date": datetime.now().strftime("%Y-%m-%d %H:%M"),
        "commit": probe.commit(),
        "command": " ".join([".venv/bin/python -m wavetex.bench.service", *given]),
        "load_start": probe.load_average(),
        "seconds": args.seconds,
        "rounds": args.rounds,
        "connections": args.connections,
    }
    with tempfile.TemporaryDirectory(prefix="wavetex-service-") as tmp:
        work = Path(tmp)
        server = LocalServer(work / "data", work / "serve.log", max_upload_bytes=str(2 << 30),
                             access_log="false", max_samples=str(1 << 31)).start()  # fmt: skip
        try:
            result.update(compare_ranges(server.url, args, work))
            if not args.no_upload:
                result["upload"] = streamed_upload(server, work)
                print(result["upload"], flush=True)
        finally:
            server.stop()
    result["wall_seconds"] = time.perf_counter() - started
    result["load_end"] = probe.load_average()
    write_results(args.out, "service", result, report(result))
    print(report(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
