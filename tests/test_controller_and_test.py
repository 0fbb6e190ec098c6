"""Stages 4 and 5: the controller's action calculations, the batched dream, controller.py and test.py."""

from __future__ import annotations

import contextlib
import math
import shutil

import numpy as np
import pytest
import torch

import controller as controller_stage
import model as model_stage
import random_rollouts
import test as test_stage
import vision
from tests.conftest import assert_same_arrays, interrupted_then_resumed
from worldmodels.control import dream as dream_module
from worldmodels.control.dream import dream_returns
from worldmodels.control.policy import act, controller_features, controller_output, controller_shape
from worldmodels.core.artefacts import load_npz
from worldmodels.core.errors import UserError
from worldmodels.memory.mdnrnn import MDNRNN
from worldmodels.vision.vae import frames_to_tensor

# --------------------------------------------------------------------------------- the controller

@pytest.mark.parametrize("game, weights_type, inputs, z, h, actions, frame, count", [
    ("CarRacing", 1, None, 32, 256, 3, 0, 867),  # Table 4.3
    ("DoomTakeCover", 2, None, 64, 512, 2, 0, 1088),  # Table 4.6
    ("PommeTeamCompetition", 1, "s,h,c", 16, 512, 6, 375, 8400),  # Table 4.12
])
def test_parameter_counts_of_the_thesis(game, weights_type, inputs, z, h, actions, frame, count):
    assert controller_shape(game, weights_type, inputs, z, h, actions, frame).parameters == count


def test_weights_type_1_is_tanh_of_w_x_plus_b():
    shape = controller_shape("CarRacing", 1, None, 2, 3, 3)  # F = 5, 3 outputs
    params = torch.randn(4, shape.parameters)
    x = torch.randn(4, 5)
    out = controller_output(shape, params, x)
    for b in range(4):
        W, bias = params[b, :15].view(3, 5), params[b, 15:]
        assert torch.allclose(out[b], torch.tanh(W @ x[b] + bias), atol=1e-6)
    a = act(shape, params, x)
    assert torch.allclose(a[:, 0], out[:, 0]) and torch.allclose(a[:, 1], (out[:, 1] + 1) / 2)
    assert (a[:, 2] >= 0).all() and (a[:, 1] >= 0).all()


def test_weights_type_2_splits_one_tanh_into_three_actions():
    shape = controller_shape("DoomTakeCover", 2, None, 1, 1, 2)  # inputs z, h, c: F = 3, no bias
    assert shape.parameters == 3
    x = torch.tensor([[1.0, 0.0, 0.0]]).repeat(3, 1)
    params = torch.tensor([[-2.0, 0, 0], [0.1, 0, 0], [2.0, 0, 0]])  # tanh: -0.96, 0.1, 0.96
    assert act(shape, params, x).tolist() == [[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]]  # left, nothing, right


def test_controller_reads_z_h_and_c_in_order():
    shape = controller_shape("DoomTakeCover", 2, None, 2, 3, 2)
    state = type("State", (), {"h": torch.ones(1, 3), "c": torch.full((1, 3), 2.0)})()
    features = controller_features(shape, torch.zeros(1, 2), state)
    assert features.tolist() == [[0, 0, 1, 1, 1, 2, 2, 2]]


def test_unknown_inputs_and_a_bad_weights_type_are_errors():
    with pytest.raises(UserError, match="--controller_inputs z,q"):
        controller_shape("CarRacing", 1, "z,q", 2, 3, 3)
    with pytest.raises(UserError, match="--weights_type 2"):
        controller_shape("CarRacing", 2, None, 2, 3, 3)


@pytest.mark.parametrize("compact_share", [0.0, 0.5, 1.0])  # remove finished episodes at once, later, never
@pytest.mark.parametrize("model_type", ["lstm", "dnc"])
def test_the_batched_dream_equals_episodes_dreamed_one_at_a_time(model_type, compact_share, monkeypatch):
    monkeypatch.setattr(dream_module, "COMPACT_SHARE", compact_share)
    torch.manual_seed(0)
    model = MDNRNN(4, 2, 8, 3, model_type=model_type, predict_done=True, memory_slots=5, memory_width=3,
                   read_heads=2).eval()
    shape = controller_shape("DoomTakeCover", 2, None, 4, 8, 2)
    rng = np.random.default_rng(0)
    params, z0 = rng.standard_normal((6, shape.parameters)), rng.standard_normal((6, 4))

    def generators():
        return [np.random.default_rng([7, b]) for b in range(6)]

    lengths = set()
    with torch.no_grad():
        model.done.weight.mul_(30.0)
    for bias in (-4.0, -2.0, -1.0, 0.0, 1.0):  # from rare deaths to early ones
        with torch.no_grad():
            model.done.bias.fill_(bias)
        batched, _ = dream_returns(model, shape, params, z0, 40, 1.15, 0.5, generators())
        alone = [dream_returns(model, shape, params[b:b + 1], z0[b:b + 1], 40, 1.15, 0.5,
                               generators()[b:b + 1])[0][0] for b in range(6)]
        assert np.array_equal(batched, np.array(alone, np.float32))
        lengths.add(len(set(batched.tolist())))
    assert max(lengths) > 1  # for some bias the episodes really ended at different steps


# --------------------------------------------------------------------------- real episodes in lockstep

def play_alone(env, vae, model, shape, params, seed, record):
    """One episode at a batch of one, step by step: the reference for the lockstep batches."""
    frame, _ = env.reset(seed=seed)
    frames, state, total, steps = [frame], model.initial_state(1), 0.0, 0
    weights = torch.as_tensor(params, dtype=torch.float32)[None]
    with torch.no_grad():
        while True:
            z, _ = vae.encode(frames_to_tensor(frame[None]).contiguous())
            action = act(shape, weights, controller_features(shape, z, state))
            _, state = model.step(z, action, state)
            frame, reward, terminated, truncated, _ = env.step(action[0].numpy())
            total, steps = total + reward, steps + 1
            frames.append(frame)
            if terminated or truncated:
                return total, steps, np.stack(frames) if record else None


@pytest.mark.parametrize("model_type", ["lstm", "dnc"])
def test_episodes_in_lockstep_equal_each_episode_played_alone(model_type):
    """`play_episodes`: five Take Cover episodes (their own controllers and seeds) stepping together,
    the finished ones leaving the batch, score what each scores alone, and the recorded one keeps
    its frames."""
    from envs import make_env
    from worldmodels.control.agent import play_episodes
    from worldmodels.vision.vae import ConvVAE

    torch.manual_seed(0)
    vae = ConvVAE(8).eval()
    model = MDNRNN(8, 2, 16, 3, model_type=model_type, predict_done=True, memory_slots=6, memory_width=4,
                   read_heads=2).eval()
    shape = controller_shape("DoomTakeCover", 2, None, 8, 16, 2)
    params = np.random.default_rng(0).standard_normal((5, shape.parameters)).astype(np.float32)
    seeds, record = [11, 12, 13, 14, 15], [False, True, False, False, False]
    envs = [make_env("DoomTakeCover", 64, 300) for _ in seeds]
    try:
        results = play_episodes(envs, vae, model, shape, params, seeds, record)
        alone = [play_alone(envs[0], vae, model, shape, params[k], seeds[k], record[k]) for k in range(5)]
    finally:
        for env in envs:
            env.close()
    assert [(r.reward, r.steps) for r in results] == [(reward, steps) for reward, steps, _ in alone]
    assert len({r.steps for r in results}) > 1  # they ended at different steps: rows left the batch
    assert np.array_equal(results[1].frames, alone[1][2]) and results[0].frames is None
    assert all(r.seconds > 0 for r in results)


def test_run_jobs_batches_by_order_alone_and_returns_each_episode_once():
    """`run_jobs`: consecutive episodes in batches of `lockstep` whatever the executor, each result
    under its episode's index, in whatever order the batches finish."""
    from worldmodels.control import agent

    class Backwards:  # finishes the last batch first
        def __init__(self):
            self.tasks = []

        def map_unordered(self, fn, tasks):
            self.tasks = list(tasks)
            for b in reversed(range(len(self.tasks))):
                yield b, [agent.EpisodeResult(float(job.env_seed), 1, 0.0) for job in self.tasks[b]]

    jobs = [agent.EpisodeJob("v", "m", None, np.zeros(1, np.float32), 100 + i, None) for i in range(7)]
    executor = Backwards()
    got = dict(agent.run_jobs(executor, jobs, lockstep=3))
    assert [[job.env_seed for job in batch] for batch in executor.tasks] == [[100, 101, 102], [103, 104, 105], [106]]
    assert sorted(got) == list(range(7)) and all(got[i].reward == 100 + i for i in range(7))
    assert agent.lockstep_tasks(7, 3) == 3 and agent.lockstep_tasks(6, 3) == 2


# ------------------------------------------------------------------------------- the smoke stages

SMOKE = ["--tag", "smoke/DoomTakeCover", "--cores", "1"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Rollouts, Vision and Model of the smoke tag."""
    data_dir = tmp_path_factory.mktemp("controller") / "data"
    for stage in (random_rollouts, vision, model_stage):
        stage.main([*SMOKE, "--data_dir", str(data_dir)])
    return data_dir


def fresh(trained, tmp_path, name="data"):
    return shutil.copytree(trained, tmp_path / name)


def test_controller_in_the_dream_then_test_against_the_random_agent(trained, tmp_path):
    data_dir = fresh(trained, tmp_path)
    folder = controller_stage.main([*SMOKE, "--data_dir", str(data_dir)])
    data = load_npz(folder / "controller.npz")
    assert data["mean"].shape == data["best"].shape == (8 + 16 + 16,)  # z, h, c of the smoke Model
    assert (folder / "rewards.png").exists() and list((folder / "samples").glob("dream_*.gif"))
    rows = (folder / "log.csv").read_text().splitlines()
    assert len(rows) == 3  # two generations
    check = (folder / "dream_check.csv").read_text().splitlines()
    assert check[0].startswith("policy,dream_mean") and [r.split(",")[0] for r in check[1:]] == [
        "still", "left", "right", "random"]
    for row in check[1:]:  # capped at the smoke's 20 steps, dreamed and real
        assert all(0 < float(v) <= 20 for v in (row.split(",")[1], row.split(",")[3]))
    trained_stats = test_stage.main([*SMOKE, "--data_dir", str(data_dir)])
    random_stats = test_stage.main([*SMOKE, "--data_dir", str(data_dir), "--random_agent"])
    results = load_npz(data_dir / "DoomTakeCover" / "smoke-DoomTakeCover" / "test" / "results.npz")
    assert results["rewards"].shape == (2,) and results["steps"].dtype == np.int64
    assert results["seeds"].shape == (2,)
    assert trained_stats["episodes"] == random_stats["episodes"] == 2


def test_a_killed_run_resumes_to_the_same_controller(trained, tmp_path, monkeypatch):
    argv = [*SMOKE, "--generations", "4", "--snapshot_interval", "1"]
    whole = controller_stage.main([*argv, "--data_dir", str(fresh(trained, tmp_path, "whole"))])
    broken_dir = fresh(trained, tmp_path, "broken")
    resumed = interrupted_then_resumed(monkeypatch, controller_stage, "dream_fitness", 3,  # in generation 3
                                       lambda: controller_stage.main([*argv, "--data_dir", str(broken_dir)]))
    assert_same_arrays(load_npz(whole / "controller.npz"), load_npz(resumed / "controller.npz"))


def test_a_model_without_a_done_head_cannot_dream(trained, tmp_path):
    data_dir = fresh(trained, tmp_path)
    model_stage.main([*SMOKE, "--data_dir", str(data_dir), "--no-predict_done", "--no_resume"])
    with pytest.raises(UserError, match="dreaming needs a Model trained with --predict_done"):
        controller_stage.main([*SMOKE, "--data_dir", str(data_dir)])


def test_test_needs_a_trained_controller(trained, tmp_path):
    with pytest.raises(UserError, match="no trained controller; run controller.py first"):
        test_stage.main([*SMOKE, "--data_dir", str(fresh(trained, tmp_path))])


def test_car_racing_controller_in_the_real_environment(tmp_path):
    argv = ["--tag", "smoke/CarRacing", "--cores", "2", "--data_dir", str(tmp_path)]
    random_rollouts.main([*argv, "--num_rollouts", "2", "--max_episode_steps", "20"])
    vision.main([*argv, "--epoch", "1"])
    model_stage.main([*argv, "--epoch", "1"])
    folder = controller_stage.main([*argv, "--lambda_", "4", "--trials", "1", "--generations", "1",
                                    "--max_episode_steps", "10"])
    assert load_npz(folder / "controller.npz")["mean"].shape == (3 * (8 + 16) + 3,)
    row = dict(zip(*(line.split(",") for line in (folder / "log.csv").read_text().splitlines()), strict=True))
    assert row["max_timesteps"] == "10" and np.isfinite(float(row["best"]))


def test_killing_a_dask_worker_mid_generation_gives_the_same_controller(trained, tmp_path):
    """Real-environment fitness on `--cluster local:2`; one worker is killed while it plays an episode."""
    import threading
    import time

    psutil = pytest.importorskip("psutil")
    pytest.importorskip("dask.distributed")
    argv = [*SMOKE, "--no-in_dream", "--generations", "2", "--max_episode_steps", "150", "--trials", "2",
            "--eval_interval", "0"]
    unbroken = controller_stage.main([*argv, "--data_dir", str(fresh(trained, tmp_path, "unbroken"))])
    broken_dir = fresh(trained, tmp_path, "broken")
    outcome = {}

    def run():
        try:
            outcome["folder"] = controller_stage.main([*argv, "--data_dir", str(broken_dir), "--cluster", "local:2"])
        except BaseException as error:  # noqa: BLE001 - reported by the assertion below
            outcome["error"] = error

    thread = threading.Thread(target=run)
    thread.start()
    killed, deadline = None, time.monotonic() + 120
    while killed is None and thread.is_alive() and time.monotonic() < deadline:
        # A Dask worker process with a ViZDoom engine below it is playing an episode.
        for process in psutil.Process().children(recursive=True):
            with contextlib.suppress(psutil.Error):
                engines = process.children()
                if any(engine.name() == "vizdoom" for engine in engines):
                    for child in [process, *engines]:
                        child.kill()
                    killed = process.pid
                    break
        time.sleep(0.05)
    thread.join(timeout=300)
    assert killed is not None, "no Dask worker was seen playing an episode"
    assert "error" not in outcome, outcome.get("error")
    assert_same_arrays(load_npz(unbroken / "controller.npz"), load_npz(outcome["folder"] / "controller.npz"))


def test_the_done_probability_is_calibrated_for_the_positive_weight():
    """The logit that minimises the weighted done loss on labels of rate p is read back as p."""
    from torch.nn import functional as F

    model = MDNRNN(2, 1, 4, 1, predict_done=True, done_pos_weight=10.0)
    labels = (torch.arange(1000) % 5 == 0).float()  # p = 0.2
    logit = torch.zeros(1, requires_grad=True)
    optimizer = torch.optim.LBFGS([logit], max_iter=100)

    def closure():
        optimizer.zero_grad()
        loss = F.binary_cross_entropy_with_logits(logit.expand(1000), labels, pos_weight=torch.tensor(10.0))
        loss.backward()
        return loss

    optimizer.step(closure)
    assert torch.sigmoid(logit).item() > 0.7  # the raw head would call this step a death
    assert model.done_probability(logit.detach()).item() == pytest.approx(0.2, abs=1e-3)
    assert MDNRNN(2, 1, 4, 1, predict_done=True, done_pos_weight=1.0).done_probability(torch.zeros(1)).item() == 0.5
    assert MDNRNN(2, 1, 4, 1, predict_done=True).done_log_weight == pytest.approx(math.log(10.0))  # the default
