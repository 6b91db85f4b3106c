"""Shared test fixtures: where the real datasets are, small synthetic data, and one headless
EGL context for the session (skipped only without EGL, never in CI)."""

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

settings.register_profile(
    "ci", max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("dev", max_examples=15, deadline=None)
settings.load_profile("ci")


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
        if os.environ.get("CI"):  # CI installs Mesa's EGL: there a missing context is a bug
            pytest.fail(f"no EGL context in CI: {exc}")
        pytest.skip(f"no EGL context: {exc}")
    yield context
    context.close()


@pytest.fixture
def gl(gl_session: HeadlessContext) -> HeadlessContext:
    """The session's OpenGL 3.3+ core context, current."""
    gl_session.make_current()
    return gl_session
