"""Report statistics against hand computations: window, Welch, IQM, bootstrap, P(improvement)."""

import math

import numpy as np
import pandas as pd
import pytest
import scipy.stats

from vbdsqn_jax import stats


@pytest.mark.parametrize(
    "points, window, expected",
    [(10, 0.2, 2), (14, 0.2, 3), (15, 0.2, 3), (16, 0.2, 4), (1, 0.2, 1), (4, 0.2, 1), (7, 1.0, 7), (0, 0.2, 0), (10, 0.05, 1)],
)
def test_window_size_is_ceil_of_fraction_at_least_one(points, window, expected):
    assert stats.window_size(points, window) == expected


@pytest.mark.parametrize("window", [0.0, -0.1, 1.5])
def test_window_size_rejects_fractions_outside_0_1(window):
    with pytest.raises(ValueError):
        stats.window_size(10, window)


def _evals(run, returns, algorithm="dqn", tau=math.nan, seed=0):
    n = len(returns)
    return pd.DataFrame(
        dict(run=run, algorithm=algorithm, label=algorithm.upper(), tau=tau, seed=seed,
             episode=np.arange(n) * 10, env_step=np.arange(n) * 100, eval_return=np.asarray(returns, float))
    )


def test_after_convergence_averages_each_runs_last_points_in_step_order():
    a = _evals(0, [0, 0, 0, 0, 0, 0, 0, 1000, 7, 9])  # n = 10 -> last 2 -> 8
    b = _evals(1, [0, 0, 0, 0, 0, 500, 3, 5], seed=1)  # n = 8 -> ceil(1.6) = 2 -> 4
    c = _evals(2, [5], seed=2)  # n = 1 -> 1 point
    table = pd.concat([a, b, c]).sample(frac=1.0, random_state=0)  # order must not matter
    out = stats.after_convergence(table, 0.2).set_index("run")
    assert out.loc[0, "score"] == 8.0
    assert out.loc[1, "score"] == 4.0
    assert out.loc[2, "score"] == 5.0
    assert list(out["window_points"]) == [2, 2, 1]
    assert list(out["points"]) == [10, 8, 1]
    assert out.loc[0, "window_start_episode"] == 80
    assert stats.after_convergence(a, 0.3).loc[0, "score"] == pytest.approx((1000 + 7 + 9) / 3)


def test_welch_matches_the_textbook_formula_and_is_one_sided():
    x = np.array([10.0, 12.0, 9.0, 14.0, 11.0, 13.0])
    y = np.array([8.0, 9.5, 7.0, 10.0])
    vx, vy = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    t = (x.mean() - y.mean()) / math.sqrt(vx + vy)
    df = (vx + vy) ** 2 / (vx**2 / (len(x) - 1) + vy**2 / (len(y) - 1))
    w = stats.welch_greater(x, y)
    assert w.statistic == pytest.approx(t)
    assert w.df == pytest.approx(df)
    assert w.pvalue == pytest.approx(scipy.stats.t.sf(t, df))
    assert w.pvalue < 0.05
    assert stats.welch_greater(y, x).pvalue == pytest.approx(1 - w.pvalue)


def test_the_difference_interval_is_the_one_welch_s_test_inverts():
    x = np.array([10.0, 12.0, 9.0, 14.0, 11.0, 13.0])
    y = np.array([8.0, 9.5, 7.0, 10.0])
    diff, low, high = stats.mean_difference_interval(x, y)
    assert diff == pytest.approx(x.mean() - y.mean())
    want = scipy.stats.ttest_ind(x, y, equal_var=False).confidence_interval(0.95)
    assert (low, high) == pytest.approx((want.low, want.high))
    # Its ends are the differences a two-sided Welch test rejects at exactly α = 0.05.
    for end in (low, high):
        assert stats.welch(x - end, y).pvalue == pytest.approx(0.05)
    wider = stats.mean_difference_interval(x, y, 0.99)
    assert wider.low < low and wider.high > high
    assert all(math.isnan(v) for v in stats.mean_difference_interval([1.0], [0.0, 1.0])[1:])
    assert all(math.isnan(v) for v in stats.mean_difference_interval([2.0, 2.0], [1.0, 1.0])[1:])


def test_welch_is_undefined_with_a_single_seed_or_identical_constants():
    assert all(math.isnan(v) for v in stats.welch_greater([1.0], [0.0, 1.0]))
    assert math.isnan(stats.welch_greater([3.0, 3.0], [3.0, 3.0]).pvalue)
    assert stats.welch_greater([5.0, 5.0], [3.0, 3.0]).pvalue == 0.0


def test_iqm_is_the_mean_of_the_middle_half():
    assert stats.iqm([1, 2, 3, 4, 5, 6, 7, 8]) == 4.5
    assert stats.iqm([-1000, 0, 10, 10, 10, 10, 100, 5000]) == 10.0  # mean 516, median 10 too
    assert stats.iqm([-1000, 0, 9, 11, 12, 13, 100, 5000]) == pytest.approx(11.25)  # median 11.5
    assert stats.iqm([1, 2, 30]) == pytest.approx(11.0)  # n < 4: nothing trimmed


def test_iqm_interval_brackets_the_estimate_and_is_undefined_for_one_run():
    rng = np.random.default_rng(0)
    x = rng.normal(100, 10, size=10)
    i = stats.iqm_interval(x, reps=2000, rng=np.random.default_rng(1))
    assert i.estimate == pytest.approx(scipy.stats.trim_mean(x, 0.25))
    assert i.low < i.estimate < i.high
    assert i.high - i.low < 40
    assert stats.iqm_interval(np.full(5, 7.0), reps=100, rng=rng)[1:] == (7.0, 7.0)
    one = stats.iqm_interval([3.0], reps=100, rng=rng)
    assert one.estimate == 3.0 and math.isnan(one.low) and math.isnan(one.high)


def test_bootstrap_is_stratified_by_task():
    # Task 0 scores are all 0 and task 1 all 1: resampling runs within each task keeps
    # every resample's mean at 0.5; resampling cells across tasks would not.
    scores = np.stack([np.zeros(6), np.ones(6)], axis=1)  # [run, task]
    def mean(s):
        return s.reshape(s.shape[0], -1).mean(axis=1)

    i = stats.stratified_bootstrap(scores, mean, reps=500, rng=np.random.default_rng(0))
    assert (i.estimate, i.low, i.high) == (0.5, 0.5, 0.5)


def test_probability_of_improvement_is_mann_whitney_over_pairs():
    assert stats.probability_of_improvement([1, 2, 3], [0, 2, 5], reps=10, rng=np.random.default_rng(0)).estimate == pytest.approx(0.5)
    rng = np.random.default_rng(0)
    x, y = rng.normal(1, 1, 7), rng.normal(0, 1, 5)
    u = scipy.stats.mannwhitneyu(x, y, alternative="greater").statistic
    p = stats.probability_of_improvement(x, y, reps=2000, rng=np.random.default_rng(2))
    assert p.estimate == pytest.approx(u / (7 * 5))
    assert 0 <= p.low <= p.estimate <= p.high <= 1
    assert stats.probability_of_improvement([5, 6], [1, 2], reps=100, rng=rng)[:] == (1.0, 1.0, 1.0)
    assert math.isnan(stats.probability_of_improvement([5], [1, 2], reps=100, rng=rng).low)


def test_mean_band_std_uses_sample_std_and_bootstrap_brackets_the_mean():
    values = np.array([[0.0, 10.0], [2.0, 10.0], [4.0, 16.0]])  # [seed, point]
    mean, low, high = stats.mean_band(values, "std")
    np.testing.assert_allclose(mean, [2.0, 12.0])
    np.testing.assert_allclose(high - mean, [2.0, math.sqrt(12.0)])
    mean, low, high = stats.mean_band(values, "bootstrap", rng=np.random.default_rng(0))
    assert np.all(low <= mean) and np.all(mean <= high)
    assert np.all(low >= values.min(0)) and np.all(high <= values.max(0))
    _, low, high = stats.mean_band(values[:1], "std")
    assert np.isnan(low).all() and np.isnan(high).all()


def test_align_on_keeps_only_points_every_seed_reached():
    t = pd.DataFrame(dict(seed=[0, 0, 0, 1, 1], episode=[0, 10, 20, 0, 10], v=[1.0, 2.0, 3.0, 5.0, 6.0]))
    x, values, dropped = stats.align_on(t, "episode", "v")
    np.testing.assert_array_equal(x, [0, 10])
    np.testing.assert_array_equal(values, [[1, 2], [5, 6]])
    assert dropped == 1


def test_hold_last_takes_the_latest_value_at_or_before_each_step():
    out = stats.hold_last([0, 100, 250], [1.0, 2.0, 3.0], [-5, 0, 99, 100, 249, 250, 400])
    np.testing.assert_array_equal(out[1:], [1, 1, 2, 2, 3, 3])
    assert np.isnan(out[0])
