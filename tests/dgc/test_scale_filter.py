"""dnet_jax.dgc.scale_filter: closed-form sequences (constant, outliers, gaps, steps of scale)."""

import math

import numpy as np
import pytest

from dnet_jax.dgc.scale_filter import ScaleState, smooth_scales, step


def test_constant_scale_with_noise_outliers_and_gaps():
    rng = np.random.default_rng(0)
    f = 40.0 * np.exp(rng.normal(0, 0.02, 60))
    valid = np.ones(60, bool)
    outlier_at, gaps = [10, 25, 41], [5, 6, 30, 31, 32]
    f[outlier_at] *= 2.0
    valid[gaps] = False
    f[gaps] = np.nan  # an invalid frame's scale is never read
    out, carried = smooth_scales(f, valid)
    assert np.all(np.abs(out / 40.0 - 1) < 0.03)
    assert set(np.flatnonzero(carried)) == set(outlier_at) | set(gaps)
    for t in outlier_at + gaps:  # a carried frame keeps the previous estimate exactly
        assert out[t] == out[t - 1]


def test_nan_before_the_first_valid_frame():
    out, carried = smooth_scales([1.0, 2.0, 40.0, 40.0], [False, False, True, True])
    assert math.isnan(out[0]) and math.isnan(out[1]) and out[2] == pytest.approx(40.0)
    assert carried.tolist() == [True, True, False, False]


def test_a_lasting_large_step_is_followed_after_min_history_frames():
    f = [40.0] * 10 + [60.0] * 6
    out, carried = smooth_scales(f, [True] * 16, window=9, max_jump=0.25, min_history=3)
    assert carried.tolist() == [False] * 10 + [True, True] + [False] * 4
    np.testing.assert_allclose(out[:12], 40.0)
    np.testing.assert_allclose(out[12:], 60.0)  # the three 60s replaced the window


def test_a_small_step_moves_the_median_after_half_the_window():
    f = [40.0] * 12 + [44.0] * 9  # 10 % < max_jump: accepted at once, and the median follows
    out, carried = smooth_scales(f, [True] * 21, window=9)
    assert not carried.any()
    np.testing.assert_allclose(out[:16], 40.0)  # 4 of 9 new values: still the old median
    np.testing.assert_allclose(out[16:], 44.0)  # the 5th makes the majority


def test_streaming_equals_the_whole_sequence():
    rng = np.random.default_rng(3)
    f = 30 * np.exp(rng.normal(0, 0.2, 80))
    v = rng.random(80) > 0.2
    out, carried = smooth_scales(f, v, window=5, max_jump=0.3, min_history=2)
    state = ScaleState()
    for t in range(80):
        state, s, c = step(state, f[t], v[t], window=5, max_jump=0.3, min_history=2)
        assert c == carried[t] and (s == out[t] or (math.isnan(s) and math.isnan(out[t])))
    assert len(state.history) <= 5


def test_bad_arguments_name_the_value():
    with pytest.raises(ValueError, match="window 0"):
        smooth_scales([1.0], [True], window=0)
    with pytest.raises(ValueError, match="differ in length"):
        smooth_scales([1.0, 2.0], [True])
