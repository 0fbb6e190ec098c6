"""The agent in the real environment: Vision, Model and Controller together (thesis 3.1.4, 3.1.5).

At each step the Vision encodes the frame to z_t (its mean), the Controller reads [z_t, h_t, ...]
and acts, and the Model steps with [z_t, a_t] to give the next h. An episode is a task with its
own seed, so results do not depend on which worker ran it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from envs import make_env
from worldmodels.control.policy import ControllerShape, act, controller_features
from worldmodels.core.executors import closed_at_exit, replayed_after_a_crash
from worldmodels.memory.mdnrnn import load_model
from worldmodels.vision.files import load_vision
from worldmodels.vision.vae import frames_to_tensor


@dataclass(frozen=True)
class EpisodeJob:
    """One real episode of one controller (picklable)."""

    vision_path: str
    model_path: str
    shape: ControllerShape
    params: np.ndarray  # (n,) float32
    env_seed: int
    max_episode_steps: int | None
    frame_resize: int = 64
    record: bool = False


@dataclass(frozen=True)
class EpisodeResult:
    reward: float
    steps: int
    seconds: float
    frames: np.ndarray | None = None  # (T+1, H, W, 3) uint8 when recorded


@torch.no_grad()
def play_episode(env, vae, model, shape: ControllerShape, params: np.ndarray, env_seed: int,
                 record: bool = False) -> EpisodeResult:
    """One episode of the controller `params` in `env` (already capped by its TimeLimit)."""
    start = time.perf_counter()
    frame, _ = env.reset(seed=env_seed)
    frames = [frame] if record else None
    weights = torch.as_tensor(params, dtype=torch.float32).unsqueeze(0)  # (1, n)
    state = model.initial_state(1)
    total, steps = 0.0, 0
    while True:
        z, _ = vae.encode(frames_to_tensor(frame[None]))  # (1, z): the mean of q(z | frame)
        action = act(shape, weights, controller_features(shape, z, state))  # (1, A)
        _, state = model.step(z, action, state)
        frame, reward, terminated, truncated, _ = env.step(action[0].numpy())
        total += float(reward)
        steps += 1
        if record:
            frames.append(frame)
        if terminated or truncated:
            break
    return EpisodeResult(total, steps, time.perf_counter() - start, np.stack(frames) if record else None)


_WORKER: dict[tuple, tuple] = {}


def run_episode(job: EpisodeJob) -> EpisodeResult:
    """Task: build (once per worker process) the env, Vision and Model, and play one episode (again,
    with a fresh engine, if the engine crashed)."""
    key = (job.vision_path, job.model_path, job.shape.game, job.max_episode_steps, job.frame_resize)

    def build():
        torch.set_num_threads(1)
        env = closed_at_exit(lambda: make_env(job.shape.game, job.frame_resize, job.max_episode_steps))
        _WORKER[key] = (env, load_vision(job.vision_path)[0], load_model(job.model_path)[0])

    def play():
        if key not in _WORKER:
            build()
        env, vae, model = _WORKER[key]
        return play_episode(env, vae, model, job.shape, job.params, job.env_seed, job.record)

    def drop():
        if key in _WORKER:
            _WORKER.pop(key)[0].close()

    return replayed_after_a_crash(play, drop, f"episode of seed {job.env_seed}")



def forget_worker(folder: str) -> None:
    """Close and forget what `run_episode` built in this process for the files under `folder` (the
    estimate's calibration plays in the main process)."""
    for key in [k for k in _WORKER if k[0].startswith(folder)]:
        _WORKER.pop(key)[0].close()
