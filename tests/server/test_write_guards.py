"""Guards on writes against a real server: cross-site and rebound requests in the no-token
loopback mode (audit D12)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.server.conftest import TOKEN, Server, npy_bytes, start_server

BODY = npy_bytes(np.eye(4, dtype=np.float32))


def _post(server: Server, headers: dict[str, str], token: str | None = None) -> tuple[int, str]:
    with server.client(token) as c:
        r = c.post(
            "/v1/datasets",
            params={"filename": "eye.npy"},
            content=BODY,
            headers={"Content-Type": "text/plain", **headers},
        )
        return r.status_code, r.json()["error"]["type"] if r.status_code >= 400 else ""


@pytest.mark.parametrize(
    "headers",
    [
        {"Origin": "https://evil.example"},
        {"Origin": "null"},
        {"Origin": "http://127.0.0.1:1"},  # another local service's page
        {"Origin": "http://127.0.0.1.evil.example:{port}"},
        {"Host": "attacker.example"},  # DNS rebinding: a foreign name resolved to loopback
        {"Host": "attacker.example:{port}"},
        {"Host": "127.0.0.1:{port}", "Origin": "http://attacker.example:{port}"},
    ],
)
def test_cross_site_and_rebound_writes_are_refused_without_token(
    server: Server, headers: dict[str, str]
):
    headers = {k: v.format(port=server.port) for k, v in headers.items()}
    assert _post(server, headers) == (403, "WritesDisabled")
    with server.client() as c:
        r = c.delete("/v1/datasets/" + "0" * 32, headers=headers)
        assert r.status_code == 403 and r.json()["error"]["type"] == "WritesDisabled"


@pytest.mark.parametrize(
    "headers",
    [
        {},
        {"Origin": "http://127.0.0.1:{port}"},
        {"Origin": "http://localhost:{port}", "Host": "localhost:{port}"},
        {"Host": "127.0.0.7:{port}"},
        {"Host": "[::1]:{port}", "Origin": "http://[::1]:{port}"},
    ],
)
def test_loopback_writes_are_accepted_without_token(server: Server, headers: dict[str, str]):
    headers = {k: v.format(port=server.port) for k, v in headers.items()}
    assert _post(server, headers) == (202, "")


def test_with_a_token_a_foreign_origin_still_needs_the_token(tmp_path: Path):
    server = start_server(tmp_path / "data", token=TOKEN)
    try:
        foreign = {"Origin": "https://evil.example"}
        assert _post(server, foreign) == (401, "Unauthorized")
        assert _post(server, foreign, TOKEN) == (202, "")
    finally:
        server.stop()
