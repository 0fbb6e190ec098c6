"""Stage 3: the MDN-RNN (LSTM and DNC), its loss, and model.py end to end on the smoke tag."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

import model as model_stage
import random_rollouts
import vision
from tests.conftest import assert_same_arrays, interrupted_then_resumed
from worldmodels.core.artefacts import load_npz
from worldmodels.core.errors import UserError
from worldmodels.data.episodes import Episode, episode_batch
from worldmodels.memory.mdn import mdn_nll
from worldmodels.memory.mdnrnn import MDNRNN, load_model, model_loss

SMOKE = ["--tag", "smoke/DoomTakeCover", "--cores", "1"]
TINY = dict(hidden_dim=12, mixtures=3, memory_slots=7, memory_width=5, read_heads=2)


@pytest.mark.parametrize("model_type", ["lstm", "dnc"])
@pytest.mark.parametrize("layout", ["per_dimension", "per_mixture"])
def test_one_step_and_sequence_outputs_agree(model_type, layout):
    torch.manual_seed(0)
    net = MDNRNN(4, 2, model_type=model_type, layout=layout, predict_done=True, **TINY).double()
    z, a = torch.randn(9, 3, 4, dtype=torch.float64), torch.randn(9, 3, 2, dtype=torch.float64)
    whole, final = net(z, a)
    state, steps = None, []
    for t in range(9):
        prediction, state = net.step(z[t], a[t], state)
        steps.append(prediction)
    for name in ("logpi", "mu", "logsigma"):
        stacked = torch.stack([getattr(p.mixture, name) for p in steps])
        assert torch.allclose(stacked, getattr(whole.mixture, name), atol=1e-12)
    assert torch.allclose(torch.stack([p.done_logit for p in steps]), whole.done_logit, atol=1e-12)
    assert torch.allclose(state.h, final.h) and torch.allclose(state.c, final.c)
    assert state.h.shape == state.c.shape == (3, 12)  # what the controller reads (thesis 3.3.2)


def test_the_dnc_model_exposes_its_read_vectors():
    net = MDNRNN(4, 2, model_type="dnc", **TINY)
    _, state = net(torch.randn(3, 2, 4), torch.randn(3, 2, 2))
    assert state.r.shape == (2, 2, 5) and state.r.abs().sum() > 0


def test_chunked_and_whole_sequences_agree_in_the_forward_pass():
    torch.manual_seed(1)
    for model_type in ("lstm", "dnc"):
        net = MDNRNN(4, 2, model_type=model_type, **TINY).double()
        z, a = torch.randn(10, 2, 4, dtype=torch.float64), torch.randn(10, 2, 2, dtype=torch.float64)
        whole, _ = net(z, a)
        first, state = net(z[:6], a[:6])
        second, _ = net(z[6:], a[6:], state.detach())
        assert torch.allclose(torch.cat([first.mixture.mu, second.mixture.mu]), whole.mixture.mu, atol=1e-12)


def test_the_loss_ignores_padding_and_weights_deaths():
    torch.manual_seed(2)
    net = MDNRNN(3, 2, predict_done=True, **TINY)
    episodes = [Episode(i, np.random.default_rng(i).normal(size=(n + 1, 3)).astype(np.float32),
                        np.zeros((n + 1, 3), np.float32), np.ones((n, 2), np.float32),
                        np.arange(n) == n - 1) for i, n in enumerate((4, 7))]
    batch = episode_batch(episodes, None)
    z, a, done, mask = (torch.as_tensor(x) for x in (batch.z, batch.actions, batch.done, batch.mask))
    assert mask.sum() == 11 and done.sum() == 2
    prediction, _ = net(z[:-1], a)
    _, nll, done_loss = model_loss(prediction, z[1:], done, mask, done_pos_weight=10.0)
    per_step = mdn_nll(prediction.mixture, z[1:])
    assert nll.item() == pytest.approx(float(per_step[mask].mean().detach()), rel=1e-6)
    logits, targets = prediction.done_logit[mask], done[mask].float()
    expected = -(10 * targets * torch.nn.functional.logsigmoid(logits)
                 + (1 - targets) * torch.nn.functional.logsigmoid(-logits)).mean()
    assert done_loss.item() == pytest.approx(expected.item(), rel=1e-6)


@pytest.mark.parametrize("pool", [0, 1, 4])
def test_epoch_batches_hold_every_rollout_once(pool):
    lengths = np.random.default_rng(0).integers(50, 900, size=203)
    batches = model_stage.epoch_batches(lengths, 16, pool, np.random.default_rng(1))
    assert sorted(np.concatenate(batches).tolist()) == list(range(203))
    assert all(1 <= len(b) <= 16 for b in batches)
    again = model_stage.epoch_batches(lengths, 16, pool, np.random.default_rng(1))
    assert all(np.array_equal(a, b) for a, b in zip(batches, again, strict=True))


def test_pooled_batches_pad_less_and_plain_ones_are_the_old_shuffle():
    lengths = np.random.default_rng(0).integers(50, 900, size=400)
    padded = {pool: sum(lengths[b].max() * len(b) for b in model_stage.epoch_batches(
        lengths, 16, pool, np.random.default_rng(3))) / lengths.sum() for pool in (0, 8)}
    assert padded[0] > 1.5 and padded[8] < 1.2
    plain = model_stage.epoch_batches(lengths, 16, 0, np.random.default_rng(3))
    assert np.array_equal(np.concatenate(plain), np.random.default_rng(3).permutation(400))
    pooled = model_stage.epoch_batches(lengths, 16, 8, np.random.default_rng(3))
    assert all(np.all(np.diff(lengths[b]) >= 0) for b in pooled)  # sorted inside each batch


@pytest.fixture(scope="module")
def latents(tmp_path_factory):
    """Smoke rollouts and a smoke Vision with its latents."""
    data_dir = tmp_path_factory.mktemp("model") / "data"
    random_rollouts.main([*SMOKE, "--data_dir", str(data_dir)])
    vision.main([*SMOKE, "--data_dir", str(data_dir), "--epoch", "1"])
    return data_dir


def fresh(latents, tmp_path, name="data"):
    return shutil.copytree(latents, tmp_path / name)


@pytest.mark.parametrize("model_type", ["lstm", "dnc"])
def test_model_trains_end_to_end_on_the_smoke_tag(latents, tmp_path, model_type):
    data_dir = fresh(latents, tmp_path)
    folder = model_stage.main([*SMOKE, "--data_dir", str(data_dir), "--model_type", model_type])
    net, settings = load_model(folder / "model.npz")
    assert settings["z_dim"] == 8 and settings["action_dim"] == 2 and net.model_type == model_type
    assert (folder / "samples" / "dream.gif").exists() and (folder / "loss.png").exists()
    rows = (folder / "log.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("epoch,loss,nll")


def test_the_dnc_memory_checkpoint_trains_to_the_same_weights(latents, tmp_path):
    """`--memory_checkpoint` changes what backward keeps, not what it computes."""
    argv = [*SMOKE, "--model_type", "dnc", "--epoch", "2"]
    plain = model_stage.main([*argv, "--data_dir", str(fresh(latents, tmp_path, "plain"))])
    checkpointed = model_stage.main([*argv, "--memory_checkpoint", "3",
                                     "--data_dir", str(fresh(latents, tmp_path, "checkpointed"))])
    net, settings = load_model(checkpointed / "model.npz")
    assert settings["memory_checkpoint"] == 3 and net.core.dnc.memory_checkpoint == 3
    plain_arrays, checkpointed_arrays = load_npz(plain / "model.npz"), load_npz(checkpointed / "model.npz")
    weights = [k for k, v in plain_arrays.items() if isinstance(v, np.ndarray)]
    assert "core.dnc.interface.weight" in weights
    for key in weights:
        np.testing.assert_array_equal(plain_arrays[key], checkpointed_arrays[key], err_msg=key)


@pytest.mark.parametrize("pool", [0, 2])
def test_an_interrupted_run_resumes_to_the_same_weights(latents, tmp_path, monkeypatch, pool):
    argv = [*SMOKE, "--epoch", "3", "--length_pool", str(pool)]
    whole = model_stage.main([*argv, "--data_dir", str(fresh(latents, tmp_path, "whole"))])
    broken_dir = fresh(latents, tmp_path, "broken")
    resumed = interrupted_then_resumed(monkeypatch, model_stage, "evaluate", 2,  # in the second epoch
                                       lambda: model_stage.main([*argv, "--data_dir", str(broken_dir)]))
    assert_same_arrays(load_npz(whole / "model.npz"), load_npz(resumed / "model.npz"))


def test_a_z_dim_that_differs_from_the_vision_is_refused(latents, tmp_path):
    with pytest.raises(UserError, match=r"vision.npz: the Vision has z_dim 8, but --z_dim is 16"):
        model_stage.main([*SMOKE, "--data_dir", str(fresh(latents, tmp_path)), "--z_dim", "16"])


def test_rollouts_without_latents_are_refused(latents, tmp_path):
    data_dir = fresh(latents, tmp_path)
    latent = next((data_dir / "DoomTakeCover" / "smoke-DoomTakeCover" / "vision" / "latents").glob("*.npz"))
    latent.unlink()
    with pytest.raises(UserError, match="no latents for 1 rollouts; run vision.py first"):
        model_stage.main([*SMOKE, "--data_dir", str(data_dir)])


def test_latents_of_the_wrong_size_are_named(latents, tmp_path):
    from worldmodels.core.artefacts import save_npz

    data_dir = fresh(latents, tmp_path)
    latent = next((data_dir / "DoomTakeCover" / "smoke-DoomTakeCover" / "vision" / "latents").glob("*.npz"))
    data = load_npz(latent)
    save_npz(latent, {"mu": data["mu"][:, :4], "logvar": data["logvar"][:, :4]}, data["settings"])
    with pytest.raises(UserError, match=f"{latent}: latents have z size 4, but --z_dim is 8"):
        model_stage.main([*SMOKE, "--data_dir", str(data_dir)])


@pytest.mark.parametrize("fused", [True, False])
def test_a_diverged_mdn_dnc_gives_a_nan_loss_on_either_layer(fused):
    """A DNC whose interface is not finite (a diverged model) makes the loss NaN, on the fast layer as on
    the reference, so the stage stops with its NaN error (below) instead of training on clipped values."""
    torch.manual_seed(0)
    net = MDNRNN(4, 2, model_type="dnc", predict_done=True, **TINY)
    net.core.dnc.fused = fused
    z, a, target = torch.randn(5, 3, 4), torch.rand(5, 3, 2), torch.randn(5, 3, 4)
    done, mask = torch.zeros(5, 3, dtype=torch.bool), torch.ones(5, 3, dtype=torch.bool)
    assert torch.isfinite(model_loss(net(z, a)[0], target, done, mask)[0])
    with torch.no_grad():
        net.core.dnc.interface.bias[0] = float("nan")
    loss = model_loss(net(z, a)[0], target, done, mask)[0]
    assert torch.isnan(loss)
    loss.backward()  # and backward runs (the stage checks the loss before its update)


def test_a_nan_loss_stops_with_the_epoch_and_batch_and_keeps_the_snapshot(latents, tmp_path, monkeypatch):
    data_dir = fresh(latents, tmp_path)
    folder = model_stage.main([*SMOKE, "--data_dir", str(data_dir), "--epoch", "1"])
    snapshot = (folder / "snapshot.npz").read_bytes()
    real = model_stage.model_loss

    def nan_loss(*args, **kwargs):
        loss, nll, done = real(*args, **kwargs)
        return loss * float("nan"), nll, done

    monkeypatch.setattr(model_stage, "model_loss", nan_loss)
    with pytest.raises(UserError, match=r"NaN loss at epoch 2, batch 1; the last good snapshot is kept"):
        model_stage.main([*SMOKE, "--data_dir", str(data_dir), "--epoch", "2"])
    assert (folder / "snapshot.npz").read_bytes() == snapshot
