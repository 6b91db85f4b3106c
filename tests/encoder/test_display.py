"""The display path: photos as stored, linear float through sRGB, data through a window."""

from __future__ import annotations

import numpy as np

from wavetex.encoder.display import Display, display_for, is_photo, srgb_encode, to_pixels


def test_photos_are_shown_as_stored():
    d = display_for("image", "uint8", {"range": [3, 250]})
    px = to_pixels(np.array([[[0, 128, 255]]], np.float32), d)
    assert px.tolist() == [[[0, 128, 255, 255]]]
    assert is_photo("image", "uint16", {"range": [0, 60000]})


def test_integer_data_that_does_not_span_its_type_uses_its_window():
    """An int16 DEM (605..3175 m) or 12-bit CT in uint16 is not shown near-black."""
    stats = {"range": [605, 3175], "window": [700, 3000]}
    assert not is_photo("image", "int16", stats)
    assert not is_photo("image", "uint16", {"range": [0, 4095]})
    d = display_for("image", "int16", stats)
    px = to_pixels(np.array([[[700.0], [1850.0], [3000.0], [3175.0]]], np.float32), d)
    assert px[0, :, 0].tolist() == [0, 128, 255, 255]
    assert (px[0, :, 0] == px[0, :, 1]).all() and (px[..., 3] == 255).all()
    custom = display_for("volume", "uint16", stats, window=(0, 1000))
    assert (custom.lo, custom.hi) == (0, 1000)


def test_linear_float_images_get_exposure_and_the_srgb_transfer():
    d = display_for("image", "float32", {"range": [0, 100]}, exposure=0.5)
    assert d.srgb and d.exposure == 0.5
    px = to_pixels(np.array([[[0.0, 0.36, 4.0, 0.5]]], np.float32), d)
    # 0.5 * 0.36 = 0.18 linear is sRGB 0.46 (117/255); alpha 0.5 kept, not scaled by a peak
    assert px.tolist() == [[[0, 118, 255, 128]]]
    assert abs(float(srgb_encode(np.float32([0.18]))[0]) - 0.4614) < 1e-3


def test_nodata_is_transparent():
    d = Display(lo=0, hi=1)
    px = to_pixels(np.zeros((1, 2, 1), np.float32), d, valid=np.array([[True, False]]))
    assert px[0, :, 3].tolist() == [255, 0]


def test_log_domain_tables_show_their_diffuse_values():
    """A BRDF slice (diffuse 0.05, one specular sample 2000) through the window of the
    whole table: linear, the diffuse part is black; in the asinh domain it is grey."""
    stats = {"range": [0.0, 2000.0], "window": [0.001, 1500.0]}
    values = np.array([[[0.05], [0.06], [2000.0]]], np.float32)
    linear = to_pixels(values, display_for("brdf", "float32", stats))
    assert linear[0, :2, 0].max() <= 1
    t = {"type": "asinh", "scale": 2.0**-10}
    d = display_for("brdf", "float32", stats, transform=t)
    assert d.mapping == "log-window" and d.log_scale == t["scale"]
    px = to_pixels(values, d)
    assert 50 < px[0, 0, 0] < px[0, 1, 0] < px[0, 2, 0] == 255  # 68, 71, 255
    # images keep their own mappings whatever the transform
    assert display_for("image", "float32", stats, transform=t).mapping == "exposure"
