"""``wavetex upload`` and ``wavetex ls``: the service's API from the command line.

    wavetex upload INPUT [--server URL] [--no-wait] [encode options]
    wavetex ls [--server URL] [--limit N] [--offset K] [--json]

The server is ``--server``, else ``$WAVETEX_SERVER``, else ``http://127.0.0.1:8000``; the
bearer token for writes is ``$WAVETEX_TOKEN`` when set. ``upload`` streams the file (a
progress bar on a terminal), then follows the job to its end (``--no-wait``: prints the
job and returns) and prints the dataset URL, which ``wavetex render`` takes as its input.
The input and the encode options are those of ``wavetex encode`` (one table,
:mod:`wavetex.encoder.options`, sent as the query parameters of ``POST /v1/datasets``):
``fits.zip#NAME`` uploads ``fits.zip`` with ``material=NAME``; a ``.wct`` is stored as it is.

:func:`http_client` and :func:`request_json` are the HTTP helpers other commands share.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import unicodedata
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from wavetex.encoder.cli import CommandParser, run_command
from wavetex.encoder.errors import InputError
from wavetex.encoder.options import add_encode_arguments, check_exclusive, query_params

DEFAULT_SERVER = "http://127.0.0.1:8000"
CHUNK = 1 << 20
POLL = 0.2  # seconds between job polls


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


def http_client(base: str) -> Any:
    """An ``httpx.Client`` for the server ``base``, with ``$WAVETEX_TOKEN`` as its bearer."""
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
        wait = response.headers.get("retry-after", "")
        if (
            response.status_code in (429, 503) and wait.isascii() and wait.isdigit()
        ):  # busy: say when to retry
            message = f"{message} (the server asks to retry after {int(wait)} s)"
        raise InputError(f"{response.request.url}: HTTP {response.status_code}: {message}")
    if not isinstance(body, dict):
        raise InputError(f"{response.request.url}: the answer is not a JSON object")
    return body


def request_json(http: Any, method: str, url: str, **kwargs: Any) -> dict[str, Any]:
    """Send a request; the JSON object answered, or the server's error as InputError."""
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
            job = request_json(http, "GET", f"/v1/jobs/{job['id']}")
            bar.set_postfix_str(job["stage"])
            bar.update(round(100 * job["progress"]) - bar.n)
    return job


def upload_input(text: str, material: str | None) -> tuple[Path, str | None]:
    """The file to send and the material for ``INPUT`` as ``wavetex encode`` reads it
    (``fits.zip#NAME``: ``fits.zip`` and ``NAME``)."""
    from wavetex.encoder.readers import split_material

    if text.startswith("analytic:"):
        raise InputError(f"{text}: an analytic BRDF has no file to upload; encode it here")
    path, named = split_material(text)
    if named is not None and material not in (None, named):
        raise InputError(f"{text}: material {material!r} contradicts the '#{named}' suffix")
    return Path(path), named or material


def upload_main(argv: Sequence[str]) -> int:
    """``wavetex upload INPUT [--server URL] [--no-wait] [encode options]``."""
    p = CommandParser(prog="wavetex upload", description="Upload a file and encode it there")
    p.add_argument(
        "input",
        help="a file as wavetex encode reads it (image, volume, .npy, raw, MERL .binary, BRDF"
        " zip[#NAME]), or a .wct, stored as it is",
    )
    p.add_argument("--server", help=f"default $WAVETEX_SERVER or {DEFAULT_SERVER}")
    p.add_argument("--no-wait", action="store_true", help="print the job and return")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_encode_arguments(p)
    args = p.parse_args(argv)

    def body() -> int:
        from tqdm import tqdm

        path, args.material = upload_input(args.input, args.material)
        check_exclusive(vars(args))
        if not path.is_file():
            raise InputError(f"{path}: no such file")
        params = {"filename": path.name, **query_params(args)}
        base = server_url(args.server)
        size = path.stat().st_size
        with http_client(base) as http:
            with tqdm(
                total=size, unit="B", unit_scale=True, desc="upload", disable=args.quiet or None
            ) as bar:
                job = request_json(
                    http,
                    "POST",
                    "/v1/datasets",
                    params=params,
                    content=_chunks(path, bar),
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


def ls_record(base: str, item: dict[str, Any]) -> dict[str, Any]:
    """One dataset of ``wavetex ls``: its URL, name, kind, shape, channels, bytes, ratio
    and PSNR (None where the server's answer lacks them)."""
    m = item.get("manifest") or item  # a list item carries shape and channels itself
    stats = item.get("stats") or {}
    return {
        "url": f"{base}/v1/datasets/{item['id']}",
        "name": item["name"],
        "kind": item["kind"],
        "shape": m.get("shape"),
        "channels": m.get("channels"),
        "file_bytes": item["file_bytes"],
        "ratio": stats.get("ratio"),
        "psnr": stats.get("psnr"),
    }


def printable(text: str) -> str:
    """``text`` safe to print on a terminal: control and format characters (escapes,
    newlines, bidi overrides) shown as Python escapes (``\\x1b``, ``\\n``, ``\\u202e``)."""
    return "".join(
        ch.encode("unicode_escape").decode("ascii")
        if unicodedata.category(ch) in ("Cc", "Cf", "Zl", "Zp")
        else ch
        for ch in text
    )


def _ls_line(r: dict[str, Any]) -> str:
    shape = "x".join(str(s) for s in r["shape"] or [])
    ratio = "?" if r["ratio"] is None else f"{r['ratio']:.2f}"
    psnr = "exact" if r["psnr"] is None and r["ratio"] is not None else r["psnr"]
    psnr = psnr if isinstance(psnr, str) else "?" if psnr is None else f"{psnr:.2f} dB"
    return printable(  # every field is the server's word
        f"{r['url']}  {r['name']}  {r['kind']} {shape}x{r['channels'] or '?'}"
        f"  {r['file_bytes']} bytes  ratio {ratio}  PSNR {psnr}"
    )


def ls_main(argv: Sequence[str]) -> int:
    """``wavetex ls [--server URL] [--limit N] [--offset K] [--json]``: one line per dataset."""
    p = CommandParser(prog="wavetex ls", description="List a server's datasets")
    p.add_argument("--server", help=f"default $WAVETEX_SERVER or {DEFAULT_SERVER}")
    p.add_argument("--limit", type=int, default=100, help="at most N datasets (default 100)")
    p.add_argument("--offset", type=int, default=0, help="skip the first K (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)

    def body() -> int:
        base = server_url(args.server)
        with http_client(base) as http:
            page = request_json(
                http, "GET", "/v1/datasets", params={"limit": args.limit, "offset": args.offset}
            )
        records = [ls_record(base, item) for item in page["items"]]
        if args.json:
            print(json.dumps({"items": records, "total": page["total"]}, indent=2))
            return 0
        for r in records:
            print(_ls_line(r))
        print(printable(f"{len(records)} of {page['total']} datasets"), file=sys.stderr)
        return 0

    return run_command(body)
