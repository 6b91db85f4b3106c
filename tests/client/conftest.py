"""The quad module, loaded once a GL context exists (tests/conftest.py: the context)."""

from __future__ import annotations

import importlib
from types import ModuleType

import pytest

from wavetex.client.context import HeadlessContext


@pytest.fixture
def quad(gl: HeadlessContext) -> ModuleType:
    """``wavetex.client.quad``, imported once a context exists (it loads OpenGL)."""
    return importlib.import_module("wavetex.client.quad")
