"""Vision for Pommerman: the dense VAE and AE of thesis 4.3.1.2 (Tables 4.8, 4.9).

Pommerman's frames are not pixels but the 375 integers of one observation (`envs/pommerman/frame.py`),
so the Vision is a stack of dense layers. `DenseVision(z_dim, hidden_dims, variational)`:

    encoder   375 -> hidden_dims[0] -> ... -> hidden_dims[-1]   (dense, ReLU)
              -> mu (z_dim); the VAE also -> logvar (z_dim)
    decoder   z -> hidden_dims[-1] -> ... -> hidden_dims[0]      (dense, ReLU)
              -> 375 (dense, sigmoid)

The dense VAE of Table 4.8 has one hidden layer of 512 and z of 16: 410,007 parameters. The AE of
Table 4.9 has hidden layers 2048 -> 1024 and z of 16, and no logvar layer: "the outputs from the
encoder are not the mu and sigma for a Gaussian distribution from which z is sampled, but the
encoded z vector directly" (4.3.1.2): 5,769,607 parameters.

The AE keeps the ConvVAE's interface, so that stages 3-5 use it unchanged: `encode` returns its code
as `mu` and the constant `AE_LOGVAR` as `logvar`. Sampling z = mu + exp(logvar / 2) eps then gives
z = mu exactly (exp(-5,000) is 0 in float32 and float64), while every stored value stays finite.

Input scaling: each field of the frame is mapped to [0, 1] by its range in the game's rules,
x = (s - low) / (high - low) (`worldmodels.data.state_frames.scale`, which the no-vision Models share;
the teammate 10..13 becomes 0, 1/3, 2/3, 1). The decoder's sigmoid output is mapped back, rounded to
the nearest integer and clipped to the field's range (`tensor_to_states`).

Loss (`worldmodels.vision.vae.vae_loss`): the VAE's is the ConvVAE's, the squared error summed over
the 375 scaled values plus the KL divergence floored at `kl_tolerance * z_dim`; the AE's is the
squared error alone.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import torch
from torch import nn

from envs.pommerman import FRAME_SIZE
from worldmodels.data.state_frames import board_images, decode, scale
from worldmodels.vision.vae import reparameterize

AE_LOGVAR = -1e4  # the AE's logvar: sigma = exp(-5,000) = 0, so a sampled z is the code itself


def states_to_tensor(states, device: torch.device | str = "cpu") -> torch.Tensor:
    """uint8 frames (B, 375) -> float (B, 375) in [0, 1]: x = (s - low) / (high - low) per field."""
    return torch.as_tensor(scale(states), device=device)


def tensor_to_states(x: torch.Tensor) -> np.ndarray:
    """float (B, 375) -> uint8 frames (B, 375): s = low + x (high - low), rounded and clipped to the field."""
    return decode(x.detach().float().cpu().numpy()).astype(np.uint8)


def _dense(sizes, last: nn.Module | None = None) -> list[nn.Module]:
    """Dense layers through `sizes`, ReLU after each, `last` instead of the final ReLU if given."""
    layers: list[nn.Module] = []
    for a, b in pairwise(sizes):
        layers += [nn.Linear(a, b), nn.ReLU()]
    if last is not None:
        layers[-1] = last
    return layers


class DenseVision(nn.Module):
    """The dense VAE of Table 4.8, or with `variational=False` the dense AE of Table 4.9."""

    encode_batch = 256  # frames per call when encoding latents (a frame is 375 numbers)

    def __init__(self, z_dim: int = 16, hidden_dims: tuple[int, ...] = (512,), variational: bool = True,
                 input_dim: int = FRAME_SIZE):
        super().__init__()
        self.z_dim = z_dim
        self.variational = variational
        self.encoder = nn.Sequential(*_dense((input_dim, *hidden_dims)))  # (B, hidden_dims[-1])
        self.fc_mu = nn.Linear(hidden_dims[-1], z_dim)
        self.fc_logvar = nn.Linear(hidden_dims[-1], z_dim) if variational else None
        self.decoder = nn.Sequential(*_dense((z_dim, *reversed(hidden_dims))),
                                     *_dense((hidden_dims[0], input_dim), nn.Sigmoid()))  # (B, 375)

    autocast_bf16 = False  # its small matrix products run 2-30x slower in bf16 on the CPU (docs/stages.md)
    frames_to_tensor = staticmethod(states_to_tensor)
    tensor_to_frames = staticmethod(tensor_to_states)
    frames_to_images = staticmethod(board_images)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`x` (B, 375) in [0, 1] -> `mu`, `logvar` (B, z); the AE's code is `mu`, its `logvar` AE_LOGVAR."""
        features = self.encoder(x)
        mu = self.fc_mu(features)
        if not self.variational:
            return mu, torch.full_like(mu, AE_LOGVAR)
        return mu, self.fc_logvar(features)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """`z` (B, z) -> frames (B, 375) in [0, 1]."""
        return self.decoder(z)

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None):
        """`x` (B, 375) -> reconstruction (B, 375), `mu`, `logvar` (B, z); the VAE decodes a sampled z."""
        mu, logvar = self.encode(x)
        z = reparameterize(mu, logvar, generator) if self.variational else mu  # z = mu + sigma * eps
        return self.decode(z), mu, logvar
