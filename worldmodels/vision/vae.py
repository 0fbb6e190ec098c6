"""Vision: the convolutional VAE of World Models (thesis 3.1.2; Ha and Schmidhuber 2018, A.1), and its
loss, which Pommerman's dense Visions (`worldmodels.vision.dense`) share.

Encoder: four 4x4 convolutions with stride 2 and ReLU (32, 64, 128, 256 channels) take a 64x64x3
frame to 2x2x256 = 1024 features, and two dense layers give the mean `mu` and log-variance
`logvar` of z. Decoder: a dense layer from z to 1024 features, read as a 1x1x1024 image, then
transposed convolutions with kernels 5, 5, 6, 6 and stride 2 (128, 64, 32, 3 channels; ReLU, and a
sigmoid last) back to 64x64x3.

Loss: the squared error summed over pixels plus the KL divergence from N(0, I), the KL floored at
`kl_tolerance * z_dim` ("free bits": below it the KL costs nothing, so the codes keep information).

Every Vision has the same interface: `encode(x) -> (mu, logvar)`, `decode(z)`, `forward(x, generator)
-> (reconstruction, mu, logvar)`, `variational`, `autocast_bf16` (whether bf16 autocast pays off), and
`frames_to_tensor` / `tensor_to_frames` / `frames_to_images` between its input tensors and the
rollouts' frames (uint8) and images of them; `worldmodels.vision.files` builds, saves and loads any
of them.
"""

from __future__ import annotations

import torch
from torch import nn


def frames_to_tensor(frames, device: torch.device | str = "cpu") -> torch.Tensor:
    """uint8 frames (B, 64, 64, 3) -> float (B, 3, 64, 64) in [0, 1], channels-last in memory."""
    x = torch.as_tensor(frames, device=device).permute(0, 3, 1, 2).float().div_(255.0)
    return x.contiguous(memory_format=torch.channels_last)


def tensor_to_frames(x: torch.Tensor):
    """float (B, 3, 64, 64) in [0, 1] -> uint8 frames (B, 64, 64, 3) as a NumPy array."""
    return (x.detach().float().clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()


def reparameterize(mu: torch.Tensor, logvar: torch.Tensor, generator: torch.Generator | None = None):
    """z = mu + sigma * eps, eps ~ N(0, I)."""
    eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
    return mu + torch.exp(0.5 * logvar) * eps


class ConvVAE(nn.Module):
    """The World Models ConvVAE; 4,348,547 parameters for z_dim 32, 4,446,915 for 64."""

    variational = True
    autocast_bf16 = True  # bf16 autocast trains it ~2.5x faster on CPUs with bf16 units (docs/stages.md)
    encode_batch = 64  # frames per call when encoding latents: on one CPU thread 256 took 1.25x as long
    frames_to_tensor = staticmethod(frames_to_tensor)
    tensor_to_frames = staticmethod(tensor_to_frames)
    frames_to_images = staticmethod(lambda frames: frames)  # the frames are images already

    def __init__(self, z_dim: int = 32):
        super().__init__()
        self.z_dim = z_dim
        self.encoder = nn.Sequential(
            nn.Conv2d(3, 32, 4, stride=2), nn.ReLU(),  # (32, 31, 31)
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),  # (64, 14, 14)
            nn.Conv2d(64, 128, 4, stride=2), nn.ReLU(),  # (128, 6, 6)
            nn.Conv2d(128, 256, 4, stride=2), nn.ReLU(),  # (256, 2, 2)
            nn.Flatten(),  # (1024,)
        )
        self.fc_mu = nn.Linear(1024, z_dim)
        self.fc_logvar = nn.Linear(1024, z_dim)
        self.fc_decode = nn.Linear(z_dim, 1024)
        self.deconv1 = nn.ConvTranspose2d(1024, 128, 5, stride=2)  # (128, 5, 5)
        self.decoder = nn.Sequential(
            nn.ReLU(),
            nn.ConvTranspose2d(128, 64, 5, stride=2), nn.ReLU(),  # (64, 13, 13)
            nn.ConvTranspose2d(64, 32, 6, stride=2), nn.ReLU(),  # (32, 30, 30)
            nn.ConvTranspose2d(32, 3, 6, stride=2), nn.Sigmoid(),  # (3, 64, 64)
        )

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`x` (B, 3, 64, 64) in [0, 1] -> `mu`, `logvar` (B, z)."""
        features = self.encoder(x)
        return self.fc_mu(features), self.fc_logvar(features)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """`z` (B, z) -> frames (B, 3, 64, 64) in [0, 1]."""
        h = self.fc_decode(z)  # (B, 1024)
        # The first transposed convolution sees a 1x1 input, so it is one matrix product:
        # out[b, o, i, j] = sum_c h[b, c] W[c, o, i, j] + bias[o]. As a matmul it runs about 1.5x
        # faster on CPU than the convolution routine (docs/stages.md, Stage 2's deviations), with the
        # same parameters.
        weight = self.deconv1.weight  # (1024, 128, 5, 5)
        out = (h @ weight.flatten(1)).view(-1, 128, 5, 5) + self.deconv1.bias.view(1, 128, 1, 1)
        return self.decoder(out)

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None):
        """`x` (B, 3, 64, 64) -> reconstruction (B, 3, 64, 64), `mu`, `logvar` (B, z)."""
        mu, logvar = self.encode(x)
        return self.decode(reparameterize(mu, logvar, generator)), mu, logvar


def vae_loss(x: torch.Tensor, reconstruction: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor,
             kl_tolerance: float = 0.5, variational: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World Models' VAE loss; returns (loss, reconstruction loss, KL), each a batch mean.

    reconstruction = sum over the values of a frame (pixels or state values) of (x - x')^2;
    KL = -1/2 sum_j (1 + logvar_j - mu_j^2 - exp(logvar_j)), floored at kl_tolerance * z_dim;
    an autoencoder (`variational=False`) has the reconstruction term alone (its KL is 0).
    """
    z_dim = mu.shape[-1]
    r_loss = (x.float() - reconstruction.float()).pow(2).flatten(1).sum(1).mean()
    if not variational:
        return r_loss, r_loss, torch.zeros_like(r_loss)
    kl = -0.5 * (1 + logvar.float() - mu.float().pow(2) - logvar.float().exp()).sum(1)
    kl_loss = torch.clamp(kl, min=kl_tolerance * z_dim).mean()
    return r_loss + kl_loss, r_loss, kl_loss


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
