"""``wavetex upload`` and ``wavetex ls``: the service's API from the command line.

    wavetex upload FILE [--server URL] [--no-wait] [encode options]
    wavetex ls [--server URL] [--limit N] [--offset K]

The server is ``--server``, else ``$WAVETEX_SERVER``, else ``http://127.0.0.1:8000``; the
bearer token for writes is ``$WAVETEX_TOKEN`` when set. ``upload`` streams the file (a
progress bar on a terminal), then follows the job to its end (``--no-wait``: prints the
job and returns) and prints the dataset URL, which ``wavetex render`` takes as its input.
The encode options are those of ``wavetex encode`` (query parameters of
``POST /v1/datasets``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from wavetex.encoder.cli import run_command
from wavetex.encoder.errors import InputError

DEFAULT_SERVER = "http://127.0.0.1:8000"
CHUNK = 1 << 20
POLL = 0.2  # seconds between job polls
ENCODE_OPTIONS = (
    ("kind", str),
    ("threshold", float),
    ("target_ratio", float),
    ("target_psnr", float),
    ("quant", str),
    ("base_levels", str),
    ("max_width", int),
    ("nonfinite", float),
    ("shape", str),
    ("dtype", str),
    ("material", str),
)


class LocalServer:
    """``wavetex serve`` in a child process on a free 127.0.0.1 port (``url``), with the
    data directory ``data`` and ``settings`` as ``WAVETEX_*`` variables (none inherited);
    output to ``log``. :meth:`start` waits until it answers; a context manager stops it."""

    def __init__(self, data: Path, log: Path | None = None, **settings: str) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = int(s.getsockname()[1])
        self.url, self.data = f"http://127.0.0.1:{self.port}", Path(data)
        self.log = log or self.data.with_name(f"{self.data.name}-{self.port}.log")
        self.settings = settings
        self.process: subprocess.Popen[bytes] | None = None

    def start(self, timeout: float = 60.0) -> LocalServer:
        import httpx

        env = {k: v for k, v in os.environ.items() if not k.startswith("WAVETEX_")}
        env.update({f"WAVETEX_{k.upper()}": str(v) for k, v in self.settings.items()})
        cmd = [sys.executable, "-m", "wavetex.server", "--data", str(self.data)]
        cmd += ["--host", "127.0.0.1", "--port", str(self.port)]
        with open(self.log, "wb") as out:
            self.process = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise InputError(
                    f"wavetex serve exited ({self.process.returncode}): {self._tail()}"
                )
            try:
                if httpx.get(f"{self.url}/v1/health", timeout=1).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        self.stop(signal.SIGKILL)
        raise InputError(f"wavetex serve did not answer in {timeout:.0f} s: {self._tail()}")

    def _tail(self) -> str:
        return " | ".join(self.log.read_text(errors="replace").strip().splitlines()[-5:])

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(sig)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    def __enter__(self) -> LocalServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def server_url(given: str | None) -> str:
    return (given or os.environ.get("WAVETEX_SERVER") or DEFAULT_SERVER).rstrip("/")


def _client(base: str) -> Any:
    try:
        import httpx
    except ImportError:
        raise InputError(
            "this command needs the remote extra: pip install 'wavetex[remote]'"
        ) from None
    token = os.environ.get("WAVETEX_TOKEN")
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=base, headers=headers, timeout=60.0)


def _check(response: Any) -> dict[str, Any]:
    """The JSON answer, or the server's error message as an :class:`InputError`."""
    try:
        body = response.json()
    except ValueError:
        body = None
    if response.status_code >= 400:
        message = response.reason_phrase
        if isinstance(body, dict) and isinstance(body.get("error"), dict):
            message = body["error"].get("message", message)
        raise InputError(f"{response.request.url}: HTTP {response.status_code}: {message}")
    if not isinstance(body, dict):
        raise InputError(f"{response.request.url}: the answer is not a JSON object")
    return body


def _request(http: Any, method: str, url: str, **kwargs: Any) -> dict[str, Any]:
    import httpx

    try:
        return _check(http.request(method, url, **kwargs))
    except httpx.TransportError as exc:
        raise InputError(f"{http.base_url}: cannot reach the server ({exc})") from None


def _chunks(path: Path, bar: Any) -> Iterator[bytes]:
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            bar.update(len(chunk))
            yield chunk


def wait_for(http: Any, job: dict[str, Any], quiet: bool = False) -> dict[str, Any]:
    """Poll ``job`` until it is done or failed; a progress bar on a terminal."""
    from tqdm import tqdm

    with tqdm(total=100, unit="%", desc="encode", disable=quiet or None) as bar:  # None: tty
        while job["state"] not in ("done", "failed"):
            time.sleep(POLL)
            job = _request(http, "GET", f"/v1/jobs/{job['id']}")
            bar.set_postfix_str(job["stage"])
            bar.update(round(100 * job["progress"]) - bar.n)
    return job


def upload_main(argv: Sequence[str]) -> int:
    """``wavetex upload FILE [--server URL] [--no-wait] [encode options]``."""
    p = argparse.ArgumentParser(prog="wavetex upload", description="Upload and encode a file")
    p.add_argument("input", type=Path)
    p.add_argument("--server", help=f"default $WAVETEX_SERVER or {DEFAULT_SERVER}")
    p.add_argument("--no-wait", action="store_true", help="print the job and return")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--lossless", action="store_true")
    p.add_argument("--channels-last", action="store_true")
    for name, kind in ENCODE_OPTIONS:
        p.add_argument(f"--{name.replace('_', '-')}", type=kind)
    args = p.parse_args(argv)

    def body() -> int:
        from tqdm import tqdm

        if not args.input.is_file():
            raise InputError(f"{args.input}: no such file")
        params: dict[str, Any] = {"filename": args.input.name}
        params.update({n: getattr(args, n) for n, _ in ENCODE_OPTIONS if getattr(args, n)})
        for flag in ("lossless", "channels_last"):
            if getattr(args, flag):
                params[flag] = "true"
        base = server_url(args.server)
        size = args.input.stat().st_size
        with _client(base) as http:
            with tqdm(
                total=size, unit="B", unit_scale=True, desc="upload", disable=args.quiet or None
            ) as bar:
                job = _request(
                    http,
                    "POST",
                    "/v1/datasets",
                    params=params,
                    content=_chunks(args.input, bar),
                    headers={
                        "Content-Length": str(size),
                        "Content-Type": "application/octet-stream",
                    },
                )
            if args.no_wait:
                print(json.dumps(job))
                return 0
            job = wait_for(http, job, args.quiet)
        if job["state"] == "failed":
            raise InputError(f"{args.input}: encoding failed: {job['error']}")
        print(f"{base}/v1/datasets/{job['dataset_id']}")
        return 0

    return run_command(body)


def ls_main(argv: Sequence[str]) -> int:
    """``wavetex ls [--server URL] [--limit N] [--offset K]``: one line per dataset."""
    p = argparse.ArgumentParser(prog="wavetex ls", description="List a server's datasets")
    p.add_argument("--server", help=f"default $WAVETEX_SERVER or {DEFAULT_SERVER}")
    p.add_argument("--limit", type=int, default=100)
    p.add_argument("--offset", type=int, default=0)
    args = p.parse_args(argv)

    def body() -> int:
        base = server_url(args.server)
        with _client(base) as http:
            page = _request(
                http, "GET", "/v1/datasets", params={"limit": args.limit, "offset": args.offset}
            )
        for item in page["items"]:
            m = item.get("manifest", {})
            shape = "x".join(str(s) for s in m.get("shape", []))
            stats = item.get("stats", {})
            print(
                f"{base}/v1/datasets/{item['id']}  {item['name']}  {item['kind']} {shape}"
                f"x{m.get('channels', '?')}  {item['file_bytes']} bytes"
                f"  ratio {stats.get('ratio', float('nan')):.2f}"
                f"  PSNR {stats.get('psnr', float('nan')):.2f} dB"
            )
        shown = len(page["items"])
        print(f"{shown} of {page['total']} datasets", file=sys.stderr)
        return 0

    return run_command(body)
