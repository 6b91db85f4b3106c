"""Pull-push fill of nodata, and the valid mask every reader of a nodata source uses."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from wavetex.encoder.haar import forward_level
from wavetex.encoder.nodata import fill_nodata, valid_mask


@st.composite
def holes(draw):
    dims = draw(st.integers(1, 4))
    shape = tuple(
        draw(
            st.lists(st.integers(1, {1: 40, 2: 12, 3: 6, 4: 4}[dims]), min_size=dims, max_size=dims)
        )
    )
    channels = draw(st.integers(1, 3))
    values = draw(
        hnp.arrays(np.float32, (*shape, channels), elements=st.floats(-1e3, 1e3, width=32))
    )
    valid = draw(hnp.arrays(np.bool_, shape))
    return values, valid


@given(holes())
def test_fill_keeps_valid_samples_and_is_finite(case):
    values, valid = case
    filled = fill_nodata(values, valid)
    assert filled.shape == values.shape and filled.dtype == np.float32
    assert np.array_equal(filled[valid], values[valid])
    assert np.isfinite(filled).all()
    if valid.any():  # a filled value is a mean of valid ones: within their range
        assert filled.min() >= values[valid].min() - 1e-3
        assert filled.max() <= values[valid].max() + 1e-3


def test_an_all_void_block_costs_no_detail():
    """A void 8x8 block of a 16x16 ramp: after the fill the finest three levels of details
    inside it are exactly zero (the tree stores nothing there)."""
    values = np.arange(256, dtype=np.float32).reshape(16, 16, 1)
    valid = np.ones((16, 16), bool)
    valid[:8, 8:] = False
    a = fill_nodata(values, valid)
    for _ in range(3):
        a, details = forward_level(a)
        block = details[: a.shape[0] // 2, a.shape[1] // 2 :]
        assert not block.any()
    # the checker can fail: the unfilled ramp has details in that block
    _, details = forward_level(values)
    assert details[:4, 4:].any()


def test_fill_of_all_valid_and_all_void():
    values = np.ones((5, 3, 1), np.float32)
    assert fill_nodata(values, np.ones((5, 3), bool)) is values
    assert not fill_nodata(values, np.zeros((5, 3), bool)).any()


def test_valid_mask_excludes_nonfinite_and_the_nodata_value():
    data = np.array([[1.0, 2.0], [np.nan, 1.0], [-32768, -32768], [-32768, 5], [np.inf, 0]])
    assert valid_mask(data.astype(np.float32), -32768).tolist() == [True, False, False, True, False]
    assert valid_mask(np.array([[3], [-32768]], np.int16), -32768).tolist() == [True, False]
    assert valid_mask(np.array([[3], [-32768]], np.int16), None).tolist() == [True, True]
