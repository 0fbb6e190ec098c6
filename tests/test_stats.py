"""The statistics over seeds against closed forms, exact enumerations and an independent integration."""

import math

import numpy as np
import pytest

from worldmodels.core import stats


@pytest.mark.parametrize("t", [-7.5, -1.2, -0.3, 0.0, 0.4, 1.0, 2.5, 30.0])
def test_the_t_distribution_matches_its_closed_forms_for_one_and_two_degrees(t):
    assert stats.student_t_cdf(t, 1) == pytest.approx(0.5 + math.atan(t) / math.pi, abs=1e-12)  # Cauchy
    assert stats.student_t_cdf(t, 2) == pytest.approx(0.5 + t / (2 * math.sqrt(2 + t * t)), abs=1e-12)


def test_t_quantiles_match_the_tables():
    # Two-sided 95% critical values of Student's t (any statistics table)
    for dof, value in ((1, 12.7062), (2, 4.3027), (4, 2.7764), (10, 2.2281), (30, 2.0423), (1000, 1.9623)):
        assert stats.student_t_quantile(0.975, dof) == pytest.approx(value, abs=1e-4)
    assert stats.student_t_quantile(0.5, 7) == pytest.approx(0.0, abs=1e-6)


def test_the_incomplete_beta_function_against_simple_cases():
    for x in (0.0, 0.1, 0.5, 0.93, 1.0):
        assert stats.regularized_beta(x, 1, 1) == pytest.approx(x, abs=1e-14)  # uniform
        assert stats.regularized_beta(x, 2, 1) == pytest.approx(x * x, abs=1e-14)
        assert stats.regularized_beta(x, 1, 3) == pytest.approx(1 - (1 - x) ** 3, abs=1e-14)
    assert stats.regularized_beta(0.3, 2.5, 4.0) + stats.regularized_beta(0.7, 4.0, 2.5) == pytest.approx(1.0)


def t_density(x, dof):
    log_c = math.lgamma((dof + 1) / 2) - math.lgamma(dof / 2) - 0.5 * math.log(dof * math.pi)
    return np.exp(log_c - (dof + 1) / 2 * np.log1p(x * x / dof))


def test_welch_against_the_formula_and_an_integrated_p_value():
    a, b = np.array([27.5, 21.0, 19.0, 23.6, 17.0, 17.9]), np.array([27.1, 22.0, 20.8, 23.4, 23.4, 23.5, 25.8])
    result = stats.welch(a, b)
    va, vb = a.var(ddof=1) / 6, b.var(ddof=1) / 7
    t = (a.mean() - b.mean()) / math.sqrt(va + vb)
    dof = (va + vb) ** 2 / (va ** 2 / 5 + vb ** 2 / 6)
    assert result.t == pytest.approx(t, rel=1e-12) and result.dof == pytest.approx(dof, rel=1e-12)
    grid = np.linspace(abs(t), 400.0, 2_000_001)  # the two tails, integrated numerically
    tail = np.trapezoid(t_density(grid, dof), grid)
    assert result.p == pytest.approx(2 * tail, abs=1e-6)
    assert result.low < result.difference < result.high
    half = stats.student_t_quantile(0.975, dof) * math.sqrt(va + vb)
    assert result.high - result.low == pytest.approx(2 * half, rel=1e-9)
    assert 0.05 < result.p < 0.5  # these samples do not show a difference at 5%


def test_welch_needs_two_values_and_some_spread():
    assert math.isnan(stats.welch([1.0], [2.0, 3.0]).p)
    assert math.isnan(stats.welch([1.0, 1.0], [2.0, 2.0]).t)
    assert stats.welch([1.0, 1.0], [2.0, 2.0]).difference == -1.0


def test_the_bootstrap_interval_of_three_seeds_is_that_of_their_27_resamples():
    """The means of 3 draws from [1, 2, 3]: 1 and 3 each have probability 1/27 > 2.5%, so the 95%
    interval is [1, 3] exactly."""
    interval = stats.mean_interval([1.0, 2.0, 3.0], np.random.default_rng(0))
    assert interval == (2.0, 1.0, 3.0)
    means = stats.bootstrap_means([1.0, 2.0, 3.0], np.random.default_rng(1), 60_000)
    counts = {round(3 * m): (np.round(3 * means) == round(3 * m)).mean() for m in np.unique(means)}
    exact = {3: 1, 4: 3, 5: 6, 6: 7, 7: 6, 8: 3, 9: 1}  # ways to draw each sum, out of 27
    for total, ways in exact.items():
        assert counts[total] == pytest.approx(ways / 27, abs=0.006)


def test_the_bootstrap_interval_approaches_the_normal_one_for_many_values():
    values = np.random.default_rng(5).normal(10.0, 2.0, 400)
    interval = stats.mean_interval(values, np.random.default_rng(6))
    half = 1.96 * values.std() / math.sqrt(len(values))
    assert interval.estimate == pytest.approx(values.mean())
    assert interval.low == pytest.approx(values.mean() - half, abs=0.1 * half)
    assert interval.high == pytest.approx(values.mean() + half, abs=0.1 * half)
    same = stats.mean_interval(values, np.random.default_rng(6))
    assert same == interval  # a fixed generator gives the same interval


def test_the_difference_interval_covers_the_difference():
    rng = np.random.default_rng(2)
    a, b = rng.normal(5.0, 1.0, 50), rng.normal(3.0, 1.0, 60)
    interval = stats.difference_interval(a, b, np.random.default_rng(3))
    assert interval.estimate == pytest.approx(a.mean() - b.mean())
    assert interval.low < interval.estimate < interval.high and interval.low > 0
    half = 1.96 * math.sqrt(a.var() / 50 + b.var() / 60)
    assert interval.high - interval.low == pytest.approx(2 * half, rel=0.1)


def test_bad_values_are_refused():
    with pytest.raises(ValueError, match="finite"):
        stats.mean_interval([1.0, float("nan")], np.random.default_rng(0))
    with pytest.raises(ValueError, match="non-empty"):
        stats.welch([], [1.0])
