"""The asinh value transform: an inverse pair, relative precision, no float32 overflow."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from wavetex.encoder.transform import default_scale, forward, inverse, parse_transform

EPS32 = float(np.finfo(np.float32).eps)


@given(
    st.lists(st.floats(-(2.0**123), 2.0**123, width=32), min_size=1, max_size=50),
    st.integers(-30, 30),
)
def test_inverse_undoes_forward_within_relative_float32_precision(values, log_scale):
    x = np.asarray(values, np.float32)
    t = {"type": "asinh", "scale": 2.0**log_scale}
    coded = forward(x, t)
    back = inverse(coded, t)
    assert np.isfinite(back).all()
    # one float32 rounding of the coded value y moves x by about |y| eps32 relatively
    # (|dx / x| = |dy| coth(y) <= |dy| (1 + 1/|y|)), plus the exp's own roundings
    bound = (np.abs(coded) + 4) * 4 * EPS32 * (np.abs(x) + t["scale"])
    assert (np.abs(back.astype(np.float64) - x) <= bound).all()


def test_identity_and_the_default_scale():
    x = np.array([0.0, 0.5, 1.0, 2.0, 4.0], np.float32)
    assert forward(x, {"type": "none"}) is not None
    assert np.array_equal(inverse(forward(x, {"type": "none"}), {"type": "none"}), x)
    s = default_scale(x)  # median of the positive magnitudes (1.5) times 2**-7, a power of 2
    assert s == 2.0**-6
    assert default_scale(np.zeros(4, np.float32)) == 1.0


def test_relative_errors_are_uniform_across_magnitudes():
    """The point of the log domain: one coded error means one relative error."""
    t = {"type": "asinh", "scale": 1e-3}
    x = np.array([1.0, 1e3, 1e6], np.float32)
    back = inverse(forward(x, t) + np.float32(0.01), t)
    rel = back / x - 1
    assert np.allclose(rel, np.expm1(0.01), rtol=1e-3)


@pytest.mark.parametrize(
    "raw", [{"type": "log"}, {"type": "asinh"}, {"type": "asinh", "scale": -1}, [1], "asinh"]
)
def test_parse_refuses_bad_transforms(raw):
    with pytest.raises(ValueError):
        parse_transform(raw)


def test_parse_accepts_the_two_forms():
    assert parse_transform(None) == {"type": "none"}
    assert parse_transform({"type": "asinh", "scale": 2}) == {"type": "asinh", "scale": 2.0}
