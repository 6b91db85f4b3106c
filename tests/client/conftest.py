"""The GL fixtures: one headless EGL context for the session, skipped only without EGL."""

from __future__ import annotations

import importlib
import os
from collections.abc import Iterator
from types import ModuleType

import pytest

from wavetex.client.context import GLUnavailable, HeadlessContext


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


@pytest.fixture
def quad(gl: HeadlessContext) -> ModuleType:
    """``wavetex.client.quad``, imported once a context exists (it loads OpenGL)."""
    return importlib.import_module("wavetex.client.quad")
