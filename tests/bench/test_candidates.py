"""``wavetex.bench.candidates``: the equal-bytes model holds against a real encode (today's
format) and against an independent reconstruction (a 4-bit candidate), on small noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wavetex.bench import candidates as cand
from wavetex.bench.datasets import Item, smooth_noise
from wavetex.encoder.color import from_opponent
from wavetex.encoder.haar import inverse_level

# Relative tolerance on squared errors: the decoders walk in float32 (values near 255, about
# 7 additions each), the model sums in float64; measured on this noise 6e-9 (3.56 bpt) and
# 8e-10 (8 bpt) relative. 1e-5 leaves three orders of room and stays 300 times below the
# quantization error's share (3.3e-3 at 3.56 bpt), which the checks prove it would miss.
REL = 1e-5


@pytest.fixture(scope="module")
def noise() -> cand.Subject:
    data = smooth_noise((128, 128), 3, seed=5)
    return cand.subject(Item("noise", "photo", data, {"kind": "image"}), 3.56)


def squared_error(s: cand.Subject, psnr: float) -> float:
    return s.samples * (s.r.peak / 10 ** (psnr / 20)) ** 2


def test_model_of_today_matches_the_real_encode(noise: cand.Subject) -> None:
    s = noise
    cut, t = s.real["chroma_cut"], s.real["threshold"]
    o = cand.evaluate(s, cut, cand.today_bits(s), t=t)
    assert o is not None
    assert o.bytes == s.real["gpu_bytes"]  # the planner's count, exactly
    real = squared_error(s, s.real["psnr"])
    assert abs(o.error - real) <= REL * real
    # the check can fail: without the quantization term the model misses by more
    assert o.quant > 10 * REL * real
    assert abs(o.dropped - real) > REL * real
    # and the bisection lands on the real encode's threshold and bytes at its budget
    at_budget = cand.evaluate(s, cut, cand.today_bits(s))
    assert at_budget is not None and at_budget.threshold == t


def reconstruct(s: cand.Subject, cut: int, bits: tuple[int, ...], t: float) -> np.ndarray:
    """The stored set at ``t``, quantized at the model's steps and inverted level by level
    with the encoder's inverse Haar step, back in RGB: no orthogonality assumed."""
    masks = cand.node_masks(s, s.selectors[cut], t)
    w = cand.coefficient_weights(s)
    a = s.pyr.average(s.base_levels).astype(np.float32)
    for lv, mask in enumerate(masks):
        level = s.base_levels + lv
        det = np.where(mask[..., None], s.pyr.details[level], 0).astype(np.float32)
        covered = np.zeros(det.shape[-1], bool)
        for first, comps, levels in s.classes(cut):
            if lv < levels:
                covered[first : first + comps] = True
        det[..., ~covered] = 0
        vol = s.volume(level)[mask]
        for k in np.flatnonzero(covered):
            x = np.ascontiguousarray(det[..., k][mask])
            step = cand.choose_step(x, vol * w[k], bits[lv])
            if step > 0:
                det[..., k][mask] = cand.quantize_values(x, step, bits[lv])
        a = inverse_level(a, det, s.pyr.level_shape(level + 1))
    return from_opponent(a)


def test_fewer_bits_model_equals_an_independent_reconstruction(noise: cand.Subject) -> None:
    s = noise
    cut = s.real["chroma_cut"]
    bits = cand.fine_bits(s, 3, 4)  # smooth noise stores few nodes at the finest level
    o = cand.evaluate(s, cut, bits)
    assert o is not None and o.bytes <= s.budget
    rgb = reconstruct(s, cut, bits, o.threshold)
    exact = float(np.sum((rgb.astype(np.float64) - s.r.source.astype(np.float64)) ** 2))
    assert abs(o.error - exact) <= REL * exact
    # the prediction is never below the exact quantization error of what it stores ...
    assert o.error >= o.quant and exact >= o.quant * (1 - REL)
    # ... and that term is real here (4 bits): leaving it out would fail the check above
    assert abs(o.dropped - exact) > REL * exact
    # more bits on the same stored set: 8 bits' quantization error is below 4 bits'
    q8 = sum(cand.level_quant_errors(s, cand.node_masks(s, s.selectors[cut], o.threshold),
                                     cut, cand.today_bits(s)))  # fmt: skip
    assert q8 < o.quant


def test_equal_bytes_search_fits_the_budget_for_every_candidate_cost(noise: cand.Subject) -> None:
    s = noise
    cut = s.real["chroma_cut"]
    for costs in (cand.Costs(), cand.Costs(words="not-full"), cand.Costs(words="none")):
        o = cand.evaluate(s, cut, cand.today_bits(s), costs=costs)
        assert o is not None and o.bytes <= s.budget
        assert math.isfinite(s.psnr(o.error))
    none = cand.evaluate(s, cut, cand.today_bits(s), costs=cand.Costs(words="none"))
    today = cand.evaluate(s, cut, cand.today_bits(s))
    assert none is not None and today is not None and none.error <= today.error
