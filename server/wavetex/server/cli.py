"""``wavetex serve``: the texture service on uvicorn.

Settings come from ``WAVETEX_*`` environment variables (:mod:`wavetex.server.settings`);
``--data``, ``--host`` and ``--port`` override them. Exit status as for every wavetex
command: 0, 2 on a user error (one line on stderr), 130 interrupted.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from wavetex.encoder.cli import CommandParser, run_command
from wavetex.encoder.errors import InputError


def write_policy(host: str, has_token: bool, loopback: bool) -> str:
    """The line ``wavetex serve`` prints about who may write."""
    if has_token:
        return "writes need 'Authorization: Bearer $WAVETEX_TOKEN'"
    if loopback:
        return f"no WAVETEX_TOKEN: writes are open to every local user (bound to {host})"
    return f"no WAVETEX_TOKEN and bound to {host}: writes are refused (set WAVETEX_TOKEN)"


def serve_main(argv: Sequence[str]) -> int:
    """``wavetex serve [--data DIR] [--host 127.0.0.1] [--port 8000]``."""
    p = CommandParser(prog="wavetex serve", description="Serve .wct textures over HTTP")
    p.add_argument("--data", type=Path, help="data directory (default $WAVETEX_DATA_DIR)")
    p.add_argument("--host", help="address to bind (default $WAVETEX_HOST or 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (default $WAVETEX_PORT or 8000)")
    args = p.parse_args(argv)

    def body() -> int:
        try:
            import uvicorn
            from pydantic import ValidationError

            from wavetex.server.app import create_app, cross_origin_reads
            from wavetex.server.fastpath import fast_blobs
            from wavetex.server.settings import Settings
            from wavetex.server.timeouts import http_protocol
        except ImportError as exc:
            raise InputError(
                f"wavetex serve needs the server extra: pip install 'wavetex[server]' ({exc})"
            ) from None
        given = {"data_dir": args.data, "host": args.host, "port": args.port}
        try:
            settings = Settings(**{k: v for k, v in given.items() if v is not None})
        except ValidationError as exc:
            problems = "; ".join(
                f"WAVETEX_{'_'.join(map(str, e['loc'])).upper()}: {e['msg']}" for e in exc.errors()
            )
            raise InputError(f"bad settings: {problems}") from None
        policy = write_policy(settings.host, settings.token is not None, settings.loopback)
        print(f"wavetex serve: data in {settings.data_dir.resolve()}; {policy}", file=sys.stderr)
        app = create_app(settings)
        uvicorn.run(
            cross_origin_reads(fast_blobs(app, app.state.served), settings),
            host=settings.host,
            port=settings.port,
            access_log=settings.access_log,
            http=http_protocol(settings.header_timeout_s),
            timeout_keep_alive=settings.keep_alive_s,
            limit_concurrency=settings.max_connections,
        )
        return 0

    return run_command(body)
