"""Random rollouts on disk: one `rollout_NNNNNN.npz` per episode (thesis 3.1.1; its keys are
`rollout_schema`'s, docs/stages.md, Stage 1).

`collect_rollout` is the task a worker runs for one rollout id: it keeps a complete file that
matches the settings, and otherwise plays the episode with Algorithm 1 and writes the file
atomically. The rollout's seeds derive from `--seed` and its id alone, so the same id gives the
same rollout whatever the number of workers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from envs import game_spec, make_env
from envs.pommerman import FRAME_SIZE, PommeTeamCompetition, flatten_observation
from worldmodels.core import seeding
from worldmodels.core.artefacts import Field, array_headers, load_npz, save_npz
from worldmodels.core.errors import UserError
from worldmodels.core.executors import closed_at_exit, replayed_after_a_crash
from worldmodels.data.random_policy import RandomPolicy


def rollout_schema(frame_size: int, action_dim: int) -> dict[str, Field]:
    """The keys of a pixel game's rollout file, with T the number of actions."""
    return {
        "frames": Field(np.uint8, ("T+1", frame_size, frame_size, 3)),
        "actions": Field(np.float32, ("T", action_dim)),
        "rewards": Field(np.float32, ("T",)),
        "terminated": Field(np.bool_, ("T",)),
        "seed": Field(np.int64, ()),
    }


def state_rollout_schema() -> dict[str, Field]:
    """The keys of a Pommerman rollout file: the flattened 375-value state instead of frames."""
    return {
        "states": Field(np.uint8, ("T+1", FRAME_SIZE)),
        "actions": Field(np.float32, ("T", 1)),
        "rewards": Field(np.float32, ("T",)),
        "terminated": Field(np.bool_, ("T",)),
        "seed": Field(np.int64, ()),
    }


def rollout_path(folder: str | Path, rollout_id: int) -> Path:
    return Path(folder) / f"rollout_{rollout_id:06d}.npz"


def rollout_ids(folder: str | Path) -> list[int]:
    """The ids of the rollout files in `folder`, sorted."""
    return sorted(int(path.stem.split("_")[1]) for path in Path(folder).glob("rollout_[0-9]*.npz"))


@dataclass(frozen=True)
class RolloutJob:
    """Everything a worker needs to produce one rollout (picklable, seeds included)."""

    rollout_id: int
    path: str
    game: str
    frame_resize: int
    max_episode_steps: int
    seed: int
    repeat_probability: float
    force_actions: bool
    balance_no_actions: bool
    identity: dict  # the settings a kept file must have been made with


@dataclass(frozen=True)
class RolloutResult:
    rollout_id: int
    status: str  # "collected", "kept" (complete on disk) or "redone" (was corrupt or stale)
    steps: int
    total_reward: float
    terminated: bool
    seconds: float
    bytes: int
    reason: str = ""  # why a file was redone


def rollout_seeds(seed: int, rollout_id: int) -> tuple[int, np.random.Generator]:
    """The environment's reset seed and the policy's generator for rollout `rollout_id`."""
    env_seed = seeding.int_seed(seed, seeding.ROLLOUT, rollout_id, 0)
    return env_seed, seeding.generator(seed, seeding.ROLLOUT, rollout_id, 1)


_ENVS: dict[tuple, object] = {}


def _env(game: str, frame_resize: int, max_episode_steps: int):
    """One environment per worker process and configuration, reused across rollouts."""
    key = (game, frame_resize, max_episode_steps)
    if key not in _ENVS:
        import cv2  # lazy: only the workers of a pixel game resize frames

        cv2.setNumThreads(1)
        _ENVS[key] = closed_at_exit(lambda: make_env(game, frame_resize, max_episode_steps))
    return _ENVS[key]


def _drop_env(game: str, frame_resize: int, max_episode_steps: int) -> None:
    """Close and forget the environment of a crashed engine; the next `_env` call builds a fresh one."""
    env = _ENVS.pop((game, frame_resize, max_episode_steps), None)
    if env is not None:
        env.close()


def close_envs() -> None:
    """Close every environment this process keeps for its rollouts."""
    for key in list(_ENVS):
        _drop_env(*key)


def play_rollout(env, policy: RandomPolicy, env_seed: int, action_dim: int) -> dict[str, np.ndarray]:
    """Play one episode: the frame before each action and the last one, and what each action gave."""
    frame, _ = env.reset(seed=env_seed)
    frames, actions, rewards, terminals = [frame], [], [], []
    while True:
        action = policy()
        frame, reward, terminated, truncated, _ = env.step(action)
        frames.append(frame)
        actions.append(action)
        rewards.append(reward)
        terminals.append(terminated)
        if terminated or truncated:
            break
    return {
        "frames": np.stack(frames),
        "actions": np.asarray(actions, np.float32).reshape(len(actions), action_dim),
        "rewards": np.asarray(rewards, np.float32),
        "terminated": np.asarray(terminals, np.bool_),
        "seed": np.int64(env_seed),
    }


def read_rollout(path: str | Path, frame_size: int, action_dim: int) -> dict:
    """Load and check one rollout file (a problem is a UserError naming the file and key)."""
    return load_npz(path, rollout_schema(frame_size, action_dim))


def collect_rollout(job: RolloutJob) -> RolloutResult:
    """Keep rollout `job.rollout_id` if a complete file with these settings exists, else make it."""
    spec = game_spec(job.game)
    path = Path(job.path)
    reason = ""
    if path.exists():
        try:
            data = read_rollout(path, job.frame_resize, spec.action_dim)
            stale = {key for key, value in job.identity.items() if data["settings"].get(key) != value}
            if not stale:
                return RolloutResult(job.rollout_id, "kept", len(data["actions"]),
                                     float(data["rewards"].sum()), bool(data["terminated"][-1]), 0.0,
                                     path.stat().st_size)
            reason = f"{path}: made with other settings ({', '.join(sorted(stale))}); redoing it"
        except UserError as error:
            reason = f"{error}; redoing it"
    start = time.perf_counter()
    status = "redone" if reason else "collected"
    crashes: list[str] = []
    arrays = replayed_after_a_crash(lambda: _play_job(job, spec),
                                    lambda: _drop_env(job.game, job.frame_resize, job.max_episode_steps),
                                    f"{path}: rollout {job.rollout_id}", crashes)
    reason = "; ".join([reason, *crashes]) if reason else "; ".join(crashes)
    save_npz(path, arrays, job.identity | {"rollout_id": job.rollout_id})
    return RolloutResult(job.rollout_id, status, len(arrays["actions"]),
                         float(arrays["rewards"].sum()), bool(arrays["terminated"][-1]),
                         time.perf_counter() - start, path.stat().st_size, reason)


def _play_job(job: RolloutJob, spec) -> dict[str, np.ndarray]:
    """Play rollout `job.rollout_id` from its seeds alone, so that playing it again gives the same arrays."""
    env = _env(job.game, job.frame_resize, job.max_episode_steps)
    env_seed, rng = rollout_seeds(job.seed, job.rollout_id)
    policy = RandomPolicy(spec.action_low, spec.action_high, rng, job.balance_no_actions,
                          job.force_actions, job.repeat_probability)
    return play_rollout(env, policy, env_seed, spec.action_dim)


# The key of a rollout's observations: pixel `frames`, or Pommerman's flattened `states` (the thesis
# calls both "frames", 4.3.1.2).
OBSERVATION_KEYS = ("frames", "states")


def frame_count(path: str | Path) -> int:
    """T + 1 of a rollout file, read from its observations' header without decompressing them."""
    headers = array_headers(path)
    key = next((k for k in OBSERVATION_KEYS if k in headers), None)
    if key is None:
        raise UserError(f"{path}: corrupt or unreadable rollout (no {' or '.join(OBSERVATION_KEYS)} array)")
    return int(headers[key][0][0])


def load_frames(path: str) -> np.ndarray:
    """The observations of one rollout, `frames` (T+1, H, W, 3) or Pommerman's `states` (T+1, 375)
    (a task for the worker processes that feed the Vision)."""
    with np.load(path, allow_pickle=False) as data:
        key = next((k for k in OBSERVATION_KEYS if k in data.files), OBSERVATION_KEYS[0])
        try:
            return data[key]
        except (KeyError, ValueError, OSError) as error:
            raise UserError(f"{path}: cannot read {key!r} ({error})") from error


# ------------------------------------------------------------------------------------ Pommerman

AGENTS_PER_GAME = 4


def play_pommerman_game(env, policies: list[RandomPolicy], env_seed: int) -> list[dict[str, np.ndarray]]:
    """One game, as four rollouts: each agent's view (its flattened observation, thesis 4.3.1.2),
    its own actions and rewards; all four last until the game ends (dead agents stand still)."""
    observations, _ = env.reset(seed=env_seed)
    names = list(observations)
    states = [[flatten_observation(observations[a], np.uint8)] for a in names]
    actions: list[list[int]] = [[] for _ in names]
    rewards: list[list[float]] = [[] for _ in names]
    terminals: list[list[bool]] = [[] for _ in names]
    while env.agents:
        chosen = {a: int(policy()[0]) for a, policy in zip(names, policies, strict=True)}
        observations, reward, terminated, truncated, _ = env.step(chosen)
        for i, a in enumerate(names):
            states[i].append(flatten_observation(observations[a], np.uint8))
            actions[i].append(chosen[a])
            rewards[i].append(reward[a])
            terminals[i].append(terminated[a])
    return [{"states": np.stack(states[i]), "actions": np.asarray(actions[i], np.float32)[:, None],
             "rewards": np.asarray(rewards[i], np.float32), "terminated": np.asarray(terminals[i], np.bool_),
             "seed": np.int64(env_seed)} for i in range(len(names))]


def play_random_game(game_id: int, seed: int, max_episode_steps: int, repeat_probability: float,
                     balance_no_actions: bool = False, force_actions: bool = False) -> list[dict[str, np.ndarray]]:
    """Game `game_id` under `seed`, four agents acting with Algorithm 1, as four rollouts."""
    spec = game_spec("PommeTeamCompetition")
    env = PommeTeamCompetition(max_steps=max_episode_steps)
    env_seed, rng = rollout_seeds(seed, game_id)
    policies = [RandomPolicy(spec.action_low, spec.action_high, rng.spawn(1)[0], balance_no_actions,
                             force_actions, repeat_probability) for _ in range(AGENTS_PER_GAME)]
    return play_pommerman_game(env, policies, env_seed)


def collect_game(job: RolloutJob) -> RolloutResult:
    """Keep game `job.rollout_id`'s four rollouts (ids 4g..4g+3) if complete, else play the game."""
    folder = Path(job.path).parent
    paths = [rollout_path(folder, AGENTS_PER_GAME * job.rollout_id + i) for i in range(AGENTS_PER_GAME)]
    reason = ""
    if all(p.exists() for p in paths):
        try:
            data = [load_npz(p, state_rollout_schema()) for p in paths]
            if all(d["settings"].get(k) == v for d in data for k, v in job.identity.items()):
                return RolloutResult(job.rollout_id, "kept", len(data[0]["actions"]),
                                     float(data[0]["rewards"].sum()), bool(data[0]["terminated"][-1]), 0.0,
                                     sum(p.stat().st_size for p in paths))
            reason = f"{paths[0]}: made with other settings; redoing game {job.rollout_id}"
        except UserError as error:
            reason = f"{error}; redoing game {job.rollout_id}"
    start = time.perf_counter()
    rollouts = play_random_game(job.rollout_id, job.seed, job.max_episode_steps, job.repeat_probability,
                                job.balance_no_actions, job.force_actions)
    for i, (path, arrays) in enumerate(zip(paths, rollouts, strict=True)):
        save_npz(path, arrays, job.identity | {"rollout_id": AGENTS_PER_GAME * job.rollout_id + i,
                                               "game_id": job.rollout_id, "agent": i})
    return RolloutResult(job.rollout_id, "redone" if reason else "collected", len(rollouts[0]["actions"]),
                         float(rollouts[0]["rewards"].sum()), bool(rollouts[0]["terminated"][-1]),
                         time.perf_counter() - start, sum(p.stat().st_size for p in paths), reason)
