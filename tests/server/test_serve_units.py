"""The parts below the routes, in process: ranges, ETags, settings, the write policy."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from wavetex.server.blobs import etag_matches, parse_levels, parse_range
from wavetex.server.catalog import Catalog
from wavetex.server.cli import serve_main, write_policy
from wavetex.server.errors import STATUS, ParameterError, RangeNotSatisfiable, status_of
from wavetex.server.options import EncodeRequest, check_limits
from wavetex.server.settings import Settings
from wavetex.server.storage import LocalStore
from wavetex.server.uploads import safe_filename


@pytest.mark.parametrize(
    ("header", "span"),
    [
        (None, None),
        ("bytes=0-0", (0, 1)),
        ("bytes=2-", (2, 10)),
        ("bytes=-3", (7, 10)),
        ("bytes=-30", (0, 10)),
        ("bytes=4-400", (4, 10)),
        ("bytes = 1-2", (1, 3)),
        ("bytes=1-2,5-6", None),
        ("bytes=3-1", None),
        ("bytes=a-b", None),
        ("bits=1-2", None),
        ("bytes=-", None),
        ("bytes=\xb2-5", None),  # latin-1 superscript digits (isdigit, but not int)
        ("bytes=0-\xb9", None),
        ("bytes=-\xb3", None),
        ("bytes=" + "7" * 5000 + "-", None),  # beyond int()'s digit limit
        ("bytes=-" + "7" * 5000, None),
    ],
)
def test_parse_range(header, span):
    assert parse_range(header, 10) == span


@pytest.mark.parametrize("text", ["\u00b2", "\u0663", "9" * 5000, "-1", "65", " 1", "1e2", ""])
def test_parse_levels_takes_ascii_digits_up_to_64_only(text):
    with pytest.raises(ParameterError):
        parse_levels(text)
    assert parse_levels("0") == 0 and parse_levels("64") == 64 and parse_levels("007") == 7


@pytest.mark.parametrize("header", ["bytes=10-", "bytes=11-20", "bytes=-0"])
def test_unsatisfiable_ranges(header):
    with pytest.raises(RangeNotSatisfiable) as info:
        parse_range(header, 10)
    assert info.value.size == 10 and status_of(info.value) == 416


def test_etag_matching():
    assert etag_matches('"a"', '"a"') and etag_matches('W/"a", "b"', '"a"')
    assert etag_matches("*", '"a"') and not etag_matches('"b"', '"a"')
    assert not etag_matches(None, '"a"')


def test_every_error_class_maps_to_its_own_status_and_builtin():
    codes = [code for _, code in STATUS]
    assert all(400 <= c < 600 for c in codes)
    assert status_of(KeyError("plain")) == 500  # only our errors are client errors


def test_safe_filename():
    assert safe_filename("../../a b/c?.png") == "c_.png"
    assert safe_filename("..") == "upload" and safe_filename(None) == "upload"
    assert safe_filename("C:\\x\\scan.nii.gz") == "scan.nii.gz"


def test_settings_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("WAVETEX_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("WAVETEX_TOKEN", "t0ken-value")
    monkeypatch.setenv("WAVETEX_MAX_CONCURRENT_JOBS", "3")
    s = Settings()
    assert s.data_dir == tmp_path and s.max_concurrent_jobs == 3 and not s.writes_open
    assert s.token is not None and s.token.get_secret_value() == "t0ken-value"
    assert "t0ken" not in repr(s)
    assert Settings(token=None).writes_open and not Settings(host="0.0.0.0").loopback
    assert Settings(host="::1").loopback and Settings(host="localhost").loopback


def test_write_policy_lines():
    assert "Bearer" in write_policy("0.0.0.0", True, False)
    assert "open" in write_policy("127.0.0.1", False, True)
    assert "refused" in write_policy("0.0.0.0", False, False)


def test_writes_are_refused_without_token_beyond_loopback(tmp_path):
    import httpx

    from wavetex.server.app import create_app

    app = create_app(Settings(data_dir=tmp_path, host="0.0.0.0"))

    async def post() -> httpx.Response:  # ASGI in process, no lifespan: nothing starts
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
            return await c.post("/v1/datasets", content=b"x")

    r = asyncio.run(post())
    assert r.status_code == 403 and r.json()["error"]["type"] == "WritesDisabled"
    assert "WAVETEX_TOKEN" in r.json()["error"]["message"]


def test_deleting_one_of_two_datasets_of_the_same_bytes_keeps_the_file(tmp_path):
    catalog, store = Catalog(tmp_path / "c.sqlite3"), LocalStore(tmp_path)
    ids = []
    for job in ("a" * 32, "b" * 32):
        catalog.create_job(job, "x.npy", {})
        assert catalog.start_job(job, pid=1)
        (tmp_path / "x.wct").write_bytes(b"same bytes")
        ids.append(catalog.commit_dataset(job, store, tmp_path / "x.wct", {"name": "x"}))
        assert catalog.job(job)["state"] == "done"
    key = catalog.dataset(ids[0])["key"]
    assert catalog.dataset(ids[1])["key"] == key and store.exists(key)
    catalog.delete_dataset(ids[0], store)
    assert store.exists(key)
    catalog.delete_dataset(ids[1], store)
    assert not store.exists(key) and catalog.datasets(10, 0) == ([], 0)


def test_a_job_failed_meanwhile_never_commits(tmp_path):
    catalog, store = Catalog(tmp_path / "c.sqlite3"), LocalStore(tmp_path)
    catalog.create_job("c" * 32, "x.npy", {})
    assert catalog.start_job("c" * 32, pid=1)
    assert catalog.interrupt_unfinished() == 1
    (tmp_path / "x.wct").write_bytes(b"late")
    assert catalog.commit_dataset("c" * 32, store, tmp_path / "x.wct", {}) is None
    assert not (tmp_path / "x.wct").exists() and catalog.datasets(10, 0) == ([], 0)
    assert catalog.job("c" * 32)["error"].startswith("interrupted")


def test_serve_refuses_bad_settings_in_one_line(capsys, tmp_path):
    assert serve_main(["--data", str(tmp_path), "--port", "70000"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("wavetex: error: bad settings: WAVETEX_PORT") and "\n" not in err


def test_encode_request_round_trips_and_checks_limits():
    r = EncodeRequest(kind="array", shape=(4, 5, 2), dtype="uint8", channels_last=True)
    assert EncodeRequest.from_json(r.to_json()) == r
    r.check(max_axis=8, max_samples=20)
    with pytest.raises(ValueError, match="limit of 4"):
        r.check(max_axis=4, max_samples=100)
    with pytest.raises(ValueError, match="texels"):
        check_limits((4, 5), 8, 19)
    with pytest.raises(ValueError):
        check_limits(tuple(np.array([0, 3]).tolist()), 8, 100)


def test_the_fast_read_path_answers_as_the_route_does(tmp_path):
    """Every blob request, through the ASGI layer and through the FastAPI route alone:
    the same status, headers and bytes (errors and streams: the layer hands them on)."""
    import httpx

    from wavetex.encoder.encoding import EncodeOptions, encode
    from wavetex.server.app import create_app
    from wavetex.server.fastpath import fast_blobs

    app = create_app(Settings(data_dir=tmp_path))
    catalog, store = Catalog(tmp_path / "catalog.sqlite3"), LocalStore(tmp_path)
    data = np.random.default_rng(4).random((64, 80, 3), dtype=np.float32)
    encoded = encode(data, EncodeOptions(target_ratio=3, quant="u8"))
    encoded.write(str(tmp_path / "x.wct"))
    catalog.create_job("d" * 32, "x.npy", {})
    assert catalog.start_job("d" * 32, pid=1)
    manifest = encoded.container().manifest
    dataset = catalog.commit_dataset("d" * 32, store, tmp_path / "x.wct", manifest.to_json())
    etag = f'"{manifest.blobs["coeffs0"].sha256}"'
    blob = f"/v1/datasets/{dataset}/blobs/coeffs0"
    requests = [
        (blob, {}),
        (blob, {"Range": "bytes=100-299"}),
        (blob, {"Range": "bytes=-50"}),
        (blob, {"Range": "bytes=99999999-"}),
        (blob, {"Range": "bytes=1-2,4-5"}),
        (blob, {"If-None-Match": etag}),
        (blob, {"Range": "bytes=0-9", "If-Range": '"other"'}),
        (blob, {"Accept-Encoding": "zstd"}),
        (f"{blob}?levels=3", {}),
        (f"{blob}?levels=3", {"Range": "bytes=0-9"}),
        (f"{blob}?levels=99", {}),
        (f"{blob}?levels=x", {}),
        (f"{blob}?other=1", {}),
        (f"/v1/datasets/{dataset}/blobs/nothere", {}),
        (f"/v1/datasets/{'e' * 32}/blobs/coeffs0", {}),
        (f"/v1/datasets/{dataset}", {}),
    ]

    async def fetch(asgi, path: str, headers: dict) -> httpx.Response:
        transport = httpx.ASGITransport(app=asgi)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
            return await c.get(path, headers={"Accept-Encoding": "identity", **headers})

    fast = fast_blobs(app, app.state.served)
    for path, headers in requests:
        direct, layered = (asyncio.run(fetch(a, path, headers)) for a in (app, fast))
        assert direct.status_code == layered.status_code, path
        drop = {"content-length"} if direct.headers.get("transfer-encoding") else set()
        assert {k: v for k, v in direct.headers.items() if k not in drop} == {
            k: v for k, v in layered.headers.items() if k not in drop
        }, (path, headers)
        assert direct.content == layered.content, (path, headers)


def test_the_openapi_schema_describes_every_answer(tmp_path):
    from wavetex.server.app import create_app

    schema = create_app(Settings(data_dir=tmp_path)).openapi()
    paths = schema["paths"]
    expected = {
        ("/v1/datasets", "post"): {"202", "401", "403", "408", "413", "422", "503", "507"},
        ("/v1/datasets", "get"): {"200", "422"},
        ("/v1/datasets/{dataset_id}", "get"): {"200", "404", "422"},
        ("/v1/datasets/{dataset_id}", "delete"): {"204", "401", "403", "404", "422"},
        ("/v1/datasets/{dataset_id}/blobs/{name}", "get"): {
            "200",
            "206",
            "304",
            "404",
            "416",
            "422",
        },
        ("/v1/datasets/{dataset_id}/plan", "get"): {"200", "404", "422", "503"},
        ("/v1/jobs/{job_id}", "get"): {"200", "404", "422"},
        ("/v1/jobs/{job_id}/events", "get"): {"200", "404", "422"},
    }
    for (path, method), codes in expected.items():
        responses = paths[path][method]["responses"]
        assert set(responses) == codes, (path, method)
        for code in codes & {"401", "403", "404", "408", "413", "416", "503", "507"}:
            ref = responses[code]["content"]["application/json"]["schema"]["$ref"]
            assert ref.endswith("/ErrorBody"), (path, method, code)
    assert (
        "text/event-stream"
        in paths["/v1/jobs/{job_id}/events"]["get"]["responses"]["200"]["content"]
    )
    for path, method in (("/v1/datasets", "post"), ("/v1/datasets/{dataset_id}/plan", "get")):
        assert "Retry-After" in paths[path][method]["responses"]["503"]["headers"], path


def test_busy_and_full_answers_have_their_own_status_and_headers():
    from wavetex.server.errors import PayloadTooLarge, ServiceBusy, error_headers
    from wavetex.server.uploads import DiskBudget, UploadBudgetFull

    busy = ServiceBusy("every place is taken", 7)
    assert status_of(busy) == 503 and error_headers(busy) == {"Retry-After": "7"}
    budget = DiskBudget(100)
    budget.take(60)
    with pytest.raises(UploadBudgetFull) as taken:  # fits once others end: 507
        budget.take(50)
    assert status_of(taken.value) == 507 and budget.held == 60
    with pytest.raises(PayloadTooLarge) as alone:  # never fits: 413
        budget.take(80, own=30)
    assert status_of(alone.value) == 413 and budget.held == 60


def test_the_region_pattern_takes_what_clients_print_and_only_what_the_server_takes():
    import re

    from wavetex.server.planning import LEADING_PATTERN, REGION_PATTERN, parse_unit_numbers

    rng = np.random.default_rng(3)
    values = [0.0, -0.0, 1.0, 1e-05, 5e-324, 0.1 + 0.2, 0.00012345678901234568]
    values += [float(v) for v in rng.random(200) ** 9] + [
        float(np.float32(v)) for v in rng.random(50)
    ]
    for v in values:  # as the render client formats them (f"{x}")
        text = f"{v},{v},1,1"
        assert re.fullmatch(REGION_PATTERN, text), text
        assert parse_unit_numbers(text, "region", 4)
        assert re.fullmatch(LEADING_PATTERN, f"{v}") and re.fullmatch(LEADING_PATTERN, f"{v},{v}")
    refused = ["1.5,0,1,1", "0,0,1", "0,0,1,1,", "10e-1,0,1,1", "1e1,0,1,1", "-0.5,0,1,1"]
    refused += ["1e-0,0,1,1", "nan,0,1,1", " 0,0,1,1", "0,0,1.01,1"]
    for text in refused:
        assert not re.fullmatch(REGION_PATTERN, text), text
    for text in ["00.5,0.,01.000,0.e-5", "9.99e-1,1e-400,-0.,-0"]:  # odd, yet taken by both
        assert re.fullmatch(REGION_PATTERN, text), text
        assert parse_unit_numbers(text, "region", 4)


def test_a_job_failed_by_a_full_disk_says_so_in_one_line():
    import errno
    import sqlite3
    from pathlib import Path

    from wavetex.server.worker import one_line

    upload = Path("/data/uploads/abc/scan.npy")
    full = one_line(OSError(errno.ENOSPC, "No space left on device"), upload, "scan.npy")
    assert full == (
        "the server's disk is full (No space left on device): nothing was stored"
        " (free space in WAVETEX_DATA_DIR)"
    )
    db = sqlite3.OperationalError("database or disk is full")
    db.sqlite_errorcode = 13  # type: ignore[attr-defined]
    assert one_line(db, upload, "scan.npy").startswith("the server's disk is full (database")
    other = one_line(PermissionError(errno.EACCES, "Permission denied", str(upload)), upload, "x")
    assert other.startswith("internal error (PermissionError") and str(upload) not in other
