"""Shared test fixtures: where the real datasets are, small synthetic data, and one headless
EGL context for the session.

A test skips where this machine lacks something (EGL, ../shared/data, root for a tmpfs, an
extra); with ``WAVETEX_TEST_NO_SKIP`` set (``.ci/run`` sets it, since CI installs all of
it) every skip is a failure instead, so a missing install step cannot pass as green."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

from wavetex.client.context import GLUnavailable, HeadlessContext

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
NO_SKIP = "WAVETEX_TEST_NO_SKIP"

settings.register_profile(
    "ci", max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("dev", max_examples=15, deadline=None)
settings.load_profile("ci")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    """Under ``WAVETEX_TEST_NO_SKIP``, a skipped test (not an expected failure) fails,
    with the skip's reason."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and not hasattr(report, "wasxfail") and os.environ.get(NO_SKIP):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.outcome = "failed"
        report.longrepr = f"skipped under {NO_SKIP} (CI installs everything): {reason}"


@pytest.fixture
def shared_data() -> Path:
    """../shared/data beside the repository, or skip when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present")
    return SHARED_DATA


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)


@pytest.fixture(scope="session")
def gl_session() -> Iterator[HeadlessContext]:
    try:
        context = HeadlessContext()
    except GLUnavailable as exc:  # a machine without EGL; any other failure fails the test
        pytest.skip(f"no EGL context: {exc}")
    yield context
    context.close()


@pytest.fixture
def gl(gl_session: HeadlessContext) -> HeadlessContext:
    """The session's OpenGL 3.3+ core context, current."""
    gl_session.make_current()
    return gl_session
