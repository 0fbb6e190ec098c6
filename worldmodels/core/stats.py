"""Statistics over seeds: how sure a comparison of experiments can be.

An experiment run with `k` seeds gives `k` seed means (each the mean over its test episodes); the
seeds are the independent replicates, so every interval here is over seed means, not episodes:

* `mean_interval`: the mean over seeds and its percentile-bootstrap interval (resample the `k`
  seed means with replacement, take the quantiles of the resampled means);
* `difference_interval`: the difference of two experiments' means, each resampled on its own;
* `welch`: Welch's t-test of two experiments' seed means (unequal variances), two-sided.

With 3 seeds a bootstrap can only produce the 10 distinct means of 3 values, so its interval is
coarse and too narrow; Welch's test is then the more honest of the two (the reports say so).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

RESAMPLES = 10_000
LEVEL = 0.95


class Interval(NamedTuple):
    estimate: float
    low: float
    high: float


class Welch(NamedTuple):
    difference: float  # mean(a) - mean(b)
    t: float
    dof: float  # Welch-Satterthwaite degrees of freedom
    p: float  # two-sided
    low: float  # the difference's confidence interval from the t distribution
    high: float


def _as_values(values, name: str) -> np.ndarray:
    values = np.asarray(values, np.float64)
    if values.ndim != 1 or len(values) == 0 or not np.isfinite(values).all():
        raise ValueError(f"{name}: expected a non-empty 1-D array of finite numbers, got {values!r}")
    return values


def bootstrap_means(values, rng: np.random.Generator, resamples: int = RESAMPLES) -> np.ndarray:
    """`resamples` means of `len(values)` values drawn from `values` with replacement, `[resamples]`."""
    values = _as_values(values, "values")
    picks = rng.integers(len(values), size=(resamples, len(values)))
    return values[picks].mean(1)


def mean_interval(values, rng: np.random.Generator, level: float = LEVEL, resamples: int = RESAMPLES) -> Interval:
    """The mean of `values` and its percentile-bootstrap interval at `level`."""
    values = _as_values(values, "values")
    means = bootstrap_means(values, rng, resamples)
    low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return Interval(float(values.mean()), float(low), float(high))


def difference_interval(a, b, rng: np.random.Generator, level: float = LEVEL,
                        resamples: int = RESAMPLES) -> Interval:
    """`mean(a) - mean(b)` and its percentile-bootstrap interval, `a` and `b` resampled independently."""
    a, b = _as_values(a, "a"), _as_values(b, "b")
    differences = bootstrap_means(a, rng, resamples) - bootstrap_means(b, rng, resamples)
    low, high = np.quantile(differences, [(1 - level) / 2, (1 + level) / 2])
    return Interval(float(a.mean() - b.mean()), float(low), float(high))


def welch(a, b, level: float = LEVEL) -> Welch:
    """Welch's t-test of `mean(a) = mean(b)` (two-sided), with the difference's t interval at `level`.
    NaN where either side has fewer than two values or neither varies."""
    a, b = _as_values(a, "a"), _as_values(b, "b")
    difference = float(a.mean() - b.mean())
    if len(a) < 2 or len(b) < 2:
        return Welch(difference, math.nan, math.nan, math.nan, math.nan, math.nan)
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = math.sqrt(va + vb)
    if se == 0:
        return Welch(difference, math.nan, math.nan, math.nan, math.nan, math.nan)
    t = difference / se
    dof = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    half = student_t_quantile((1 + level) / 2, dof) * se
    return Welch(difference, t, dof, two_sided_p(t, dof), difference - half, difference + half)


def two_sided_p(t: float, dof: float) -> float:
    """`P(|T| >= |t|)` for Student's t with `dof` degrees of freedom: `I_x(dof/2, 1/2)`, `x = dof / (dof + t^2)`."""
    return regularized_beta(dof / (dof + t * t), dof / 2, 0.5)


def student_t_cdf(t: float, dof: float) -> float:
    """`P(T <= t)` for Student's t with `dof` degrees of freedom."""
    tail = 0.5 * two_sided_p(t, dof)
    return 1.0 - tail if t > 0 else tail


def student_t_quantile(q: float, dof: float) -> float:
    """The `q` quantile of Student's t (`0 < q < 1`), by bisection on `student_t_cdf`."""
    if not 0 < q < 1:
        raise ValueError(f"quantile {q} is not in (0, 1)")
    low, high = -1.0, 1.0
    while student_t_cdf(low, dof) > q:
        low *= 2
    while student_t_cdf(high, dof) < q:
        high *= 2
    for _ in range(200):
        middle = 0.5 * (low + high)
        if student_t_cdf(middle, dof) < q:
            low = middle
        else:
            high = middle
    return 0.5 * (low + high)


def regularized_beta(x: float, a: float, b: float) -> float:
    """The regularized incomplete beta function `I_x(a, b)`, by its continued fraction (modified
    Lentz), taken on whichever side of `(a + 1) / (a + b + 2)` it converges fast."""
    if not 0 <= x <= 1:
        raise ValueError(f"x = {x} is not in [0, 1]")
    if x in (0.0, 1.0):
        return x
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1) / (a + b + 2):
        return math.exp(log_front) * _beta_fraction(x, a, b) / a
    return 1.0 - math.exp(log_front) * _beta_fraction(1 - x, b, a) / b


def _beta_fraction(x: float, a: float, b: float) -> float:
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    result = d
    for m in range(1, 10_000):
        for numerator in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                          -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            result *= c * d
        if abs(c * d - 1.0) < 1e-15:
            break
    return result
