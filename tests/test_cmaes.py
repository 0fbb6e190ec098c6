"""The NumPy CMA-ES (worldmodels/control/cmaes.py): conformance with Hansen's tutorial and pycma, the
diagonal mode, the state round trip, maximisation, mu as a fraction, the Schaffer toy of appendix A.2,
bad input.

Conformance: median evaluations to reach f < 1e-8 over several seeds, default population, from
x0 = ones with sigma0 = 1 (Rosenbrock: x0 = 0, sigma0 = 0.5); ours within 15% of pycma's with the same
settings (CSA step size) and of the published counts (sphere-10D 1,370, ellipsoid-10D 4,000,
Rosenbrock-10D ~5,000). The 40-D cases are `slow`.
"""

from __future__ import annotations

import doctest
import functools
import io
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from worldmodels.control import cmaes as cmaes_module
from worldmodels.control.cmaes import CMAES
from worldmodels.toys import run_schaffer

TARGET = 1e-8
SEEDS = 9  # odd, so the median is one run; a Rosenbrock run may end in the local minimum (counted as inf)
SLOW_SEEDS = 5
TOLERANCE = 0.15


def sphere(X: np.ndarray) -> np.ndarray:
    return (X ** 2).sum(axis=1)


def ellipsoid(X: np.ndarray) -> np.ndarray:
    """sum_i 10^(6 (i-1) / (n-1)) x_i^2: condition number 1e6."""
    n = X.shape[1]
    return (10.0 ** (6 * np.arange(n) / (n - 1)) * X ** 2).sum(axis=1)


def rosenbrock(X: np.ndarray) -> np.ndarray:
    return (100 * (X[:, 1:] - X[:, :-1] ** 2) ** 2 + (1 - X[:, :-1]) ** 2).sum(axis=1)


PROBLEMS = {"sphere": (sphere, 1.0, 1.0), "ellipsoid": (ellipsoid, 1.0, 1.0), "rosenbrock": (rosenbrock, 0.0, 0.5)}
PUBLISHED_10D = {"sphere": 1370, "ellipsoid": 4000, "rosenbrock": 5000}  # pycma's counts with CSA, rounded


@functools.cache
def ours(problem: str, n: int, seeds: int, diagonal: bool = False) -> float:
    """Median evaluations of our CMA-ES to reach f < 1e-8."""
    f, x0, sigma0 = PROBLEMS[problem]
    counts = []
    for seed in range(seeds):
        es = CMAES(np.full(n, x0), sigma0, seed=seed, diagonal=diagonal)
        while es.best_fitness >= TARGET and es.generation < 200 * n and not es.stop():
            X = es.ask()
            es.tell(X, f(X))
        counts.append(es.evaluations if es.best_fitness < TARGET else np.inf)
    return float(np.median(counts))


@functools.cache
def pycma(problem: str, n: int, seeds: int, diagonal: bool = False) -> float:
    """Median evaluations of pycma with the same settings (CSA step size, not TPA)."""
    cma = pytest.importorskip("cma")
    f, x0, sigma0 = PROBLEMS[problem]
    counts = []
    for seed in range(seeds):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            es = cma.CMAEvolutionStrategy(np.full(n, x0), sigma0, {
                "seed": seed + 1, "verbose": -9, "ftarget": TARGET, "CMA_diagonal": diagonal,
                "AdaptSigma": cma.sigma_adaptation.CMAAdaptSigmaCSA, "maxiter": 200 * n,
                "tolfun": 0, "tolfunhist": 0, "tolx": 0, "tolstagnation": 10 ** 9, "tolflatfitness": 10 ** 9})
            best = np.inf
            while best >= TARGET and not es.stop():
                X = np.asarray(es.ask())
                F = f(X)
                es.tell(list(X), F.tolist())
                best = min(best, float(F.min()))
        counts.append(es.countevals if best < TARGET else np.inf)
    return float(np.median(counts))


# -- conformance ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("problem", list(PROBLEMS))
def test_10d_counts_match_the_published_ones(problem):
    median = ours(problem, 10, SEEDS)
    assert abs(median / PUBLISHED_10D[problem] - 1) < TOLERANCE, (problem, median, PUBLISHED_10D[problem])


@pytest.mark.parametrize("problem", list(PROBLEMS))
def test_10d_counts_match_pycma(problem):
    theirs = pycma(problem, 10, SEEDS)
    median = ours(problem, 10, SEEDS)
    assert abs(median / theirs - 1) < TOLERANCE, (problem, median, theirs)


@pytest.mark.slow
@pytest.mark.parametrize("problem", list(PROBLEMS))
def test_40d_counts_match_pycma(problem):
    pytest.importorskip("cma")
    # In a child with one BLAS thread: a threaded `eigh` of 40 x 40 on a busy machine is ~10x slower.
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_cmaes as t; "
            f"print(t.ours({problem!r}, 40, {SLOW_SEEDS}), t.pycma({problem!r}, 40, {SLOW_SEEDS}))")
    environment = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=environment,
                          cwd=Path(__file__).parents[1], timeout=1800)
    assert done.returncode == 0, done.stderr
    median, theirs = map(float, done.stdout.split())
    assert abs(median / theirs - 1) < TOLERANCE, (problem, median, theirs)


def test_doctest_pins_the_seeded_sphere_run():
    result = doctest.testmod(cmaes_module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def test_strategy_parameters_follow_table_1():
    es = CMAES(np.zeros(10), 1.0, seed=0)
    assert (es.lambda_, es.mu) == (10, 5)
    positive, negative = es.weights[:5], es.weights[5:]
    assert np.all(np.diff(es.weights) < 0) and positive.sum() == pytest.approx(1) and np.all(negative < 0)
    assert es.mu_eff == pytest.approx(1 / (positive ** 2).sum())  # eq. 8 with sum w = 1
    assert 0 < es.c_1 + es.c_mu <= 1 and es.c_sigma < 1 and es.d_sigma > 1
    # sum |w^-| = min(alpha_mu^-, alpha_mueff^-, alpha_posdef^-) (eqs. 50-53)
    w_prime = np.log(5.5) - np.log(np.arange(6, 11))
    mu_eff_minus = w_prime.sum() ** 2 / (w_prime ** 2).sum()
    alphas = (1 + es.c_1 / es.c_mu, 1 + 2 * mu_eff_minus / (es.mu_eff + 2), (1 - es.c_1 - es.c_mu) / (10 * es.c_mu))
    assert -negative.sum() == pytest.approx(min(alphas))
    assert negative / negative.sum() == pytest.approx(w_prime / w_prime.sum())
    classic = CMAES(np.zeros(10), 1.0, seed=0, active=False)
    assert np.all(classic.weights[5:] == 0)


# -- the diagonal mode ------------------------------------------------------------------------------

def test_diagonal_mode_is_chosen_above_2000_parameters():
    assert not CMAES(np.zeros(2000), 1.0, seed=0, lambda_=8).diagonal
    big = CMAES(np.zeros(2001), 1.0, seed=0, lambda_=8)
    assert big.diagonal and big.C.shape == (2001,)
    assert CMAES(np.zeros(5), 1.0, seed=0, diagonal=True).C.shape == (5,)


def test_diagonal_mode_learns_a_separable_function_faster():
    full, diagonal = ours("ellipsoid", 10, 5), ours("ellipsoid", 10, 5, diagonal=True)
    assert diagonal < 0.7 * full, (diagonal, full)  # sep-CMA learns n variances (n+2)/3 times faster
    assert diagonal == pytest.approx(2000, rel=TOLERANCE)  # pycma's CMA_diagonal: 2,060


def test_diagonal_mode_matches_pycma_on_a_separable_function():
    theirs = pycma("ellipsoid", 10, 5, diagonal=True)
    assert ours("ellipsoid", 10, 5, diagonal=True) == pytest.approx(theirs, rel=TOLERANCE)


# -- the state round trip -------------------------------------------------------------------------

def _through_npz(arrays: dict) -> dict:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    buffer.seek(0)
    with np.load(buffer, allow_pickle=False) as loaded:
        return {key: loaded[key] for key in loaded.files}


@pytest.mark.parametrize("n, lambda_, diagonal", [(100, 8, False), (50, 64, True)])
def test_a_run_saved_and_restored_mid_way_continues_bit_identically(n, lambda_, diagonal):
    def step(es):
        X = es.ask()
        es.tell(X, -rosenbrock(X / 4))
        return X

    unbroken = CMAES(np.zeros(n), 0.3, seed=7, lambda_=lambda_, mu=0.25, diagonal=diagonal, maximize=True)
    for _ in range(17):
        step(unbroken)
    lagging = unbroken.generation != unbroken.eigen_generation  # full: B, D from an older C
    restored = CMAES.from_state_arrays(_through_npz(unbroken.state_arrays()))
    assert diagonal or lagging
    for _ in range(10):
        assert np.array_equal(step(unbroken), step(restored))
    for key, value in unbroken.state_arrays().items():
        assert np.array_equal(value, restored.state_arrays()[key]), key


def test_restoring_a_damaged_state_names_the_key():
    arrays = CMAES(np.zeros(4), 1.0, seed=0).state_arrays()
    with pytest.raises(ValueError, match="missing.*'p_c'"):
        CMAES.from_state_arrays({k: v for k, v in arrays.items() if k != "p_c"})
    with pytest.raises(ValueError, match="'mean' has shape"):
        CMAES.from_state_arrays({**arrays, "mean": np.zeros(5)})
    assert all(value.dtype != object for value in arrays.values())


# -- maximisation, mu, the toy, stopping ---------------------------------------------------------------

def test_maximising_a_reward_is_minimising_its_negation():
    minimise = CMAES(np.ones(6), 1.0, seed=3)
    maximise = CMAES(np.ones(6), 1.0, seed=3, maximize=True)
    for _ in range(40):
        X, Y = minimise.ask(), maximise.ask()
        minimise.tell(X, sphere(X))
        maximise.tell(Y, -sphere(Y))
    assert np.array_equal(minimise.mean, maximise.mean) and minimise.sigma == maximise.sigma
    assert maximise.best_fitness == -minimise.best_fitness > -1e-3
    assert maximise.stop(ftarget=-1e-3) and not minimise.stop(ftarget=-1.0)


@pytest.mark.parametrize("mu, count", [(0.25, 16), (16, 16), (16.0, 16), (0.5, 32), (None, 32), (1, 1), (64, 64)])
def test_mu_as_a_fraction_or_a_count(mu, count):
    es = CMAES(np.zeros(3), 1.0, seed=0, lambda_=64, mu=mu)
    assert es.mu == count
    assert np.count_nonzero(es.weights > 0) == count and es.weights[:count].sum() == pytest.approx(1)
    X = es.ask()
    es.tell(X, sphere(X))  # mu = 1 (c_mu = 0) and mu = lambda (no negative weights) work too
    assert np.all(np.isfinite(es.mean))


def test_the_schaffer_toy_reaches_10_10():
    """Appendix A.2: lambda 64, mu 1/4, sigma0 >= 5 from (0, 0): within 1e-3 of (10, 10) in ~23 generations."""
    reached = [run_schaffer(seed=seed, sigma0=sigma0)["reached"] for seed in range(5) for sigma0 in (5.0, 10.0)]
    assert all(r is not None for r in reached), reached
    assert np.median(reached) < 30, reached


def test_best_so_far_generation_and_stop():
    es = CMAES(np.ones(4), 1.0, seed=0)
    told = []
    for _ in range(5):
        X = es.ask()
        F = sphere(X)
        es.tell(X, F)
        told.append((F.min(), X[F.argmin()]))
    best_f, best_x = min(told, key=lambda t: t[0])
    assert es.best_fitness == best_f and np.array_equal(es.best_x, best_x)
    assert (es.generation, es.evaluations) == (5, 5 * es.lambda_)
    assert es.stop(max_generations=5) == {"max_generations": 5} and es.stop() == {}
    assert es.stds.shape == (4,) and es.condition_number >= 1


# -- bad input ------------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, name", [
    ({"sigma0": 0.0}, "sigma0"), ({"sigma0": -1.0}, "sigma0"), ({"sigma0": float("nan")}, "sigma0"),
    ({"lambda_": 1}, "lambda_"), ({"lambda_": 6.5}, "lambda_"), ({"mu": 0}, "mu"), ({"mu": 1.5}, "mu"),
    ({"mu": 11}, "mu"), ({"mu": -0.25}, "mu"), ({"mu": True}, "mu"), ({"mu": 0.01}, "mu"),
    ({"x0": np.zeros((2, 2))}, "x0"), ({"x0": np.zeros(0)}, "x0"), ({"x0": [0.0, np.nan]}, "x0"),
    ({"seed": -1}, "seed"), ({"seed": "a"}, "seed"), ({"diagonal": "yes"}, "diagonal"),
])
def test_bad_arguments_raise_value_error_naming_them(kwargs, name):
    arguments = {"x0": np.zeros(3), "sigma0": 1.0, "seed": 0, "lambda_": 10, **kwargs}
    with pytest.raises(ValueError, match=name):
        CMAES(arguments.pop("x0"), arguments.pop("sigma0"), **arguments)


def test_bad_tell_raises_value_error_naming_the_argument():
    es = CMAES(np.zeros(3), 1.0, seed=0)
    X = es.ask()
    with pytest.raises(ValueError, match="solutions"):
        es.tell(X[:-1], sphere(X[:-1]))
    with pytest.raises(ValueError, match="fitnesses"):
        es.tell(X, sphere(X)[:-1])
    with pytest.raises(ValueError, match="fitnesses must be finite"):
        es.tell(X, np.where(np.arange(len(X)) == 2, np.nan, sphere(X)))
    assert es.generation == 0  # a refused tell changes nothing
