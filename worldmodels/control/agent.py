"""The agent in the real environment: Vision, Model and Controller together (thesis 3.1.4, 3.1.5).

At each step the Vision encodes the frame to z_t (its mean), the Controller reads [z_t, h_t, ...]
and acts, and the Model steps with [z_t, a_t] to give the next h. An episode is a job with its
own seed, so results do not depend on which worker ran it.

A worker plays `LOCKSTEP` episodes together (`play_episodes`): one Vision encode, one controller
and one Model step per step for all of them, which at one episode a call cost mostly their
dispatch. `run_jobs` groups a list of episodes into such batches by their order in the list
alone, so the batches, and the results, are the same on any number of workers.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from envs import make_env
from worldmodels.control.policy import ControllerShape, act, controller_features
from worldmodels.core.executors import closed_at_exit, replayed_after_a_crash
from worldmodels.memory.mdnrnn import load_model, select_rows
from worldmodels.vision.files import load_vision
from worldmodels.vision.vae import frames_to_tensor

LOCKSTEP = 8
"""Episodes one task plays together. On the project's 2-core machine a Take Cover episode-step of
the thesis's MDN-DNC Agent costs about a third at 8 together of what it costs alone
(`python bench/bench_controller.py`, "Real episodes"); more together gain less, and leave fewer
tasks to share among the workers."""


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

    @property
    def worker_key(self) -> tuple:
        """What a worker builds for this episode: its environments, Vision and Model."""
        return self.vision_path, self.model_path, self.shape.game, self.max_episode_steps, self.frame_resize


@dataclass(frozen=True)
class EpisodeResult:
    reward: float
    steps: int
    seconds: float  # its share, by steps, of its lockstep batch's time
    frames: np.ndarray | None = None  # (T+1, H, W, 3) uint8 when recorded


@torch.no_grad()
def play_episodes(envs: Sequence, vae, model, shape: ControllerShape, params: np.ndarray,
                  env_seeds: Sequence[int], record: Sequence[bool] | None = None) -> list[EpisodeResult]:
    """Episodes in lockstep: episode k is played by the controller `params[k]` (K, n) in `envs[k]`
    (already capped by its TimeLimit) from `env_seeds[k]`; with `record[k]` its frames are kept.

    The living episodes step together; a finished one leaves the batch. The Vision encodes the
    frames in the contiguous layout: at a few frames a call oneDNN's channels-last convolutions
    (which the Vision's training uses) cost several times more on the CPU.
    """
    start = time.perf_counter()
    K = len(env_seeds)
    record = [False] * K if record is None else list(record)
    frames = np.stack([env.reset(seed=int(seed))[0] for env, seed in zip(envs, env_seeds, strict=True)])
    recorded = [[frame.copy()] if keep else None for frame, keep in zip(frames, record, strict=True)]
    weights = torch.as_tensor(np.asarray(params), dtype=torch.float32).reshape(K, -1)
    state = model.initial_state(K)
    rows = np.arange(K)  # the episode in each row of the batch
    totals, steps = np.zeros(K), np.zeros(K, np.int64)
    while len(rows):
        z, _ = vae.encode(frames_to_tensor(frames).contiguous())  # (rows, z): the mean of q(z | frame)
        action = act(shape, weights[rows], controller_features(shape, z, state))  # (rows, A)
        _, state = model.step(z, action, state)
        actions = action.numpy()
        running = np.ones(len(rows), bool)
        for i, k in enumerate(rows):
            frame, reward, terminated, truncated, _ = envs[k].step(actions[i])
            frames[i] = frame
            totals[k] += float(reward)
            steps[k] += 1
            if record[k]:
                recorded[k].append(frame)
            running[i] = not (terminated or truncated)
        if not running.all():
            rows, frames = rows[running], frames[running]
            if len(rows):
                state = select_rows(state, torch.as_tensor(running))
    seconds = (time.perf_counter() - start) * steps / max(int(steps.sum()), 1)
    return [EpisodeResult(float(totals[k]), int(steps[k]), float(seconds[k]),
                          np.stack(recorded[k]) if record[k] else None) for k in range(K)]


def play_episode(env, vae, model, shape: ControllerShape, params: np.ndarray, env_seed: int,
                 record: bool = False) -> EpisodeResult:
    """One episode of the controller `params` (n,) in `env` (already capped by its TimeLimit)."""
    return play_episodes([env], vae, model, shape, np.asarray(params)[None], [env_seed], [record])[0]


_WORKER: dict[tuple, tuple] = {}


def run_episodes(jobs: Sequence[EpisodeJob]) -> list[EpisodeResult]:
    """Task: play `jobs` (episodes of one Vision, Model and cap) in lockstep, building once per worker
    process the environments, Vision and Model (and again, with fresh engines, if an engine crashed)."""
    key = jobs[0].worker_key
    if any(job.worker_key != key for job in jobs):
        raise ValueError("run_episodes: the episodes of one task must share their Vision, Model, game and cap")
    first = jobs[0]

    def build():
        torch.set_num_threads(1)
        _WORKER[key] = ([], load_vision(first.vision_path)[0], load_model(first.model_path)[0])

    def play():
        if key not in _WORKER:
            build()
        envs, vae, model = _WORKER[key]
        while len(envs) < len(jobs):
            envs.append(closed_at_exit(lambda: make_env(first.shape.game, first.frame_resize,
                                                        first.max_episode_steps)))
        return play_episodes(envs[:len(jobs)], vae, model, first.shape, np.stack([job.params for job in jobs]),
                             [job.env_seed for job in jobs], [job.record for job in jobs])

    def drop():
        if key in _WORKER:
            for env in _WORKER.pop(key)[0]:
                env.close()

    seeds = ", ".join(str(job.env_seed) for job in jobs)
    return replayed_after_a_crash(play, drop, f"episode{'s' * (len(jobs) > 1)} of seed{'s' * (len(jobs) > 1)} {seeds}")


def run_episode(job: EpisodeJob) -> EpisodeResult:
    """Task: one episode (`run_episodes` of one)."""
    return run_episodes([job])[0]


def run_jobs(executor, jobs: Sequence[EpisodeJob], lockstep: int = LOCKSTEP) -> Iterator[tuple[int, EpisodeResult]]:
    """Play `jobs` on `executor` in lockstep batches of `lockstep` consecutive episodes, yielding
    (index in `jobs`, result) as each batch finishes."""
    batches = [tuple(jobs[i:i + lockstep]) for i in range(0, len(jobs), lockstep)]
    for b, results in executor.map_unordered(run_episodes, batches):
        for k, result in enumerate(results):
            yield b * lockstep + k, result


def lockstep_tasks(episodes: int, lockstep: int = LOCKSTEP) -> int:
    """How many tasks `run_jobs` makes of `episodes` episodes."""
    return -(-episodes // lockstep)


def forget_worker(folder: str) -> None:
    """Close and forget what `run_episodes` built in this process for the files under `folder` (the
    estimate's calibration plays in the main process)."""
    for key in [k for k in _WORKER if k[0].startswith(folder)]:
        for env in _WORKER.pop(key)[0]:
            env.close()
