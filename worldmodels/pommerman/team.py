"""The Pommerman team: a pair of controllers playing as one team (thesis 3.1.4.3, 4.3.1.4-5).

Each member of the pair is its own World Models agent: at every step the Vision encodes that
member's 375-value frame `s_t` (its own view, `envs/pommerman/frame.py`) to `z_t` (the mean of
`encode`), the member's controller reads `[s_t, h_t, c_t]` (Table 4.12: `tanh(W [s, h, c] + b)`,
6 outputs, the action their argmax, thesis 3.3.2 method 1) and the member's own Model state steps
with `[z_t, a_t]`. The two members share the Vision and Model files but not their states.

The opponents are two SimpleAgents (`opponent="simple"`, each drawing from its own seeded
`random.Random`) or a frozen pair of controllers (`opponent="self-play"`), played the same way.
Where the agents stand is drawn per game (`TrialSetup`): which side of the board the team plays
(agents 0 and 2, or 1 and 3) and which member takes which corner of that side, so that a member
does not learn one corner only (thesis 3.1.4.3).

A game is a picklable task (`TeamJob`) carrying all its seeds, so its result does not depend on the
worker that played it. The team's result is +1 (win), -1 (loss) or 0 (tie, or a game cut short by
the curriculum's step cap before it was decided).
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from envs.pommerman import FRAME_SIZE, PommeTeamCompetition, SimpleAgent, flatten_observation
from envs.pommerman.constants import NUM_ACTIONS, Result
from worldmodels.control.policy import ControllerShape, act, controller_features, controller_shape
from worldmodels.core import seeding
from worldmodels.core.errors import UserError
from worldmodels.memory.mdnrnn import load_model
from worldmodels.vision.files import load_vision

GAME = "PommeTeamCompetition"
MEMBERS = 2  # controllers in a team (thesis 3.1.4.3)
WIN, TIE, LOSS = 1, 0, -1
OPPONENTS = ("simple", "self-play")


def team_shape(weights_type: int, inputs: str | None, z_dim: int, hidden_dim: int) -> ControllerShape:
    """One member's controller: 6 outputs over the inputs (6 x (375 + 512 + 512) + 6 = 8,400 for
    Table 4.12's "s,h,c" and the Model's 512 hidden units)."""
    return controller_shape(GAME, weights_type, inputs, z_dim, hidden_dim, NUM_ACTIONS, FRAME_SIZE)


# ------------------------------------------------------------------------------------ the games

@dataclass(frozen=True)
class TrialSetup:
    """Everything random about one game: the board's seed and where each agent stands."""

    env_seed: int
    team_slots: tuple[int, int]  # the board agents (0..3) played by member 0 and member 1
    opponent_slots: tuple[int, int]  # the board agents of the opponents' member 0 and member 1
    opponent_seeds: tuple[int, int]  # the SimpleAgents' random.Random seeds, by opponent member


def trial_setup(seed: int, key: tuple[int, ...], *items: int) -> TrialSetup:
    """The game of `key` (a name of `seeding`) and `items` under `seed`: the board, the team's side
    and each side's corners, drawn at random (thesis 3.1.4.3: "the locations of the agents were
    randomized, within the team, and on the board")."""
    rng = seeding.generator(seed, key, *items)
    env_seed = int(rng.integers(2**31))
    side = int(rng.integers(2))  # 0: the team is agents 0 and 2; 1: agents 1 and 3
    team = (side, side + 2) if rng.integers(2) == 0 else (side + 2, side)
    other = 1 - side
    opponents = (other, other + 2) if rng.integers(2) == 0 else (other + 2, other)
    seeds = tuple(int(s) for s in rng.integers(2**31, size=2))
    return TrialSetup(env_seed, team, opponents, seeds)


@dataclass(frozen=True)
class TeamJob:
    """One game of a pair against an opponent (picklable)."""

    vision_path: str
    model_path: str
    shape: ControllerShape
    team: np.ndarray  # (2, n) float32: member 0's and member 1's parameters
    setup: TrialSetup
    opponent: str  # "simple" or "self-play"
    opponent_team: np.ndarray | None  # (2, n) float32, the frozen pair for self-play
    cap: int | None  # stop after this many steps (the curriculum); None: play to the game's end
    max_steps: int = 800  # the game's own time-out (a tie)
    record: bool = False


@dataclass(frozen=True)
class GameResult:
    outcome: int  # WIN, TIE or LOSS for the team
    reward: float  # the team's cumulative reward from the game (+1 win, -1 loss or tie, 0 unfinished)
    steps: int
    seconds: float
    frames: np.ndarray | None = None  # (T+1, H, W, 3) uint8 when recorded
    survival: float = 0.0  # the share of the game's steps after which a member was alive, over both members


def state_latents(vision, states: torch.Tensor) -> torch.Tensor:
    """z (B, z) of frames `states` (B, 375): the mean of the Vision's `encode` of its input form
    (`frames_to_tensor`: each value scaled to [0, 1]); the AE's code is its mean (thesis 4.3.1.2)."""
    mu, _ = vision.encode(vision.frames_to_tensor(states))
    return mu


def model_actions(model, actions: torch.Tensor) -> torch.Tensor:
    """Actions (B, 1) as action indices, in the form the Model was trained on: the index itself (the
    rollouts' `actions` (T, 1)) or, for a Model with 6 action inputs, one-hot."""
    if model.action_dim == 1:
        return actions
    if model.action_dim == NUM_ACTIONS:
        return torch.nn.functional.one_hot(actions[:, 0].long(), NUM_ACTIONS).to(actions.dtype)
    raise UserError(f"the Model takes {model.action_dim} action inputs; Pommerman's is one action of "
                    f"{NUM_ACTIONS} (1 input: its index, or {NUM_ACTIONS}: one-hot)")


@torch.no_grad()
def play_team_game(env, vision, model, job: TeamJob) -> GameResult:
    """One game of `job.team` against its opponent in `env` (a PommeTeamCompetition)."""
    start = time.perf_counter()
    names = env.possible_agents
    setup = job.setup
    # The learned agents, in rows: the team's two members, then the frozen pair's in self-play.
    slots = list(setup.team_slots)
    params = [job.team]
    simple: dict[int, SimpleAgent] = {}
    if job.opponent == "self-play":
        slots += list(setup.opponent_slots)
        params.append(job.opponent_team)
    else:
        simple = {slot: SimpleAgent(random.Random(s)) for slot, s in zip(setup.opponent_slots, setup.opponent_seeds,
                                                                       strict=True)}
    weights = torch.as_tensor(np.concatenate(params), dtype=torch.float32)  # (k, n), k = 2 or 4
    state = model.initial_state(len(slots))  # one Model state per learned agent

    observations, _ = env.reset(seed=setup.env_seed)
    frames = [env.render()] if job.record else None
    reward, steps, infos = 0.0, 0, None
    alive_steps = 0  # summed over the team's two members
    while env.agents and (job.cap is None or steps < job.cap):
        s = torch.as_tensor(np.stack([flatten_observation(observations[names[i]], np.float32) for i in slots]))
        z = state_latents(vision, s)  # (k, z)
        a = act(job.shape, weights, controller_features(job.shape, z, state, s))  # (k, 1) action indices
        _, state = model.step(z, model_actions(model, a), state)
        actions = {names[slot]: int(a[row, 0]) for row, slot in enumerate(slots)}
        for slot, agent in simple.items():  # SimpleAgents act (and draw) only while alive
            if 10 + slot in observations[names[slot]]["alive"]:
                actions[names[slot]] = agent.act(observations[names[slot]])
        observations, rewards, _, _, infos = env.step(actions)
        reward += float(rewards[names[setup.team_slots[0]]])
        steps += 1
        alive = observations[names[setup.team_slots[0]]]["alive"]  # ids 10 + i of the living agents
        alive_steps += sum(10 + slot in alive for slot in setup.team_slots)
        if job.record:
            frames.append(env.render())
    outcome = TIE
    if infos is not None and infos[names[0]]["result"] == Result.Win:
        outcome = WIN if setup.team_slots[0] in infos[names[0]]["winners"] else LOSS
    return GameResult(outcome, reward, steps, time.perf_counter() - start,
                      np.stack(frames) if job.record else None, alive_steps / (MEMBERS * max(steps, 1)))


def load_agent_models(vision_path: str, model_path: str):
    """The Vision and Model every agent of a game uses, from their files: (vision, model)."""
    for path, stage in ((vision_path, "vision"), (model_path, "model")):
        if not Path(path).exists():
            raise UserError(f"{path}: not found; run {stage}.py first")
    vision, vision_settings = load_vision(vision_path)
    model, model_settings = load_model(model_path)
    if model_settings["z_dim"] != vision_settings["z_dim"]:
        raise UserError(f"{model_path}: the Model has z_dim {model_settings['z_dim']}, the Vision "
                        f"{vision_settings['z_dim']}; retrain model.py on this Vision's latents")
    return vision, model


_WORKER: dict[tuple, tuple] = {}


def run_team_game(job: TeamJob) -> GameResult:
    """Task: build (once per worker process) the env, Vision and Model, and play one game."""
    loader = load_agent_models
    key = (job.vision_path, job.model_path, loader)
    if key not in _WORKER:
        torch.set_num_threads(1)
        _WORKER[key] = loader(job.vision_path, job.model_path)
    vision, model = _WORKER[key]
    env_key = ("env", job.max_steps, job.record)
    if env_key not in _WORKER:
        _WORKER[env_key] = PommeTeamCompetition(render_mode="rgb_array" if job.record else None,
                                                max_steps=job.max_steps)
    return play_team_game(_WORKER[env_key], vision, model, job)


def forget_worker(folder: str) -> None:
    """Forget the Visions and Models `run_team_game` loaded in this process from under `folder`, and
    its environments (the estimate's calibration plays in the main process)."""
    for key in [k for k in _WORKER if k[0] == "env" or str(k[0]).startswith(folder)]:
        _WORKER.pop(key)


def play_games(executor, jobs: list[TeamJob]) -> list[GameResult]:
    """The results of `jobs` (in their order), played through `executor` (processes or Dask)."""
    results: dict[int, GameResult] = {}
    for index, result in executor.map_unordered(run_team_game, jobs):
        results[index] = result
    return [results[i] for i in range(len(jobs))]


def tally(outcomes) -> dict:
    """Wins, ties and losses of a list of outcomes, and their rates (thesis 4.3.1.5)."""
    outcomes = np.asarray(outcomes)
    n = len(outcomes)
    wins, ties, losses = (int((outcomes == value).sum()) for value in (WIN, TIE, LOSS))
    return {"games": n, "wins": wins, "ties": ties, "losses": losses,
            "win_rate": wins / n, "tie_rate": ties / n, "loss_rate": losses / n}
