"""Scores on inputs whose answer is known analytically."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model_export.metrics import (
    NotMonotonicError,
    monotonic_range,
    r2,
    remove_mean,
    rmse,
    score,
    slope,
    step_means,
    step_stats,
)


def test_perfect_prediction() -> None:
    t = np.linspace(-1000, 1000, 41)
    s = score(t, t)
    assert s.r2 == pytest.approx(1.0)
    assert s.rmse_nm == pytest.approx(0.0)
    assert s.bias_nm == pytest.approx(0.0)
    assert s.slope == pytest.approx(1.0)


def test_offset_is_removed_by_mean_removal() -> None:
    t = np.linspace(-300, 300, 61)
    p = t + 40.0
    s = score(t, p)
    assert s.rmse_nm == pytest.approx(40.0)
    assert s.bias_nm == pytest.approx(40.0)
    assert s.rmse_mean_removed_nm == pytest.approx(0.0, abs=1e-9)
    assert s.r2_mean_removed == pytest.approx(1.0)
    assert np.mean(remove_mean(t, p)) == pytest.approx(np.mean(t))


def test_r2_slope_rmse_known_values() -> None:
    t = np.array([-1.0, 0.0, 1.0])
    p = 2.0 * t
    assert slope(t, p) == pytest.approx(2.0)
    assert rmse(t, p) == pytest.approx(np.sqrt(2.0 / 3.0))
    # SS_res = 2, SS_tot = 2 -> R^2 = 0
    assert r2(t, p) == pytest.approx(0.0)
    # predicting the mean gives R^2 = 0 too; the opposite sign gives -3
    assert r2(t, np.full(3, t.mean())) == pytest.approx(0.0)
    assert r2(t, -t) == pytest.approx(-3.0)


def test_mismatched_inputs_raise() -> None:
    with pytest.raises(ValueError):
        rmse([1.0, 2.0], [1.0])


def test_step_means_average_repeats() -> None:
    steps, means = step_means([0, 0, 10, 10, 10], [1, 3, 9, 10, 11])
    np.testing.assert_allclose(steps, [0, 10])
    np.testing.assert_allclose(means, [2, 10])


def test_step_means_takes_labels_a_rounding_apart_as_one_step() -> None:
    # a ramp's 0 step written as 1e-9 by one file and -1e-9 by another
    steps, means = step_means([-100.0, -1e-9, 1e-9, 100.0], [-90.0, 1.0, 3.0, 95.0])
    np.testing.assert_allclose(steps, [-100.0, 0.0, 100.0])
    np.testing.assert_allclose(means, [-90.0, 2.0, 95.0])
    assert monotonic_range(steps, means) == (-100.0, 100.0)


def test_monotonic_range_stops_where_the_response_turns() -> None:
    s = np.arange(-1500.0, 1501.0, 50.0)
    # increasing up to +-1200 nm, then folding back (a saturating estimator)
    m = np.where(np.abs(s) <= 1200, s, np.sign(s) * (2400 - np.abs(s)))
    assert monotonic_range(s, m) == (-1200.0, 1200.0)


def test_monotonic_range_flat_step_ends_interval() -> None:
    s = np.arange(-500.0, 501.0, 100.0)
    m = s.copy()
    m[-1] = m[-2]  # equal is not strictly increasing
    m[0] = m[1] + 1.0
    assert monotonic_range(s, m) == (-400.0, 400.0)


def test_monotonic_range_needs_zero_and_increase() -> None:
    with pytest.raises(ValueError, match="contain 0") as exc:
        monotonic_range([100.0, 200.0], [1.0, 2.0])
    assert not isinstance(exc.value, NotMonotonicError)  # the ramp's fault, not the model's
    with pytest.raises(NotMonotonicError, match="does not increase"):
        monotonic_range([-100.0, 100.0], [2.0, 1.0])


def test_robust_scores_see_through_a_few_gross_errors() -> None:
    t = np.linspace(-1000, 1000, 100)
    p = t + 5.0
    p[:3] = -t[:3]  # three sign confusions
    s = score(t, p)
    assert s.gross_error_fraction == pytest.approx(0.03)
    assert s.median_abs_error_nm == pytest.approx(5.0)
    assert s.rmse_nm > 100.0


def test_monotonic_range_of_a_response_monotonic_everywhere_is_the_whole_ramp() -> None:
    s = np.arange(-1500.0, 1501.0, 50.0)
    assert monotonic_range(s, 0.5 * s + 3.0) == (-1500.0, 1500.0)


def test_monotonic_range_of_a_flat_response_raises() -> None:
    s = np.arange(-500.0, 501.0, 100.0)
    with pytest.raises(ValueError, match="does not increase"):
        monotonic_range(s, np.full(s.shape, 7.0))


def test_monotonic_range_non_monotonic_at_one_end() -> None:
    s = np.arange(-1000.0, 1001.0, 100.0)
    m = s.copy()
    m[:3] = [-500.0, -700.0, -800.0]  # folds back below -800 nm only
    assert monotonic_range(s, m) == (-800.0, 1000.0)
    m = s.copy()
    m[-2:] = [800.0, 700.0]  # and at the top end only
    assert monotonic_range(s, m) == (-1000.0, 800.0)


def test_monotonic_range_ending_at_a_zero_step_contains_zero() -> None:
    # 0 is a step; the response increases up to it and is flat just above: the
    # interval -300 .. 0 nm contains 0 and is strictly increasing
    s = np.arange(-300.0, 301.0, 100.0)
    m = np.array([-300.0, -200.0, -100.0, 0.0, 0.0, 100.0, 200.0])
    assert monotonic_range(s, m) == (-300.0, 0.0)
    # and the symmetric case, a response that only starts increasing at 0
    m = np.array([0.0, 0.0, 0.0, 0.0, 100.0, 200.0, 300.0])
    assert monotonic_range(s, m) == (0.0, 300.0)


def test_slope_ignores_an_offset_and_mean_removal_keeps_it() -> None:
    t = np.linspace(-500.0, 500.0, 21)
    p = 0.8 * t + 40.0
    s = score(t, p)
    assert s.slope == pytest.approx(0.8)
    assert s.bias_nm == pytest.approx(40.0)
    # mean removed: residual 0.2 t only -> SS_res / SS_tot = 0.04
    assert s.r2_mean_removed == pytest.approx(1.0 - 0.04)
    assert s.rmse_mean_removed_nm == pytest.approx(0.2 * np.sqrt(np.mean(t**2)))
    assert s.r2 == pytest.approx(1.0 - np.sum((p - t) ** 2) / np.sum(t**2))


def test_a_data_set_with_labels_within_the_step_rounding_is_not_a_ramp() -> None:
    from model_export.evaluate import repeats_labels

    labels = np.array([-812.3, 101.0, 101.0004, 640.9])  # two within 1e-3 nm
    assert step_means(labels, labels)[0].size == 3  # one "step" for the close pair
    assert not repeats_labels(labels)
    assert repeats_labels(np.repeat([-300.0, 0.0, 300.0], 30))


def test_step_stats_standard_errors_by_hand() -> None:
    t = [0.0, 0.0, 0.0, 50.0, 50.0, 100.0]
    p = [1.0, 2.0, 6.0, 40.0, 60.0, 99.0]
    # step 0: sd of (1, 2, 6) = sqrt(7), / sqrt(3); step 50: sd sqrt(200) / sqrt(2); one shot: 0
    steps, means, sems = step_stats(t, p)
    np.testing.assert_allclose(sems, [np.sqrt(7 / 3), 10.0, 0.0], rtol=1e-12)
    np.testing.assert_allclose(means, [3.0, 50.0, 99.0], rtol=1e-12)
    np.testing.assert_array_equal(steps, [0.0, 50.0, 100.0])


def test_a_rise_within_the_noise_ends_the_valid_range() -> None:
    s = np.arange(-300.0, 301.0, 50.0)
    m = s.copy()
    m[-1] = m[-2] + 7.0  # the last step rises 7 nm ...
    se = np.full(s.shape, 8.0)  # ... against a standard error of the difference of 11.3 nm
    assert monotonic_range(s, m) == (-300.0, 300.0)  # any positive difference
    assert monotonic_range(s, m, se) == (-300.0, 250.0)
    m[-1] = m[-2] + 30.0  # 2.7 standard errors: a rise
    assert monotonic_range(s, m, se) == (-300.0, 300.0)
    with pytest.raises(ValueError, match="one value per step"):
        monotonic_range(s, m, se[:-1])


def test_mean_removal_on_truths_whose_mean_is_not_zero() -> None:
    # the on-bench ramps are not centred on 0: the mean error goes, the truth's mean stays
    t = np.linspace(0.0, 600.0, 61)
    s = score(t, t + 40.0)
    assert s.bias_nm == pytest.approx(40.0) and s.rmse_nm == pytest.approx(40.0)
    assert s.rmse_mean_removed_nm == pytest.approx(0.0, abs=1e-9)
    assert s.r2_mean_removed == pytest.approx(1.0)
    np.testing.assert_allclose(remove_mean([0.0, 10.0, 20.0], [5.0, 15.0, 25.0]), [0.0, 10.0, 20.0])


def test_constant_truth_has_no_r2_or_slope_and_steps_must_be_sorted() -> None:
    assert math.isnan(r2([5.0, 5.0, 5.0], [1.0, 2.0, 3.0]))
    assert math.isnan(slope([5.0, 5.0, 5.0], [1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match="sorted"):
        monotonic_range([100.0, -100.0, 0.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="sorted"):
        monotonic_range([-100.0, 0.0, 0.0, 100.0], [1.0, 2.0, 3.0, 4.0])


def test_a_gross_error_is_more_than_250_nm() -> None:
    t = np.zeros(4)
    s = score(t, [250.0, -250.0, 250.001, 0.0])
    assert s.gross_error_fraction == pytest.approx(0.25)
