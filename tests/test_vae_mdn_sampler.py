"""The Vision's ConvVAE, the MDN head and loss, and the Numba mixture sampler."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from worldmodels.memory.mdn import MDNHead, Mixture, apply_temperature, mdn_nll
from worldmodels.memory.sampler import draw, sample_mixture
from worldmodels.vision.vae import ConvVAE, frames_to_tensor, parameter_count, tensor_to_frames, vae_loss

# ---------------------------------------------------------------------------------------- ConvVAE

@pytest.mark.parametrize("z_dim, count", [(32, 4_348_547), (64, 4_446_915)])
def test_conv_vae_parameter_counts(z_dim, count):
    assert parameter_count(ConvVAE(z_dim)) == count


def test_conv_vae_shapes_and_layers():
    vae = ConvVAE(16)
    x = torch.rand(3, 3, 64, 64)
    reconstruction, mu, logvar = vae(x)
    assert reconstruction.shape == (3, 3, 64, 64) and mu.shape == logvar.shape == (3, 16)
    assert 0 <= reconstruction.min() and reconstruction.max() <= 1  # sigmoid output
    convs = [m for m in vae.encoder if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == \
        [(32, (4, 4), (2, 2)), (64, (4, 4), (2, 2)), (128, (4, 4), (2, 2)), (256, (4, 4), (2, 2))]
    deconvs = [vae.deconv1] + [m for m in vae.decoder if isinstance(m, torch.nn.ConvTranspose2d)]
    assert [(d.out_channels, d.kernel_size[0]) for d in deconvs] == [(128, 5), (64, 5), (32, 6), (3, 6)]


def test_decoder_matmul_equals_the_transposed_convolution():
    vae = ConvVAE(8).double()
    z = torch.randn(4, 8, dtype=torch.float64)
    h = vae.fc_decode(z).view(4, 1024, 1, 1)
    assert torch.allclose(vae.decode(z), vae.decoder(vae.deconv1(h)), atol=1e-12)


def test_vae_loss_against_a_direct_computation():
    torch.manual_seed(0)
    x, y = torch.rand(5, 3, 64, 64), torch.rand(5, 3, 64, 64)
    mu, logvar = torch.randn(5, 4) * 2, torch.randn(5, 4)
    loss, r_loss, kl_loss = vae_loss(x, y, mu, logvar, kl_tolerance=0.5)
    direct_r = sum(float(((x[i] - y[i]) ** 2).sum()) for i in range(5)) / 5
    kls = [sum(-0.5 * (1 + float(logvar[i, j]) - float(mu[i, j]) ** 2 - math.exp(float(logvar[i, j])))
               for j in range(4)) for i in range(5)]
    direct_kl = sum(max(k, 0.5 * 4) for k in kls) / 5
    assert r_loss.item() == pytest.approx(direct_r, rel=1e-5)
    assert kl_loss.item() == pytest.approx(direct_kl, rel=1e-5)
    assert loss.item() == pytest.approx(direct_r + direct_kl, rel=1e-5)


def test_the_kl_floor_stops_its_gradient():
    mu = torch.zeros(2, 4, requires_grad=True)
    logvar = torch.zeros(2, 4, requires_grad=True)  # KL = 0 < floor
    _, _, kl = vae_loss(torch.zeros(2, 3, 64, 64), torch.zeros(2, 3, 64, 64), mu, logvar, kl_tolerance=0.5)
    kl.backward()
    assert kl.item() == 2.0 and mu.grad.abs().sum() == 0 and logvar.grad.abs().sum() == 0


def test_frames_round_trip_through_tensors():
    frames = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    assert (tensor_to_frames(frames_to_tensor(frames)) == frames).all()


# ------------------------------------------------------------------------------------ MDN and loss

def direct_nll_per_dimension(logpi, mu, logsigma, z) -> float:
    """-sum_d log sum_m pi N(z_d), with plain floats."""
    total = 0.0
    for d in range(z.shape[0]):
        p = sum(math.exp(logpi[d, m]) * math.exp(-0.5 * ((z[d] - mu[d, m]) / math.exp(logsigma[d, m])) ** 2)
                / (math.sqrt(2 * math.pi) * math.exp(logsigma[d, m])) for m in range(mu.shape[1]))
        total -= math.log(p)
    return total


def direct_nll_per_mixture(logpi, mu, logsigma, z) -> float:
    p = 0.0
    for m in range(mu.shape[1]):
        density = 1.0
        for d in range(z.shape[0]):
            sigma = math.exp(logsigma[d, m])
            density *= math.exp(-0.5 * ((z[d] - mu[d, m]) / sigma) ** 2) / (math.sqrt(2 * math.pi) * sigma)
        p += math.exp(logpi[0, m]) * density
    return -math.log(p)


@pytest.mark.parametrize("layout, direct", [("per_dimension", direct_nll_per_dimension),
                                            ("per_mixture", direct_nll_per_mixture)])
def test_mdn_loss_against_a_direct_computation(layout, direct):
    torch.manual_seed(1)
    head = MDNHead(7, z_dim=3, mixtures=4, layout=layout).double()
    features = torch.randn(2, 5, 7, dtype=torch.float64)  # (T, B, F)
    target = torch.randn(2, 5, 3, dtype=torch.float64)
    mixture = head(features)
    assert mixture.mu.shape == (2, 5, 3, 4)
    assert mixture.logpi.shape == ((2, 5, 3, 4) if layout == "per_dimension" else (2, 5, 1, 4))
    nll = mdn_nll(mixture, target)
    assert nll.shape == (2, 5)
    for t in range(2):
        for b in range(5):
            expected = direct(mixture.logpi[t, b].detach().numpy(), mixture.mu[t, b].detach().numpy(),
                              mixture.logsigma[t, b].detach().numpy(), target[t, b].numpy())
            assert nll[t, b].item() == pytest.approx(expected, rel=1e-10)


def test_mdn_head_sizes():
    assert MDNHead(256, 32, 5).linear.out_features == 3 * 5 * 32  # per dimension
    assert MDNHead(256, 32, 5, "per_mixture").linear.out_features == 5 + 2 * 5 * 32


def test_mdn_loss_is_finite_far_from_the_mixture():
    mixture = Mixture(torch.log(torch.full((1, 2, 3), 1 / 3)), torch.zeros(1, 2, 3), torch.full((1, 2, 3), -3.0))
    nll = mdn_nll(mixture, torch.full((1, 2), 50.0))
    assert torch.isfinite(nll).all() and nll.item() > 1e5


def test_an_mdn_learns_a_known_three_component_mixture():
    rng = np.random.default_rng(0)
    weights, means, sigmas = np.array([0.2, 0.5, 0.3]), np.array([-4.0, 0.0, 5.0]), np.array([0.5, 1.0, 0.7])
    k = rng.choice(3, size=6000, p=weights)
    target = torch.tensor(rng.normal(means[k], sigmas[k]), dtype=torch.float32).unsqueeze(-1)
    torch.manual_seed(0)
    head = MDNHead(1, z_dim=1, mixtures=3)
    with torch.no_grad():  # start the means apart, as any sensible initialisation would
        head.linear.bias[3:6] = torch.tensor([-1.0, 0.0, 1.0])
    optimiser = torch.optim.Adam(head.parameters(), lr=0.05)
    features = torch.ones(len(target), 1)
    for _ in range(600):
        loss = mdn_nll(head(features), target).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    mixture = head(features[:1])
    order = mixture.mu[0, 0].argsort()
    learned_w = mixture.logpi[0, 0].exp()[order].detach().numpy()
    learned_mu = mixture.mu[0, 0][order].detach().numpy()
    learned_sigma = mixture.logsigma[0, 0].exp()[order].detach().numpy()
    assert np.allclose(learned_w, weights, atol=0.03)
    assert np.allclose(learned_mu, means, atol=0.15)
    assert np.allclose(learned_sigma, sigmas, atol=0.1)


def test_temperature_flattens_coefficients_and_widens_sigma():
    mixture = Mixture(torch.log(torch.tensor([[[0.7, 0.2, 0.1]]])), torch.zeros(1, 1, 3), torch.zeros(1, 1, 3))
    hot = apply_temperature(mixture, 4.0)
    assert torch.allclose(hot.logpi.exp().sum(-1), torch.ones(1, 1))
    assert hot.logpi.exp()[0, 0, 0] < 0.7 and torch.allclose(hot.logsigma.exp(), torch.full((1, 1, 3), 2.0))


# -------------------------------------------------------------------------------------- the sampler

def reference_sample(logpi, mu, logsigma, uniforms, normals, temperature):
    """Algorithm 2 with NumPy, one (sample, dimension) at a time."""
    batch, z_dim, mixtures = mu.shape
    out = np.empty((batch, z_dim))
    for b in range(batch):
        for d in range(z_dim):
            row = 0 if logpi.shape[1] == 1 else d
            pi = np.exp(logpi[b, row] / temperature)
            pi /= pi.sum()
            r, total, index = uniforms[b, row], 0.0, mixtures - 1
            for m in range(mixtures):
                total += pi[m]
                if r <= total:
                    index = m
                    break
            out[b, d] = mu[b, d, index] + np.exp(logsigma[b, d, index]) * np.sqrt(temperature) * normals[b, d]
    return out


def random_mixture(rng, batch, z_dim, mixtures, shared=False):
    logpi = np.log(rng.dirichlet(np.ones(mixtures), (batch, 1 if shared else z_dim)))
    return logpi, rng.normal(size=(batch, z_dim, mixtures)) * 3, rng.normal(size=(batch, z_dim, mixtures)) * 0.3


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("temperature", [1.0, 0.5, 1.15])
def test_sampler_equals_the_reference_given_the_same_draws(shared, temperature):
    rng = np.random.default_rng(3)
    logpi, mu, logsigma = random_mixture(rng, 7, 5, 4, shared)
    uniforms, normals = draw(rng, 7, 5, shared)
    ours = sample_mixture(logpi, mu, logsigma, uniforms, normals, temperature)
    assert np.allclose(ours, reference_sample(logpi, mu, logsigma, uniforms, normals, temperature), atol=1e-12)


def test_sampler_distribution_matches_the_mixture():
    """Component frequencies (chi-square) and the mean and variance of many samples of one mixture."""
    rng = np.random.default_rng(4)
    n = 40_000
    pi = np.array([0.1, 0.6, 0.3])
    means, sigmas = np.array([-5.0, 0.0, 4.0]), np.array([0.2, 0.5, 0.3])
    logpi = np.broadcast_to(np.log(pi), (n, 1, 3))
    mu, logsigma = np.broadcast_to(means, (n, 1, 3)), np.broadcast_to(np.log(sigmas), (n, 1, 3))
    for tau in (1.0, 2.0):
        uniforms, normals = draw(rng, n, 1)
        z = sample_mixture(logpi, mu, logsigma, uniforms, normals, tau)[:, 0]
        tempered = pi ** (1 / tau) / (pi ** (1 / tau)).sum()
        # Which component produced each sample is plain from the well-separated means.
        counts = np.bincount(np.digitize(z, [-2.5, 2.0]), minlength=3)
        chi2 = (((counts - n * tempered) ** 2) / (n * tempered)).sum()
        assert chi2 < 13.8  # chi-square with 2 degrees of freedom, p = 0.001
        mean = (tempered * means).sum()
        var = (tempered * (sigmas ** 2 * tau + means ** 2)).sum() - mean ** 2
        assert abs(z.mean() - mean) < 4 * math.sqrt(var / n)
        assert z.var() == pytest.approx(var, rel=0.03)


def test_sampler_validates_shapes_and_temperature():
    rng = np.random.default_rng(5)
    logpi, mu, logsigma = random_mixture(rng, 2, 3, 4)
    uniforms, normals = draw(rng, 2, 3)
    with pytest.raises(ValueError, match="uniforms"):
        sample_mixture(logpi, mu, logsigma, uniforms[:, :1], normals)
    with pytest.raises(ValueError, match="temperature"):
        sample_mixture(logpi, mu, logsigma, uniforms, normals, 0.0)
