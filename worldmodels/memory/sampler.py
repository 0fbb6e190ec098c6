"""Sampling z_{t+1} from the mixture (thesis 3.1.3, Algorithm 2), compiled with Numba.

The thesis found sampling the bottleneck of the dream and compiled it with Numba. Here one call
samples every dimension of a whole batch. The random numbers are drawn beforehand (`uniforms` for
Algorithm 2's mixture choice, `normals` for the Gaussian), so a sample is a pure function of them:
seeded, and testable against a reference.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, fastmath=True)
def _sample(logpi, mu, logsigma, uniforms, normals, temperature, out):  # pragma: no cover - compiled
    batch, z_dim, mixtures = mu.shape
    shared = logpi.shape[1] == 1  # per_mixture layout: one choice for the whole vector
    scale = np.sqrt(temperature)
    inverse = 1.0 / temperature
    coefficients = np.empty(mixtures)
    choice = np.empty(z_dim, np.int64)
    for b in range(batch):
        for d in range(logpi.shape[1]):
            # Coefficients with temperature: softmax(logpi / tau), computed stably.
            top = -np.inf
            for m in range(mixtures):
                top = max(top, logpi[b, d, m] * inverse)
            total = 0.0
            for m in range(mixtures):
                coefficients[m] = np.exp(logpi[b, d, m] * inverse - top)
                total += coefficients[m]
            # Algorithm 2: the first mixture whose cumulative coefficient reaches r.
            r = uniforms[b, d] * total
            cumulative = 0.0
            index = mixtures - 1  # guards against rounding leaving r above the last sum
            for m in range(mixtures):
                cumulative += coefficients[m]
                if r <= cumulative:
                    index = m
                    break
            choice[d] = index
        for d in range(z_dim):
            k = choice[0] if shared else choice[d]
            out[b, d] = mu[b, d, k] + np.exp(logsigma[b, d, k]) * scale * normals[b, d]
    return out


def sample_mixture(logpi: np.ndarray, mu: np.ndarray, logsigma: np.ndarray, uniforms: np.ndarray,
                   normals: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """Sample z from a batch of mixtures.

    Args:
      logpi: `(B, z, M)` (per_dimension) or `(B, 1, M)` (per_mixture) log coefficients (any
        normalisation: they are renormalised after dividing by the temperature).
      mu, logsigma: `(B, z, M)` means and log standard deviations.
      uniforms: `(B, z)` or `(B, 1)` (matching `logpi`) draws from U[0, 1), one per mixture choice.
      normals: `(B, z)` draws from N(0, 1).
      temperature: tau > 0; coefficients become softmax(logpi / tau), sigma becomes sigma * sqrt(tau).

    Returns:
      `(B, z)` float64 samples.
    """
    logpi, mu, logsigma = (np.ascontiguousarray(a, np.float64) for a in (logpi, mu, logsigma))
    uniforms, normals = np.ascontiguousarray(uniforms, np.float64), np.ascontiguousarray(normals, np.float64)
    batch, z_dim, mixtures = mu.shape
    if logsigma.shape != mu.shape or logpi.shape not in ((batch, z_dim, mixtures), (batch, 1, mixtures)):
        raise ValueError(f"sample_mixture: shapes logpi {logpi.shape}, mu {mu.shape}, logsigma {logsigma.shape}")
    if uniforms.shape != logpi.shape[:2] or normals.shape != (batch, z_dim):
        raise ValueError(f"sample_mixture: uniforms {uniforms.shape} must be {logpi.shape[:2]}, "
                         f"normals {normals.shape} must be {(batch, z_dim)}")
    if not temperature > 0:
        raise ValueError(f"sample_mixture: temperature must be positive, got {temperature}")
    return _sample(logpi, mu, logsigma, uniforms, normals, float(temperature), np.empty((batch, z_dim)))


def draw(rng: np.random.Generator, batch: int, z_dim: int, shared: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The random numbers of one `sample_mixture` call: uniforms `(B, z or 1)` and normals `(B, z)`."""
    return rng.random((batch, 1 if shared else z_dim)), rng.standard_normal((batch, z_dim))
