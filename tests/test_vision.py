"""Stage 2 on the smoke rollouts: end to end, latents, resume equality, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

import random_rollouts
import vision
from tests.conftest import assert_same_arrays, interrupted_then_resumed
from worldmodels.core.artefacts import load_npz
from worldmodels.core.errors import UserError
from worldmodels.data.episodes import FrameStream
from worldmodels.data.rollouts import rollout_ids
from worldmodels.vision.files import load_vision

SMOKE = ["--tag", "smoke/DoomTakeCover", "--cores", "1"]


@pytest.fixture(scope="module")
def rollouts(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("vision") / "data"
    random_rollouts.main([*SMOKE, "--data_dir", str(data_dir)])
    return data_dir


def copy_rollouts(source, target):
    import shutil

    shutil.copytree(source, target)
    return target


def test_vision_trains_saves_and_encodes_every_rollout(rollouts, tmp_path):
    data_dir = copy_rollouts(rollouts, tmp_path / "data")
    folder = vision.main([*SMOKE, "--data_dir", str(data_dir)])
    vae, settings = load_vision(folder / "vision.npz")
    assert settings["z_dim"] == 8 and vae.z_dim == 8
    assert (folder / "loss.png").exists() and list((folder / "samples").glob("*.png"))
    rollout_folder = data_dir / "DoomTakeCover" / "smoke-DoomTakeCover" / "random_rollouts"
    for i in rollout_ids(rollout_folder):
        frames = load_npz(rollout_folder / f"rollout_{i:06d}.npz")["frames"]
        latents = load_npz(folder / "latents" / f"rollout_{i:06d}.npz")
        assert latents["mu"].shape == latents["logvar"].shape == (len(frames), 8)
        assert latents["mu"].dtype == np.float32
        assert latents["settings"]["z_dim"] == 8
    assert vision.is_complete(vision.resolve("vision", [*SMOKE, "--data_dir", str(data_dir)]))


def test_an_interrupted_run_resumes_to_the_same_weights(rollouts, tmp_path, monkeypatch):
    whole = vision.main([*SMOKE, "--data_dir", str(copy_rollouts(rollouts, tmp_path / "whole"))])
    broken_dir = copy_rollouts(rollouts, tmp_path / "broken")
    broken = interrupted_then_resumed(monkeypatch, vision, "vae_loss", 6,  # at the sixth batch
                                      lambda: vision.main([*SMOKE, "--data_dir", str(broken_dir)]))
    assert_same_arrays(load_npz(whole / "vision.npz"), load_npz(broken / "vision.npz"))


def test_frames_are_shuffled_across_rollouts_with_bounded_chunks(rollouts):
    folder = rollouts / "DoomTakeCover" / "smoke-DoomTakeCover" / "random_rollouts"
    paths = sorted(folder.glob("rollout_*.npz"))
    stream = FrameStream(paths, batch_size=16, chunk_rollouts=2, seed=0)
    plan = stream.plan(0)
    assert sorted(sum(plan, [])) == list(range(len(paths))) and max(map(len, plan)) == 2
    assert stream.plan(1) != plan or len(paths) < 3  # a new order each epoch
    batches = list(stream.epoch(0))
    assert len(batches) == stream.batches_per_epoch(0)
    assert sum(len(b.frames) for b in batches) == sum(stream.counts)
    # Resuming mid-epoch yields exactly the remaining batches.
    rest = list(stream.epoch(0, batches[3].chunk, batches[3].index))
    assert all(np.array_equal(x.frames, y.frames) for x, y in zip(rest, batches[3:], strict=True))


def test_missing_rollouts_are_one_clear_error(tmp_path):
    with pytest.raises(UserError, match="no random_rollouts outputs here; run random_rollouts.py first"):
        vision.main([*SMOKE, "--data_dir", str(tmp_path)])


def test_rollouts_of_another_size_are_refused(rollouts, tmp_path):
    data_dir = tmp_path / "small"
    random_rollouts.main([*SMOKE, "--data_dir", str(data_dir), "--num_rollouts", "1", "--frame_resize", "32"])
    with pytest.raises(UserError, match="the ConvVAE needs --frame_resize 64"):
        vision.main([*SMOKE, "--data_dir", str(data_dir)])


def test_a_vision_with_other_settings_is_refused(rollouts, tmp_path):
    data_dir = copy_rollouts(rollouts, tmp_path / "other")
    vision.main([*SMOKE, "--data_dir", str(data_dir), "--epoch", "1"])
    with pytest.raises(UserError, match=r"--z_dim 8 there, 16 here"):
        vision.main([*SMOKE, "--data_dir", str(data_dir), "--epoch", "1", "--z_dim", "16"])


@pytest.mark.parametrize("vision_type", ["cvae", "vae"])
def test_encoding_goes_in_calls_of_the_visions_encode_batch_and_equals_one_call(vision_type, monkeypatch):
    """`encode_frames` cuts a rollout into calls of the Vision's `encode_batch` frames (64 for the
    ConvVAE, whose activations of 256 frames outgrow a CPU's cache); the latents equal one call's."""
    import torch

    from worldmodels.vision.files import build_vision, encode_frames

    torch.manual_seed(0)
    vae = build_vision({"vision_type": vision_type, "z_dim": 8, "hidden_dims": [16]}).eval()
    shape = (64, 64, 3) if vision_type == "cvae" else (375,)
    frames = np.random.default_rng(0).integers(0, 13, (vae.encode_batch * 2 + 5, *shape), dtype=np.uint8)
    whole = encode_frames(vae, frames, batch_size=len(frames))
    calls = []
    encode = vae.encode
    monkeypatch.setattr(vae, "encode", lambda x: calls.append(len(x)) or encode(x))
    mu, logvar = encode_frames(vae, frames)
    assert calls == [vae.encode_batch, vae.encode_batch, 5]
    assert vae.encode_batch == (64 if vision_type == "cvae" else 256)
    np.testing.assert_allclose(mu, whole[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(logvar, whole[1], rtol=1e-5, atol=1e-5)
