"""schemathesis against a real ``wavetex serve``: every operation of the API document,
``--checks all``, the token given, a bounded number of cases, and the verdict per operation
(0 server errors, 0 schema violations, no schema-valid request refused).

The server (127.0.0.1, a temporary data dir, ``WAVETEX_TOKEN`` set) holds a few small
datasets first, so that the id-taking paths reach the work behind them: schemathesis draws
``dataset_id``, ``job_id`` and the blob ``name`` from dictionaries of the real ones (half
the cases; the others are generated), and ``DELETE`` only ever deletes datasets of its own.
One run (``st run``, its JSON report), then one test per operation reads its verdict.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.server.conftest import TOKEN, Server, encode_file, npy_bytes, start_server, upload
from wavetex.encoder.errors import WavetexError
from wavetex.server.options import EncodeQuery, encode_query_schema, request_from_query

pytest.importorskip("schemathesis")
pytestmark = pytest.mark.fuzz
jsonschema_rs = pytest.importorskip("jsonschema_rs")  # schemathesis's validator

MAX_EXAMPLES = 40  # per operation and phase: about 20 s for the whole run on 2 cores
SEED = 13
RUN_TIMEOUT = 170.0  # seconds: the run must stay well inside CI's budget

OPERATIONS = [
    "GET /v1/health",
    "POST /v1/datasets",
    "GET /v1/datasets",
    "GET /v1/datasets/{dataset_id}",
    "DELETE /v1/datasets/{dataset_id}",
    "GET /v1/datasets/{dataset_id}/blobs/{name}",
    "GET /v1/datasets/{dataset_id}/plan",
    "GET /v1/datasets/{dataset_id}/tiles.json",
    "GET /v1/datasets/{dataset_id}/tiles/{z}/{x}/{y}.png",
    "GET /v1/datasets/{dataset_id}/tiles/{z}/{x}/{y}.webp",
    "GET /v1/datasets/{dataset_id}/view",
    "GET /v1/datasets/{dataset_id}/viewer.json",
    "GET /v1/viewer/",
    "GET /v1/viewer/{name}",
    "GET /v1/jobs/{job_id}",
    "GET /v1/jobs/{job_id}/events",
]
# What the report names a failure of the stateful phase by (a chain of operations)
STATEFUL = "Stateful tests"
# Operations whose failures are known and filed (/tmp/wt/requests-D.md): strict, so that
# the fix shows as an XPASS to be removed here.
KNOWN: dict[str, str] = {}  # operation -> the request that fixes it (a strict xfail)


# schemathesis's statuses of a rejected invalid request, and 413 (see config_text)
NEGATIVE_UPLOAD = json.dumps(
    ["400", "401", "403", "404", "405", "406", "409", "413", "415", "422", "428", "429", "5xx"]
)


def _toml_list(values: list[str]) -> str:
    return json.dumps(values)


def config_text(datasets: list[str], doomed: list[str], jobs: list[str], blobs: list[str]) -> str:
    """The schemathesis.toml of the run: dictionaries of real ids, bound to the path
    parameters with probability 0.5; DELETE draws from datasets no other operation uses;
    an upload too large for this server's settings may be refused."""
    return f"""
[dictionaries.datasets]
values = {_toml_list(datasets)}
[dictionaries.doomed]
values = {_toml_list(doomed)}
[dictionaries.jobs]
values = {_toml_list(jobs)}
[dictionaries.blobs]
values = {_toml_list(blobs)}

[parameters]
"path.dataset_id" = {{ dictionary = "datasets", probability = 0.5 }}
"path.job_id" = {{ dictionary = "jobs", probability = 0.5 }}
"path.name" = {{ dictionary = "blobs", probability = 0.5 }}

[[operations]]
include-method = "DELETE"
parameters = {{ "path.dataset_id" = {{ dictionary = "doomed", probability = 0.5 }} }}

# An upload may be refused as too large for this server (413): its byte and shape limits
# are settings (WAVETEX_MAX_UPLOAD_BYTES, _MAX_AXIS, _MAX_SAMPLES), not the schema's.
[[operations]]
include-name = "POST /v1/datasets"
checks.positive_data_acceptance.expected-statuses = ["2xx", "401", "403", "413"]
# and those limits are checked before the body is read: a bad body with too large a shape
# is refused as too large (413), a refusal too
checks.negative_data_rejection.expected-statuses = {NEGATIVE_UPLOAD}

# A plan's rules between its parameters, which no schema can state, may refuse a
# schema-valid query (422): x0 <= x1 and y0 <= y1 in ``region``, ``leading`` for 3D/4D
# data only, ``full`` and ``leading`` with a region only. (A ``level``/``full`` beyond the
# dataset's height is clamped, not refused: test_service.py.)
[[operations]]
include-name = "GET /v1/datasets/{{dataset_id}}/plan"
checks.positive_data_acceptance.expected-statuses = ["2xx", "404", "422", "5xx"]

# The display window of tiles and the viewer: LO < HI, both finite (what ``wavetex render
# --window`` takes), which the pattern of two numbers cannot state: a schema-valid window
# may be refused (422)
[[operations]]
include-path-regex = "/(tiles|viewer)"
checks.positive_data_acceptance.expected-statuses = ["2xx", "304", "404", "422", "5xx"]
"""


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, dict[str, Any]]]:
    """The server, and schemathesis's JSON report of one run against it."""
    root = tmp_path_factory.mktemp("fuzz")
    server = start_server(root / "data", token=TOKEN, max_upload_bytes="1000000")
    try:
        with server.client(TOKEN) as c:
            rng = np.random.default_rng(SEED)
            made = [
                encode_file(c, npy_bytes(rng.random((40, 56)).astype(np.float32)), f"f{i}.npy")
                for i in range(4)
            ]
            jobs = [upload(c, npy_bytes(np.eye(8, dtype=np.float32)), "j.npy")["id"]]
            blobs = sorted(c.get(f"/v1/datasets/{made[0]}").json()["manifest"]["blobs"])
        config = root / "schemathesis.toml"
        config.write_text(config_text(made[:2], made[2:], jobs, blobs))
        reports = root / "reports"
        cmd = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(config), "run"]
        cmd += [f"{server.url}/openapi.json", "--checks", "all", "--continue-on-failure"]
        cmd += ["-H", f"Authorization: Bearer {TOKEN}", "--max-examples", str(MAX_EXAMPLES)]
        cmd += ["--seed", str(SEED), "--workers", "1", "--request-timeout", "30"]
        cmd += ["--report", "json", "--report-dir", str(reports), "--no-color"]
        run = subprocess.run(
            cmd, cwd=root, capture_output=True, text=True, timeout=RUN_TIMEOUT, check=False
        )
        (root / "schemathesis.out").write_text(run.stdout + run.stderr)
        found = sorted(reports.glob("*.json"))
        assert found, f"schemathesis wrote no report (exit {run.returncode}): {run.stderr[-2000:]}"
        report = json.loads(found[-1].read_text())
        report["output"] = run.stdout
        assert server.process is not None and server.process.poll() is None, "server died"
        yield server, report
    finally:
        server.stop()


def test_schemathesis_tested_every_operation_without_errors(fuzzed: tuple[Server, Any]):
    server, report = fuzzed
    assert report["complete"] and report["stop_reason"] == "completed", report["stop_reason"]
    ops = report["operations"]
    assert ops["total"] == ops["tested"] == len(OPERATIONS) and ops["errored"] == 0, ops
    assert report["errors"] == [], report["errors"]
    assert report["test_cases"]["generated"] >= 10 * len(OPERATIONS), report["test_cases"]
    assert report["running_time"] < RUN_TIMEOUT
    # the documented operations are the ones this file names (a new route is fuzzed too)
    with server.client() as c:
        doc = c.get("/openapi.json").json()
    named = sorted(f"{m.upper()} {p}" for p, ms in doc["paths"].items() for m in ms)
    assert named == sorted(OPERATIONS)


@pytest.mark.parametrize(
    "operation",
    [
        pytest.param(op, marks=pytest.mark.xfail(strict=True, reason=KNOWN[op]))
        if op in KNOWN
        else op
        for op in [*OPERATIONS, STATEFUL]
    ],
)
def test_schemathesis_finds_nothing_in(fuzzed: tuple[Server, Any], operation: str):
    """No failure of any check (server error, status code, content type, headers, response
    schema, negative data accepted, positive data refused, auth, use after free, ...)."""
    _, report = fuzzed
    failures = [f for f in report["failures"] if operation in f["operations"]]
    detail = _section(report["output"], operation)
    assert not failures, f"{[(f['code'], f['title']) for f in failures]}\n{detail}"


def _section(output: str, operation: str) -> str:
    """The part of schemathesis's output that reports ``operation``'s failures."""
    lines = output.splitlines()
    for i, line in enumerate(lines):
        if line.strip("_ ") == operation:
            end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith("___")), i + 60)
            return "\n".join(lines[i:end])[:4000]
    return ""


# Queries of a few encode options, near the edges of their rules.
NUMBERS = st.sampled_from([-1.0, 0.0, 0.5, 6.0, 30.0])
QUERY_VALUES: dict[str, st.SearchStrategy[Any]] = {
    "threshold": NUMBERS,
    "target_ratio": NUMBERS,
    "target_psnr": NUMBERS,
    "lossless": st.booleans(),
    "max_width": st.sampled_from([0, 1, 3, 1000, 1024, 65536, 65537]),
    "shape": st.sampled_from(
        ["4,4", "4x5x2", "0,4", "4,", "4;4", "99999,2", "1,2,3,4,5,6", "80", "4,3"]
    ),
    "dtype": st.sampled_from(["uint8", "float32", ">i2", "@", "complex64"]),
    "quant": st.sampled_from(["auto", "u8", "u4"]),
    "base_levels": st.sampled_from(["auto", "3", "many", "-1"]),
    "channels_last": st.booleans(),
}
UNLIMITED = (1 << 62, 1 << 62)  # the server's size limits are settings, not the schema's


def server_accepts(query: dict[str, Any]) -> bool:
    """Whether ``POST /v1/datasets`` takes ``query`` (its model, then EncodeRequest.check)."""
    text = {k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in query.items()}
    try:
        request_from_query(EncodeQuery.model_validate(text)).check(*UNLIMITED)
    except (ValueError, WavetexError):
        return False
    return True


@settings(max_examples=400, deadline=None)
@given(st.fixed_dictionaries({}, optional=QUERY_VALUES))
def test_the_encode_query_schema_states_exactly_what_the_server_accepts(query: dict[str, Any]):
    """The whole-query schema (cross-option rules included: one selection mode, shape with
    dtype) accepts a query if and only if the server's own rules do."""
    validator = jsonschema_rs.Draft202012Validator(encode_query_schema())
    assert validator.is_valid(query) == server_accepts(query), query


def test_the_schema_checker_can_fail():
    validator = jsonschema_rs.Draft202012Validator(encode_query_schema())
    one_axis = {"shape": "80", "dtype": "uint8"}  # channels last: no spatial axis left
    for refused in (
        {"lossless": True, "target_ratio": 4.0},
        {"shape": "4,4"},
        {"max_width": 3},
        {**one_axis, "channels_last": True},
    ):
        assert not validator.is_valid(refused) and not server_accepts(refused), refused
    for accepted in ({"lossless": True}, one_axis, {**one_axis, "channels_last": False}):
        assert validator.is_valid(accepted) and server_accepts(accepted), accepted


def test_the_dtype_rule_is_the_readers_set():
    """A raw dtype the schema allows is one the readers take (in native byte order), and
    each they take has a name and a code the schema allows."""
    import re

    from wavetex.encoder.readers import ALLOWED_DTYPES
    from wavetex.server.options import DTYPE_PATTERN

    codes = [a + str(b) for a in "uifcbUS" for b in (1, 2, 4, 8, 16)]
    names = [n + str(b) for n in ("int", "uint", "float", "complex") for b in (8, 16, 32, 64)]
    candidates = [order + c for order in ("", "<", ">", "=", "|") for c in codes] + names
    allowed = [c for c in candidates if re.fullmatch(DTYPE_PATTERN, c)]
    for text in allowed:
        assert np.dtype(text).newbyteorder("=") in ALLOWED_DTYPES, text
    for dtype in ALLOWED_DTYPES:
        spelled = {np.dtype(c).newbyteorder("=") for c in allowed if c[0] not in "<>=|"}
        assert dtype in spelled and dtype.name in allowed, dtype
