"""The mixture density network head and its loss (thesis 2.2, 3.1.3, eq. 3.1; Bishop 1994).

For each of the `z` dimensions of the next latent, the head outputs the parameters of a mixture of
`M` Gaussians: log mixing coefficients `logpi`, means `mu` and log standard deviations
`logsigma`. Two layouts of the coefficients (thesis Figure 3.3):

- `per_dimension` (b, the thesis's and World Models' choice): each dimension has its own M
  coefficients, so each dimension is an independent 1-D mixture; `logpi` is (..., z, M).
- `per_mixture` (a): M coefficients shared by all dimensions, so z is one mixture of M diagonal
  Gaussians; `logpi` is (..., 1, M).

Shapes below: `...` is any batch shape (T, B) or (B,).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)
LAYOUTS = ("per_dimension", "per_mixture")


class Mixture(NamedTuple):
    """Mixture parameters: `logpi` (..., z or 1, M), normalised over M; `mu`, `logsigma` (..., z, M)."""

    logpi: torch.Tensor
    mu: torch.Tensor
    logsigma: torch.Tensor


class MDNHead(nn.Module):
    """A linear layer from features to the mixture parameters of a z-dimensional target."""

    def __init__(self, in_features: int, z_dim: int, mixtures: int, layout: str = "per_dimension"):
        super().__init__()
        if layout not in LAYOUTS:
            raise ValueError(f"MDNHead: layout must be one of {LAYOUTS}, got {layout!r}")
        self.z_dim, self.mixtures, self.layout = z_dim, mixtures, layout
        coefficients = z_dim * mixtures if layout == "per_dimension" else mixtures
        self.coefficients = coefficients
        self.linear = nn.Linear(in_features, coefficients + 2 * z_dim * mixtures)

    def forward(self, features: torch.Tensor) -> Mixture:
        """`features` (..., F) -> Mixture."""
        out = self.linear(features)
        batch = out.shape[:-1]
        logits, mu, logsigma = out.split([self.coefficients, self.z_dim * self.mixtures,
                                          self.z_dim * self.mixtures], dim=-1)
        logits = logits.reshape(*batch, -1, self.mixtures)  # (..., z or 1, M)
        return Mixture(F.log_softmax(logits, dim=-1), mu.reshape(*batch, self.z_dim, self.mixtures),
                       logsigma.reshape(*batch, self.z_dim, self.mixtures))


def gaussian_log_prob(x: torch.Tensor, mu: torch.Tensor, logsigma: torch.Tensor) -> torch.Tensor:
    """log N(x; mu, sigma^2), elementwise."""
    return -0.5 * ((x - mu) * torch.exp(-logsigma)).pow(2) - logsigma - LOG_SQRT_2PI


def mdn_nll(mixture: Mixture, target: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of `target` (..., z) under `mixture`, per sample: (...).

    per_dimension: -sum_d log sum_m pi_dm N(z_d; mu_dm, sigma_dm)   (eq. 3.1 for each dimension)
    per_mixture:   -log sum_m pi_m prod_d N(z_d; mu_dm, sigma_dm)
    Both use log-sum-exp over the mixtures, so no probability underflows. Not reduced over the batch.
    """
    log_prob = gaussian_log_prob(target.unsqueeze(-1), mixture.mu, mixture.logsigma)  # (..., z, M)
    if mixture.logpi.shape[-2] == 1:  # per_mixture: one coefficient for the whole vector
        return -torch.logsumexp(mixture.logpi[..., 0, :] + log_prob.sum(-2), dim=-1)
    return -torch.logsumexp(mixture.logpi + log_prob, dim=-1).sum(-1)


def apply_temperature(mixture: Mixture, temperature: float) -> Mixture:
    """World Models' temperature: coefficients softmax(logits / tau), standard deviations * sqrt(tau)."""
    if temperature == 1.0:
        return mixture
    return Mixture(F.log_softmax(mixture.logpi / temperature, dim=-1), mixture.mu,
                   mixture.logsigma + 0.5 * math.log(temperature))
