"""The (mu/mu_W, lambda)-CMA-ES of Hansen's tutorial (2016, arXiv:1604.00772), in NumPy (thesis 2.3.1, 3.1.4).

The controller's parameters W are evolved by sampling a population of lambda candidates from
N(m, sigma^2 C), scoring them, and moving the mean m towards the weighted mean of the best mu. The step
size sigma follows cumulative step-size adaptation (CSA, path p_sigma) and the covariance C the rank-one
(path p_c) and rank-mu updates, with the tutorial's negative ("active") weights for the worst candidates.
Every formula below is the tutorial's (its Table 1 for the defaults, its Section "Summary" for the
update); equation numbers are those of arXiv:1604.00772, each beside the formula it implements.

Two covariance models:

- full (n <= 2000 by default): C is (n, n); its eigendecomposition C = B D^2 B^T is recomputed lazily,
  only every max(1, 1 / (10 n (c_1 + c_mu))) generations (the tutorial's Appendix B, "B and D need
  not be updated every generation"), which keeps the cost per generation O(n^2) amortised;
- diagonal (sep-CMA, Ros & Hansen 2008; the default above 2000 parameters, e.g. the Pommerman
  controller's 8,400): C is a (n,) vector, B = I, D = sqrt(C), and c_1, c_mu are multiplied by
  (n + 2) / 3 because only n entries are learned. A full C at n = 8,400 costs ~10 s and 4 GB per
  generation and learns nothing useful in a few hundred generations; the diagonal costs milliseconds.

Use (minimisation by default; `maximize=True` for rewards):

>>> import numpy as np
>>> from worldmodels.control.cmaes import CMAES
>>> es = CMAES(np.ones(10), 1.0, seed=1)
>>> while es.best_fitness >= 1e-8:
...     X = es.ask()                                # (lambda, n) candidates
...     es.tell(X, (X ** 2).sum(axis=1))            # (lambda,) fitnesses: the sphere
>>> es.evaluations, es.generation                   # pycma's median on this problem is ~1,370
(1360, 136)

The complete state (mean, sigma, C, B, D, both paths, counters, best so far and the generator's
state) is a dict of NumPy arrays: `state_arrays()` / `CMAES.from_state_arrays()`, so it can be saved
with `np.savez` and read back with `allow_pickle=False`; a run restored mid-way continues
bit-identically.
"""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Mapping

import numpy as np

# The `format` entry of `state_arrays()`, a name of the format (not this module's path); bump on any change.
STATE_FORMAT = "worldmodels.cmaes/1"
DIAGONAL_ABOVE = 2000  # `diagonal=None` chooses sep-CMA for n above this (Pommerman: 8,400)


def default_population_size(n: int) -> int:
    """lambda = 4 + floor(3 ln n)   (tutorial Table 1, eq. 48)."""
    return 4 + int(math.floor(3 * math.log(n)))


def resolve_mu(mu: int | float | None, lambda_: int) -> int:
    """The number of parents mu from `mu`: None = floor(lambda / 2) (Table 1); a float in (0, 1) is the
    fraction of the population recombined (the thesis's `--mu 0.25` with lambda 64 gives 16); an int
    (or an integral float >= 1) is the count itself."""
    if mu is None:
        return lambda_ // 2
    if isinstance(mu, bool) or not isinstance(mu, numbers.Real) or not math.isfinite(mu):
        raise ValueError(f"CMAES: mu must be a fraction in (0, 1) or a count in [1, lambda_], got {mu!r}")
    if isinstance(mu, numbers.Integral) or (mu >= 1 and float(mu).is_integer()):
        count = int(mu)
    elif 0 < mu < 1:
        count = int(math.floor(mu * lambda_))
        if count < 1:
            raise ValueError(f"CMAES: mu={mu} of lambda_={lambda_} selects no parent (floor(mu * lambda_) = 0)")
    else:
        raise ValueError(f"CMAES: mu must be a fraction in (0, 1) or a count in [1, lambda_], got {mu!r}")
    if not 1 <= count <= lambda_:
        raise ValueError(f"CMAES: mu must be a count in [1, lambda_={lambda_}], got {mu!r}")
    return count


class CMAES:
    """(mu/mu_W, lambda)-CMA-ES with the tutorial's default strategy parameters.

    Args:
      x0: `(n,)` initial mean m^(0).
      sigma0: initial step size sigma^(0) > 0 (about a quarter of the range where the optimum is expected).
      seed: an int (for `np.random.default_rng`) or a `np.random.Generator`; every draw comes from it.
      lambda_: population size lambda >= 2 (default 4 + floor(3 ln n); the thesis: 64).
      mu: parents recombined: a fraction in (0, 1) of lambda (the thesis: 0.25), or a count; default
        floor(lambda / 2).
      diagonal: sep-CMA (diagonal C); None = diagonal when n > 2000.
      maximize: if True the fitnesses are rewards to maximise; they are negated at one line of `tell`.
      active: use the tutorial's negative weights for the lambda - mu worst (active CMA, Table 1);
        False gives the classic update with w_i = 0 for i > mu.

    Attributes (the state changing every generation): `mean` (n,), `sigma`, `C` ((n, n) or (n,) in
    diagonal mode), `B` (n, n) and `D` (n,) with C = B diag(D^2) B^T as of the last decomposition,
    `p_sigma` (n,), `p_c` (n,), `generation`, `evaluations`, `best_x` (n,), `best_fitness`.
    """

    def __init__(self, x0, sigma0: float, *, seed: int | np.random.Generator, lambda_: int | None = None,
                 mu: int | float | None = None, diagonal: bool | None = None, maximize: bool = False,
                 active: bool = True):
        x0 = np.array(x0, dtype=np.float64)
        if x0.ndim != 1 or x0.size < 1 or not np.all(np.isfinite(x0)):
            raise ValueError(f"CMAES: x0 must be a finite 1-D array with at least one entry, got shape {x0.shape}")
        if isinstance(sigma0, bool) or not isinstance(sigma0, numbers.Real) or not (
                math.isfinite(sigma0) and sigma0 > 0):
            raise ValueError(f"CMAES: sigma0 must be a finite number > 0, got {sigma0!r}")
        n = x0.size
        if lambda_ is None:
            lambda_ = default_population_size(n)
        if isinstance(lambda_, bool) or not isinstance(lambda_, numbers.Integral) or lambda_ < 2:
            raise ValueError(f"CMAES: lambda_ must be an int >= 2, got {lambda_!r}")
        if diagonal is not None and not isinstance(diagonal, (bool, np.bool_)):
            raise ValueError(f"CMAES: diagonal must be True, False or None, got {diagonal!r}")
        if isinstance(seed, np.random.Generator):
            rng = seed
        elif isinstance(seed, numbers.Integral) and not isinstance(seed, bool) and seed >= 0:
            rng = np.random.default_rng(int(seed))
        else:
            raise ValueError(f"CMAES: seed must be an int >= 0 or a np.random.Generator, got {seed!r}")
        self.rng = rng
        self._set_strategy_parameters(n, int(lambda_), resolve_mu(mu, int(lambda_)),
                                      bool(n > DIAGONAL_ABOVE if diagonal is None else diagonal),
                                      bool(maximize), bool(active))
        # The state: everything below changes every generation and is saved by `state_arrays()`.
        self.mean = x0                                   # m, (n,)
        self.sigma = float(sigma0)                       # sigma
        self.p_sigma = np.zeros(n)                       # conjugate evolution path p_sigma, (n,)
        self.p_c = np.zeros(n)                           # evolution path p_c, (n,)
        if self.diagonal:
            self.C = np.ones(n)                          # diag(C), (n,)
            self.B = np.zeros((0, 0))                    # B = I, not stored
        else:
            self.C = np.eye(n)                           # C, (n, n)
            self.B = np.eye(n)                           # eigenvectors of C (columns), (n, n)
        self.D = np.ones(n)                              # sqrt of the eigenvalues of C, (n,)
        self.generation = 0                              # g, generations told
        self.evaluations = 0                             # candidates told
        self.eigen_generation = 0                        # g at the last decomposition of C
        self.best_x = x0.copy()                          # best candidate told so far, (n,)
        self.best_fitness = -math.inf if self.maximize else math.inf  # its fitness, in the caller's sign

    # -- the fixed strategy parameters (tutorial Table 1) -------------------------------------------

    def _set_strategy_parameters(self, n: int, lambda_: int, mu: int, diagonal: bool, maximize: bool,
                                 active: bool) -> None:
        self.n, self.lambda_, self.mu = n, lambda_, mu
        self.diagonal, self.maximize, self.active = diagonal, maximize, active
        # Preliminary weights w'_i = ln(mu + 1/2) - ln i, i = 1..lambda (Table 1, eq. 49; with the default
        # mu = floor(lambda / 2) this is ln((lambda + 1) / 2) - ln i): positive for i <= mu, negative after.
        w_prime = math.log(mu + 0.5) - np.log(np.arange(1, lambda_ + 1))
        w_prime[mu:] = np.minimum(w_prime[mu:], 0.0)
        positive, negative = w_prime[:mu], w_prime[mu:]
        # Variance effective selection mass mu_eff = (sum w'+)^2 / sum w'+^2 (eq. 8), and mu_eff^- likewise.
        self.mu_eff = positive.sum() ** 2 / (positive ** 2).sum()
        mu_eff_minus = negative.sum() ** 2 / (negative ** 2).sum() if negative.any() else 0.0
        # Step-size control (eq. 55): learning rate c_sigma and damping d_sigma ~ 1.
        self.c_sigma = (self.mu_eff + 2) / (n + self.mu_eff + 5)
        self.d_sigma = 1 + 2 * max(0.0, math.sqrt((self.mu_eff - 1) / (n + 1)) - 1) + self.c_sigma
        # Covariance adaptation (eqs. 56-58): c_c for the path p_c, c_1 rank-one, c_mu rank-mu; alpha_cov = 2.
        alpha_cov = 2.0
        self.c_c = (4 + self.mu_eff / n) / (n + 4 + 2 * self.mu_eff / n)
        c_1 = alpha_cov / ((n + 1.3) ** 2 + self.mu_eff)
        c_mu = min(1 - c_1,
                   alpha_cov * (self.mu_eff - 2 + 1 / self.mu_eff) / ((n + 2) ** 2 + alpha_cov * self.mu_eff / 2))
        if diagonal:  # sep-CMA (Ros & Hansen 2008): n variances instead of n(n+1)/2 entries learn (n+2)/3 faster
            c_1 *= (n + 2) / 3
            c_mu = min(1 - c_1, c_mu * (n + 2) / 3)
        self.c_1, self.c_mu = c_1, c_mu
        # Final weights (eq. 53): the positive ones sum to 1; the negative ones to -min(alpha_mu^-,
        # alpha_mueff^-, alpha_posdef^-), which keeps C positive definite.
        weights = np.zeros(lambda_)
        weights[:mu] = positive / positive.sum()
        if active and negative.any() and c_mu > 0:  # c_mu = 0 (mu = 1): the rank-mu update is off anyway
            alpha_mu_minus = 1 + c_1 / c_mu                                  # eq. 50
            alpha_mueff_minus = 1 + 2 * mu_eff_minus / (self.mu_eff + 2)     # eq. 51
            alpha_posdef_minus = (1 - c_1 - c_mu) / (n * c_mu)               # eq. 52
            weights[mu:] = min(alpha_mu_minus, alpha_mueff_minus, alpha_posdef_minus) * negative / -negative.sum()
        self.weights = weights                                               # w_i, (lambda,)
        # Learning rate of the mean c_m = 1 (eq. 54).
        self.c_m = 1.0
        # E||N(0, I)|| = sqrt(2) Gamma((n+1)/2) / Gamma(n/2) ~ sqrt(n) (1 - 1/(4n) + 1/(21 n^2)) (p. 28).
        self.chi_n = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n ** 2))
        # Lazy eigendecomposition: every max(1, 1 / (10 n (c_1 + c_mu))) generations (Appendix B).
        self.eigen_interval = max(1.0, 1 / (10 * n * (c_1 + c_mu)))

    # -- sampling --------------------------------------------------------------------------------------

    def ask(self) -> np.ndarray:
        """Sample lambda candidates x_k = m + sigma B D z_k, z_k ~ N(0, I) (eqs. 38-40): `(lambda, n)`."""
        z = self.rng.standard_normal((self.lambda_, self.n))                 # z_k, (lambda, n)
        y = z * self.D if self.diagonal else (z * self.D) @ self.B.T         # y_k = B D z_k, (lambda, n)
        return self.mean + self.sigma * y                                    # x_k = m + sigma y_k

    def _inverse_sqrt_C(self, y: np.ndarray) -> np.ndarray:
        """C^(-1/2) y = B D^-1 B^T y for rows `y` (..., n), with B, D of the last decomposition."""
        if self.diagonal:
            return y / self.D
        return ((y @ self.B) / self.D) @ self.B.T

    # -- the update --------------------------------------------------------------------------------------

    def tell(self, solutions, fitnesses) -> None:
        """Update the distribution from `solutions` (lambda, n) (as returned by `ask`) and their
        `fitnesses` (lambda,) (lower is better unless `maximize`)."""
        x = np.asarray(solutions, dtype=np.float64)
        f = np.asarray(fitnesses, dtype=np.float64)
        if x.shape != (self.lambda_, self.n):
            raise ValueError(f"CMAES.tell: solutions must have shape {(self.lambda_, self.n)}, got {x.shape}")
        if f.shape != (self.lambda_,):
            raise ValueError(f"CMAES.tell: fitnesses must have shape {(self.lambda_,)}, got {f.shape}")
        if not np.all(np.isfinite(f)):
            raise ValueError(f"CMAES.tell: fitnesses must be finite, got {f[~np.isfinite(f)][:3]} "
                             f"at candidates {np.flatnonzero(~np.isfinite(f))[:3].tolist()}")
        n, w = self.n, self.weights
        self.generation += 1                                                 # g + 1
        self.evaluations += self.lambda_

        # Maximisation becomes minimisation here, and only here: the cost is the negated reward.
        cost = -f if self.maximize else f

        # Selection: sort by cost, best first; y_{i:lambda} = (x_{i:lambda} - m) / sigma.
        order = np.argsort(cost, kind="stable")
        if cost[order[0]] < (-self.best_fitness if self.maximize else self.best_fitness):
            self.best_x, self.best_fitness = x[order[0]].copy(), float(f[order[0]])
        y = (x[order] - self.mean) / self.sigma                              # y_{i:lambda}, (lambda, n)

        # Recombination: <y>_w = sum_{i<=mu} w_i y_{i:lambda}; m <- m + c_m sigma <y>_w (eqs. 41-42).
        y_w = w[:self.mu] @ y[:self.mu]                                      # <y>_w, (n,)
        self.mean = self.mean + self.c_m * self.sigma * y_w

        # Step-size control: p_sigma <- (1 - c_s) p_sigma + sqrt(c_s (2 - c_s) mu_eff) C^-1/2 <y>_w (eq. 43);
        # sigma <- sigma exp(c_s / d_s (||p_sigma|| / E||N(0, I)|| - 1)) (eq. 44).
        self.p_sigma = ((1 - self.c_sigma) * self.p_sigma
                        + math.sqrt(self.c_sigma * (2 - self.c_sigma) * self.mu_eff) * self._inverse_sqrt_C(y_w))
        norm_p_sigma = float(np.linalg.norm(self.p_sigma))
        self.sigma *= math.exp(self.c_sigma / self.d_sigma * (norm_p_sigma / self.chi_n - 1))

        # Covariance adaptation. Stall rule: h_sigma = 1 iff ||p_sigma|| / sqrt(1 - (1 - c_s)^(2(g+1)))
        # < (1.4 + 2 / (n + 1)) E||N(0, I)||, which stops p_c growing while sigma is increasing fast.
        h_sigma = float(norm_p_sigma / math.sqrt(1 - (1 - self.c_sigma) ** (2 * self.generation))
                        < (1.4 + 2 / (n + 1)) * self.chi_n)
        # p_c <- (1 - c_c) p_c + h_sigma sqrt(c_c (2 - c_c) mu_eff) <y>_w (eq. 45).
        self.p_c = (1 - self.c_c) * self.p_c + h_sigma * math.sqrt(self.c_c * (2 - self.c_c) * self.mu_eff) * y_w
        # w_i^o = w_i if w_i >= 0 else w_i n / ||C^-1/2 y_{i:lambda}||^2 (eq. 46).
        w_o = w.copy()
        if self.active:
            worst = w < 0
            w_o[worst] *= n / (self._inverse_sqrt_C(y[worst]) ** 2).sum(axis=1)
        # delta(h_sigma) = (1 - h_sigma) c_c (2 - c_c) <= 1 makes up for the missing p_c increment.
        delta = (1 - h_sigma) * self.c_c * (2 - self.c_c)
        # C <- (1 + c_1 delta - c_1 - c_mu sum w_j) C + c_1 p_c p_c^T + c_mu sum_i w_i^o y_i y_i^T (eq. 47).
        decay = 1 + self.c_1 * delta - self.c_1 - self.c_mu * w.sum()
        # Both updates as one product: rows [y_1..y_lambda, p_c] weighted [c_mu w^o_1..c_mu w^o_lambda, c_1].
        rows = np.vstack([y, self.p_c])                                      # (lambda + 1, n)
        row_weights = np.append(self.c_mu * w_o, self.c_1)                   # (lambda + 1,)
        if self.diagonal:
            self.C = decay * self.C + row_weights @ rows ** 2
        else:
            self.C *= decay
            self.C += (rows.T * row_weights) @ rows                          # (n, n)

        # Decomposition C = B diag(D^2) B^T: every generation for the diagonal, lazily for the full C.
        if self.diagonal:
            self.D = np.sqrt(self.C)
        elif self.generation - self.eigen_generation >= self.eigen_interval:
            self._decompose()

    def _decompose(self) -> None:
        """B, D from the symmetrised C (eigenvalues floored at 1e-20 of the largest)."""
        self.C = np.triu(self.C) + np.triu(self.C, 1).T                      # enforce symmetry exactly
        eigenvalues, self.B = np.linalg.eigh(self.C)
        self.D = np.sqrt(np.maximum(eigenvalues, 1e-20 * eigenvalues.max()))
        self.eigen_generation = self.generation

    # -- stopping helpers ---------------------------------------------------------------------------

    @property
    def condition_number(self) -> float:
        """Condition number of C as of the last decomposition: (max D / min D)^2."""
        return float((self.D.max() / self.D.min()) ** 2)

    @property
    def stds(self) -> np.ndarray:
        """Standard deviations of the sample distribution per coordinate, sigma sqrt(diag C): (n,)."""
        return self.sigma * np.sqrt(self.C if self.diagonal else np.diag(self.C))

    def stop(self, *, ftarget: float | None = None, max_generations: int | None = None,
             tolx: float = 1e-12, max_condition: float = 1e14) -> dict[str, float]:
        """The stopping conditions met, name -> value (empty if none): `ftarget` (best fitness reached
        it, in the caller's sign), `max_generations`, `tolx` (sigma * max(sqrt(diag C), |p_c|) below it),
        `condition` (condition number of C above `max_condition`)."""
        met: dict[str, float] = {}
        if ftarget is not None and (self.best_fitness >= ftarget if self.maximize else self.best_fitness <= ftarget):
            met["ftarget"] = self.best_fitness
        if max_generations is not None and self.generation >= max_generations:
            met["max_generations"] = self.generation
        spread = self.sigma * max(float(np.sqrt(self.C if self.diagonal else np.diag(self.C)).max()),
                                  float(np.abs(self.p_c).max()))
        if spread < tolx:
            met["tolx"] = spread
        if self.condition_number > max_condition:
            met["condition"] = self.condition_number
        return met

    # -- the state as arrays ------------------------------------------------------------------------

    def state_arrays(self) -> dict[str, np.ndarray]:
        """The complete state as NumPy arrays (no object dtype: `np.savez` and `allow_pickle=False` work).

        Keys: `format` () str; settings `n`, `lambda_`, `mu` () int64, `diagonal`, `maximize`, `active`
        () bool; `mean` (n,), `sigma` (), `C` (n, n) or (n,), `B` (n, n) or (0, 0) in diagonal mode,
        `D` (n,), `p_sigma` (n,), `p_c` (n,), `best_x` (n,), `best_fitness` () float64; `generation`,
        `evaluations`, `eigen_generation` () int64; `rng_state` () str, the JSON of
        `rng.bit_generator.state`.
        """
        return {
            "format": np.array(STATE_FORMAT),
            "n": np.array(self.n, np.int64), "lambda_": np.array(self.lambda_, np.int64),
            "mu": np.array(self.mu, np.int64), "diagonal": np.array(self.diagonal),
            "maximize": np.array(self.maximize), "active": np.array(self.active),
            "mean": self.mean.copy(), "sigma": np.array(self.sigma), "C": self.C.copy(), "B": self.B.copy(),
            "D": self.D.copy(), "p_sigma": self.p_sigma.copy(), "p_c": self.p_c.copy(),
            "generation": np.array(self.generation, np.int64), "evaluations": np.array(self.evaluations, np.int64),
            "eigen_generation": np.array(self.eigen_generation, np.int64),
            "best_x": self.best_x.copy(), "best_fitness": np.array(self.best_fitness),
            "rng_state": np.array(json.dumps(self.rng.bit_generator.state)),
        }

    @classmethod
    def from_state_arrays(cls, arrays: Mapping[str, np.ndarray]) -> CMAES:
        """Rebuild an optimizer from `state_arrays()` (or an `np.load`ed `.npz` of it); its next `ask`
        and `tell` are bit-identical to those of the optimizer that was saved. A missing key or one of
        the wrong shape raises ValueError naming it."""
        missing = sorted(set(cls._STATE_KEYS) - set(arrays))
        if missing:
            raise ValueError(f"CMAES.from_state_arrays: missing {missing}")
        if str(arrays["format"][()]) != STATE_FORMAT:
            raise ValueError(f"CMAES.from_state_arrays: format {arrays['format'][()]!r}, expected {STATE_FORMAT!r}")
        state = json.loads(str(arrays["rng_state"][()]))
        bit_generator = getattr(np.random, state["bit_generator"])()
        bit_generator.state = state
        self = cls.__new__(cls)
        self.rng = np.random.Generator(bit_generator)
        self._set_strategy_parameters(int(arrays["n"]), int(arrays["lambda_"]), int(arrays["mu"]),
                                      bool(arrays["diagonal"]), bool(arrays["maximize"]), bool(arrays["active"]))
        n = self.n
        shapes = {"mean": (n,), "sigma": (), "C": (n,) if self.diagonal else (n, n),
                  "B": (0, 0) if self.diagonal else (n, n), "D": (n,), "p_sigma": (n,), "p_c": (n,),
                  "best_x": (n,), "best_fitness": ()}
        for key, shape in shapes.items():
            value = np.array(arrays[key], dtype=np.float64)
            if value.shape != shape:
                raise ValueError(f"CMAES.from_state_arrays: {key!r} has shape {value.shape}, expected {shape}")
            setattr(self, key, value if shape else float(value))
        self.generation, self.evaluations = int(arrays["generation"]), int(arrays["evaluations"])
        self.eigen_generation = int(arrays["eigen_generation"])
        return self

    _STATE_KEYS = ("format", "n", "lambda_", "mu", "diagonal", "maximize", "active", "mean", "sigma", "C", "B",
                   "D", "p_sigma", "p_c", "generation", "evaluations", "eigen_generation", "best_x",
                   "best_fitness", "rng_state")
