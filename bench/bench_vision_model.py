"""Benchmarks of stages 2 and 3: VAE training, MDN-RNN training and the Numba sampler.

Prints VAE training frames/s (fp32 and bf16 autocast; the fused Adam the stages use against torch's
default, paired), MDN-RNN training sequence-timesteps/s for an LSTM-512 and a DNC (N=256, W=64,
R=4, hidden 512), the time one thesis-size epoch (10,000 rollouts of about 500 steps) would take at
those rates, and the Numba sampler against a per-sample Python loop and a vectorised NumPy version
(target: at least 50x the loop).

    python bench/bench_vision_model.py [--threads 2] [--batch 32]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from worldmodels.core.devices import adam, autocast, bf16_supported  # noqa: E402
from worldmodels.memory.mdnrnn import MDNRNN, model_loss  # noqa: E402
from worldmodels.memory.sampler import draw, sample_mixture  # noqa: E402
from worldmodels.vision.vae import ConvVAE, vae_loss  # noqa: E402

THESIS_STEPS = 10_000 * 500


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def vae_step(bf16: bool, fused_adam: bool = True, batch: int = 100):
    """One VAE training step on a fixed batch (seed-0 weights), with the stages' Adam (`adam`) or
    torch's default per-tensor one."""
    torch.manual_seed(0)
    vae = ConvVAE(64).to(memory_format=torch.channels_last)
    optimizer = adam(vae.parameters(), 1e-3) if fused_adam else torch.optim.Adam(vae.parameters(), 1e-3)
    x = torch.rand(batch, 3, 64, 64).contiguous(memory_format=torch.channels_last)

    def step():
        with autocast(torch.device("cpu"), bf16):
            reconstruction, mu, logvar = vae(x)
            loss, _, _ = vae_loss(x, reconstruction, mu, logvar)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return step


def vae_rate(bf16: bool, batch: int = 100) -> float:
    return batch / timed(vae_step(bf16, batch=batch), 5)


def paired_adam(rounds: int = 5, batch: int = 100) -> tuple[float, float, float]:
    """Frames/s with torch's default Adam and with the stages' fused one, and the median over
    `rounds` of the per-round ratio (the two timed in turn, five steps each, so both meet the same
    load)."""
    steps = {"default": vae_step(False, False, batch), "fused": vae_step(False, True, batch)}
    times = {name: [] for name in steps}
    for step in steps.values():
        step()  # warm-up
    for r in range(rounds):
        for name in (("default", "fused") if r % 2 == 0 else ("fused", "default")):
            times[name].append(timed(steps[name], 5))
    ratios = sorted(d / f for d, f in zip(times["default"], times["fused"], strict=True))
    return batch / min(times["default"]), batch / min(times["fused"]), ratios[len(ratios) // 2]


def model_rate(model_type: str, batch: int, length: int = 32) -> float:
    torch.manual_seed(0)
    net = MDNRNN(64, 2, 512, 5, model_type=model_type, predict_done=True)
    optimizer = adam(net.parameters(), 1e-3)
    z, a = torch.randn(length + 1, batch, 64), torch.randn(length, batch, 2)
    done, mask = torch.zeros(length, batch, dtype=torch.bool), torch.ones(length, batch, dtype=torch.bool)

    def step():
        prediction, _ = net(z[:-1], a)
        loss, _, _ = model_loss(prediction, z[1:], done, mask)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return batch * length / timed(step, 2 if model_type == "dnc" else 5)


def python_loop_sample(logpi, mu, logsigma, uniforms, normals, tau):
    batch, z_dim, mixtures = mu.shape
    out = np.empty((batch, z_dim))
    for b in range(batch):
        for d in range(z_dim):
            pi = [np.exp(logpi[b, d, m] / tau) for m in range(mixtures)]
            total = sum(pi)
            r, acc, k = uniforms[b, d] * total, 0.0, mixtures - 1
            for m in range(mixtures):
                acc += pi[m]
                if r <= acc:
                    k = m
                    break
            out[b, d] = mu[b, d, k] + np.exp(logsigma[b, d, k]) * np.sqrt(tau) * normals[b, d]
    return out


def numpy_sample(logpi, mu, logsigma, uniforms, normals, tau):
    logits = logpi / tau
    pi = np.exp(logits - logits.max(-1, keepdims=True))
    cumulative = np.cumsum(pi, -1)
    r = uniforms[..., None] * cumulative[..., -1:]
    k = np.minimum((r > cumulative).sum(-1), mu.shape[-1] - 1)[..., None]
    chosen_mu = np.take_along_axis(mu, k, -1)[..., 0]
    chosen_sigma = np.exp(np.take_along_axis(logsigma, k, -1)[..., 0])
    return chosen_mu + chosen_sigma * np.sqrt(tau) * normals


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=32, help="rollouts per MDN-RNN batch")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    print(f"VAE training (z = 64, batch 100, {args.threads} threads):")
    fp32 = vae_rate(False)
    print(f"  fp32                {fp32:8.0f} frames/s")
    if bf16_supported(torch.device("cpu")):
        bf16 = vae_rate(True)
        print(f"  bf16 autocast       {bf16:8.0f} frames/s   ({bf16 / fp32:.1f}x fp32)")
    default, fused, ratio = paired_adam()
    print(f"  fp32, torch's default Adam {default:8.0f} frames/s; the stages' fused Adam {fused:8.0f} frames/s "
          f"(paired rounds: {ratio:.2f}x)")

    print(f"\nMDN-RNN training, hidden 512, batch {args.batch} rollouts, TBPTT chunks of 32:")
    for model_type in ("lstm", "dnc"):
        rate = model_rate(model_type, args.batch)
        print(f"  MDN-{model_type.upper():4}  {rate:10.0f} sequence-timesteps/s; a thesis epoch (10,000 x 500 steps) "
              f"would take {THESIS_STEPS / rate / 3600:6.1f} h")

    rng = np.random.default_rng(0)
    batch, z_dim, mixtures = 512, 64, 5
    logpi = np.log(rng.dirichlet(np.ones(mixtures), (batch, z_dim)))
    mu, logsigma = rng.normal(size=(batch, z_dim, mixtures)), rng.normal(size=(batch, z_dim, mixtures)) * 0.1
    uniforms, normals = draw(rng, batch, z_dim)
    args_ = (logpi, mu, logsigma, uniforms, normals, 1.15)
    numba_t = timed(lambda: sample_mixture(*args_), 50)
    numpy_t = timed(lambda: numpy_sample(*args_), 20)
    loop_t = timed(lambda: python_loop_sample(*args_), 1)
    assert np.allclose(sample_mixture(*args_), numpy_sample(*args_)) and \
        np.allclose(sample_mixture(*args_), python_loop_sample(*args_))
    print(f"\nSampling z for {batch} x {z_dim} dimensions ({mixtures} mixtures), one call:")
    print(f"  Numba               {numba_t * 1e3:8.2f} ms")
    print(f"  NumPy (vectorised)  {numpy_t * 1e3:8.2f} ms   ({numpy_t / numba_t:.1f}x Numba's time)")
    print(f"  Python loop         {loop_t * 1e3:8.2f} ms   ({loop_t / numba_t:.0f}x Numba's time; target >= 50x)")


if __name__ == "__main__":
    main()
