"""Pommerman's Vision: the dense VAE and AE (Tables 4.8, 4.9) and the reconstruction test (Table 5.3)."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
import torch

import random_rollouts
import vision
from envs.pommerman import FRAME_LAYOUT, FRAME_SIZE
from tests.conftest import assert_same_arrays, interrupted_then_resumed
from worldmodels import state_reconstruction
from worldmodels.core.artefacts import load_npz
from worldmodels.core.cli import resolve
from worldmodels.core.errors import UserError
from worldmodels.core.settings import to_dict
from worldmodels.data.rollouts import play_random_game, rollout_ids
from worldmodels.vision.dense import AE_LOGVAR, DenseVision, states_to_tensor, tensor_to_states
from worldmodels.vision.files import build_vision, load_vision, save_vision
from worldmodels.vision.vae import ConvVAE, parameter_count, reparameterize, vae_loss

SMOKE = ["--tag", "smoke/PommeTeamCompetition", "--cores", "1"]  # the dense VAE
SMOKE_AE = ["--tag", "smoke/vision-ae/mdn-lstm", "--cores", "1"]  # the dense AE on the same rollouts
EXPERIMENT = "smoke-PommeTeamCompetition"


def dense(inputs: int, outputs: int) -> int:
    """Weights and biases of one dense layer."""
    return inputs * outputs + outputs


def some_states(games: int = 2, seed: int = 5) -> np.ndarray:
    """Real frames (N, 375) uint8 of a few random games."""
    return np.concatenate([view["states"] for g in range(games) for view in play_random_game(g, seed, 40, 0.9)])


@pytest.fixture(scope="module")
def rollouts(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("pommerman_vision") / "data"
    random_rollouts.main([*SMOKE, "--data_dir", str(data_dir)])
    return data_dir


@pytest.fixture(scope="module")
def trained(rollouts, tmp_path_factory):
    """The smoke tags' dense VAE and dense AE, trained on the same rollouts."""
    data_dir = tmp_path_factory.mktemp("trained") / "data"
    shutil.copytree(rollouts, data_dir)
    vae_folder = vision.main([*SMOKE, "--data_dir", str(data_dir)])
    ae_folder = vision.main([*SMOKE_AE, "--data_dir", str(data_dir)])
    return data_dir, vae_folder, ae_folder


# ------------------------------------------------------------------------------------ the networks

def test_dense_vae_and_ae_have_the_sizes_of_tables_4_8_and_4_9():
    vae = build_vision(to_dict(resolve("vision", ["--tag", "ptc/mdn-lstm"])))
    ae = build_vision(to_dict(resolve("vision", ["--tag", "ptc/vision-ae/mdn-lstm"])))
    # Table 4.8: 375 -> 512 -> mu, logvar (16 each); 16 -> 512 -> 375.
    assert (parameter_count(vae) == dense(375, 512) + 2 * dense(512, 16) + dense(16, 512) + dense(512, 375)
            == 410_007)
    # Table 4.9: 375 -> 2048 -> 1024 -> z (16), no logvar layer; 16 -> 1024 -> 2048 -> 375.
    assert (parameter_count(ae) == dense(375, 2048) + dense(2048, 1024) + dense(1024, 16)
            + dense(16, 1024) + dense(1024, 2048) + dense(2048, 375) == 5_769_607)
    assert vae.variational and not ae.variational and ae.fc_logvar is None


def test_dense_vision_shapes_and_the_ae_code():
    x = torch.rand(5, FRAME_SIZE)
    for variational in (True, False):
        net = DenseVision(z_dim=7, hidden_dims=(13, 11), variational=variational)
        mu, logvar = net.encode(x)
        reconstruction, mu2, logvar2 = net(x, torch.Generator().manual_seed(0))
        assert mu.shape == logvar.shape == (5, 7) and reconstruction.shape == (5, FRAME_SIZE)
        assert torch.equal(mu, mu2) and torch.equal(logvar, logvar2)
        assert 0 <= reconstruction.min() and reconstruction.max() <= 1  # a sigmoid last
        assert net.decode(mu).shape == (5, FRAME_SIZE)
        linear = [m.out_features for m in net.decoder if isinstance(m, torch.nn.Linear)]
        assert linear == [11, 13, FRAME_SIZE]  # the encoder's sizes in reverse
    # The AE's code is deterministic: logvar the constant, the reconstruction decode(mu).
    assert torch.all(logvar == AE_LOGVAR)
    assert torch.equal(reconstruction, net.decode(mu))


def test_the_ae_logvar_makes_a_sampled_z_its_code():
    mu = torch.randn(6, 16) * 3
    for dtype in (torch.float32, torch.float64):
        z = reparameterize(mu.to(dtype), torch.full((6, 16), AE_LOGVAR, dtype=dtype), torch.Generator().manual_seed(1))
        assert torch.equal(z, mu.to(dtype))
    # ... and so does the Model's sampling from stored latents (worldmodels/data/episodes.py's formula).
    m, logvar = mu.numpy(), np.full((6, 16), AE_LOGVAR, np.float32)
    assert np.array_equal(m + np.exp(0.5 * logvar) * np.random.default_rng(0).standard_normal(m.shape, np.float32), m)
    assert np.isfinite(logvar).all()


def test_dense_losses_match_a_direct_computation():
    torch.manual_seed(0)
    x, y = torch.rand(3, FRAME_SIZE), torch.rand(3, FRAME_SIZE)
    mu, logvar = torch.randn(3, 7) * 2, torch.randn(3, 7)
    loss, r_loss, kl_loss = vae_loss(x, y, mu, logvar, kl_tolerance=0.5)
    r = sum(sum((float(x[b, i]) - float(y[b, i])) ** 2 for i in range(FRAME_SIZE)) for b in range(3)) / 3
    kls = [sum(-0.5 * (1 + float(logvar[b, j]) - float(mu[b, j]) ** 2 - math.exp(float(logvar[b, j])))
               for j in range(7)) for b in range(3)]
    kl = sum(max(k, 0.5 * 7) for k in kls) / 3
    assert r_loss.item() == pytest.approx(r, rel=1e-5) and kl_loss.item() == pytest.approx(kl, rel=1e-5)
    assert loss.item() == pytest.approx(r + kl, rel=1e-5)
    # The AE's loss is the squared error alone.
    loss, r_loss, kl_loss = vae_loss(x, y, mu, torch.full_like(mu, AE_LOGVAR), 0.5, variational=False)
    assert loss.item() == pytest.approx(r, rel=1e-5) and r_loss.item() == loss.item() and kl_loss.item() == 0


def test_states_scale_into_the_unit_interval_and_round_trip():
    states = some_states()
    x = states_to_tensor(states)
    assert x.dtype == torch.float32 and x.shape == states.shape
    assert x.min() >= 0 and x.max() <= 1  # every value within its field's range
    assert np.array_equal(tensor_to_states(x), states)
    teammate = FRAME_LAYOUT["teammate"].start
    assert sorted(set(x[:, teammate].tolist())) == pytest.approx([0, 1 / 3, 2 / 3, 1])  # 10..13


def test_a_saved_dense_vision_rebuilds_from_its_file(tmp_path):
    settings = to_dict(resolve("vision", ["--tag", "smoke/PommeTeamCompetition", "--vision_type", "ae"]))
    torch.manual_seed(3)
    net = build_vision(settings).eval()
    save_vision(tmp_path / "vision.npz", net, settings)
    again, recorded = load_vision(tmp_path / "vision.npz")
    assert recorded == settings and isinstance(again, DenseVision) and not again.variational
    x = states_to_tensor(some_states(1))
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(net.encode(x), again.encode(x), strict=True))
        assert torch.equal(net.decode(net.encode(x)[0]), again.decode(again.encode(x)[0]))


# ------------------------------------------------------------------------------------ vision.py

def test_vision_trains_the_dense_vae_on_pommerman_states_end_to_end(rollouts, trained):
    data_dir, folder, _ = trained
    vae, settings = load_vision(folder / "vision.npz")
    assert isinstance(vae, DenseVision) and vae.variational and settings["vision_type"] == "vae"
    assert vae.z_dim == 8 and [m.out_features for m in vae.encoder if isinstance(m, torch.nn.Linear)] == [32]
    assert (folder / "loss.png").exists() and list((folder / "samples").glob("*.png"))
    log = (folder / "log.csv").read_text().splitlines()
    assert log[0] == "iteration,epoch,loss,reconstruction,kl,frames_per_s" and len(log) > 2
    rollout_folder = data_dir / "PommeTeamCompetition" / EXPERIMENT / "random_rollouts"
    for i in rollout_ids(rollout_folder):
        states = load_npz(rollout_folder / f"rollout_{i:06d}.npz")["states"]
        latents = load_npz(folder / "latents" / f"rollout_{i:06d}.npz")
        assert latents["mu"].shape == latents["logvar"].shape == (len(states), 8)
        assert latents["mu"].dtype == np.float32 and latents["settings"]["vision_type"] == "vae"
    assert vision.is_complete(resolve("vision", [*SMOKE, "--data_dir", str(data_dir)]))


def test_the_dense_ae_writes_its_code_as_latents(trained):
    _, _, folder = trained
    ae, settings = load_vision(folder / "vision.npz")
    assert not ae.variational and settings["vision_type"] == "ae"
    latents = load_npz(sorted((folder / "latents").glob("rollout_*.npz"))[0])
    assert np.all(latents["logvar"] == AE_LOGVAR) and np.isfinite(latents["mu"]).all()


def test_an_interrupted_dense_run_resumes_to_the_same_weights(rollouts, trained, tmp_path, monkeypatch):
    _, whole, _ = trained
    broken_dir = tmp_path / "broken"
    shutil.copytree(rollouts, broken_dir)
    broken = interrupted_then_resumed(monkeypatch, vision, "vae_loss", 30,  # in the first epoch's second chunk
                                      lambda: vision.main([*SMOKE, "--data_dir", str(broken_dir)]))
    assert_same_arrays(load_npz(whole / "vision.npz"), load_npz(broken / "vision.npz"))


def test_a_convvae_for_states_and_a_dense_vision_for_pixels_are_refused(rollouts, tmp_path):
    with pytest.raises(UserError, match=r"^--vision_type cvae: the ConvVAE needs pixel frames") as error:
        vision.main([*SMOKE, "--data_dir", str(rollouts), "--vision_type", "cvae"])
    assert "\n" not in str(error.value)
    with pytest.raises(UserError, match=r"^--vision_type ae: the dense VAE and AE are for Pommerman") as error:
        vision.main(["--tag", "smoke/DoomTakeCover", "--data_dir", str(tmp_path), "--vision_type", "ae"])
    assert "\n" not in str(error.value)
    with pytest.raises(UserError, match=r"--hidden_dims 0: expected one or more sizes >= 1"):
        build_vision({"vision_type": "vae", "z_dim": 4, "hidden_dims": [0]})


# ------------------------------------------------------------------------- the reconstruction test

def test_reconstruction_shares_on_hand_built_frames():
    states = some_states()
    perfect = state_reconstruction.shares(states, states)
    assert list(perfect) == list(state_reconstruction.PARTS)
    assert list(perfect)[:3] == ["position", "ammo", "teammate"]  # Table 5.3's rows first
    assert all(share == 1.0 for share in perfect.values())
    moved = states.astype(np.int64)
    row = FRAME_LAYOUT["position"].start
    moved[:, row] = np.where(moved[:, row] < 10, moved[:, row] + 1, moved[:, row] - 1)  # every position wrong
    moved[::2, FRAME_LAYOUT["ammo"]] += 1  # ammo wrong in every other frame
    moved[:, FRAME_LAYOUT["teammate"]] = 10 + (moved[:, FRAME_LAYOUT["teammate"]] - 10 + 1) % 4  # all wrong
    shares = state_reconstruction.shares(states, moved)
    assert shares["position"] == 0.0 and shares["teammate"] == 0.0
    assert shares["ammo"] == pytest.approx(1 - math.ceil(len(states) / 2) / len(states))
    assert all(shares[p] == 1.0 for p in ("blast_strength", "can_kick", "enemies", "bomb_life", "alive"))
    # The baseline sets each field to its most common value: right exactly where the frame has it.
    baseline = state_reconstruction.most_common(states)
    ammo = states[:, FRAME_LAYOUT["ammo"].start]
    common = np.bincount(ammo).argmax()
    assert np.all(baseline[:, FRAME_LAYOUT["ammo"].start] == common)
    assert state_reconstruction.shares(states, baseline)["ammo"] == pytest.approx(np.mean(ammo == common))


def test_the_reconstruction_test_compares_a_vae_and_an_ae(trained, capsys):
    data_dir, vae_folder, ae_folder = trained
    results = state_reconstruction.main([*SMOKE, "--data_dir", str(data_dir), "--games", "2",
                                         "--compare", "smoke/vision-ae/mdn-lstm"])
    ae_label = "ae (smoke-vision-ae-mdn-lstm)"
    assert list(results) == [f"vae ({EXPERIMENT})", ae_label, state_reconstruction.BASELINE]
    assert all(0 <= share <= 1 for column in results.values() for share in column.values())
    out = capsys.readouterr().out
    assert "Table 5.3" in out and "position" in out and "47%" in out and "62%" in out  # the thesis's beside
    rows = (vae_folder / "reconstruction.csv").read_text().splitlines()
    assert rows[0] == f"part,vae ({EXPERIMENT}),{ae_label},{state_reconstruction.BASELINE},thesis vae,thesis ae"
    assert rows[1].startswith("position,") and rows[1].endswith(",0.4700,0.6200")
    assert (vae_folder / "reconstruction.png").stat().st_size > 1000
    assert not (ae_folder / "reconstruction.csv").exists()  # written to the first Vision's folder only
    # The same seed plays the same fresh games: the shares repeat exactly.
    again = state_reconstruction.main([*SMOKE, "--data_dir", str(data_dir), "--games", "2"])
    assert again[f"vae ({EXPERIMENT})"] == results[f"vae ({EXPERIMENT})"]


def test_the_reconstruction_test_refuses_a_pixel_vision_and_bad_flags(tmp_path):
    settings = to_dict(resolve("vision", ["--tag", "smoke/DoomTakeCover", "--data_dir", str(tmp_path)]))
    path = tmp_path / "DoomTakeCover" / "smoke-DoomTakeCover" / "vision" / "vision.npz"
    save_vision(path, ConvVAE(settings["z_dim"]), settings)
    with pytest.raises(UserError, match=r"a cvae Vision of DoomTakeCover; the reconstruction test is for"):
        state_reconstruction.main(["--tag", "smoke/DoomTakeCover", "--data_dir", str(tmp_path)])
    with pytest.raises(UserError, match=r"--games: expected a value >= 1, got 0"):
        state_reconstruction.main([*SMOKE, "--games", "0"])
    with pytest.raises(UserError, match=r"vision\.npz: file not found"):
        state_reconstruction.main([*SMOKE, "--data_dir", str(tmp_path)])


def test_latents_are_encoded_again_when_the_vision_trains_on(rollouts, tmp_path):
    data_dir = tmp_path / "data"
    shutil.copytree(rollouts, data_dir)
    folder = vision.main([*SMOKE, "--data_dir", str(data_dir), "--epoch", "1"])
    first = load_npz(folder / "latents" / "rollout_000000.npz")
    vision.main([*SMOKE, "--data_dir", str(data_dir), "--epoch", "2"])  # a larger --epoch continues the training
    latents = load_npz(folder / "latents" / "rollout_000000.npz")
    assert first["settings"]["epoch"] == 1 and latents["settings"]["epoch"] == 2
    vae, _ = load_vision(folder / "vision.npz")
    states = load_npz(data_dir / "PommeTeamCompetition" / EXPERIMENT / "random_rollouts" / "rollout_000000.npz")
    with torch.no_grad():
        mu, _ = vae.encode(vae.frames_to_tensor(states["states"]))
    assert np.allclose(latents["mu"], mu.numpy(), atol=1e-6) and not np.allclose(first["mu"], latents["mu"])
