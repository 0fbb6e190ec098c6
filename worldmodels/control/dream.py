"""Dreams: rollouts inside the Model (thesis 3.1.3, Figure 3.4).

From a real first latent, feed actions to the MDN-RNN, sample z_{t+1} from its mixture with the
Numba sampler (Algorithm 2, with temperature) and feed it back, until the done head says the
episode ended or a step cap is reached. A batch of dreams steps together.

The dream is where the controller trains and it calls the policy, so it lives in `control` beside
it (in `memory` it would close a circle, memory -> control -> memory).
"""

from __future__ import annotations

import numpy as np
import torch

from envs import game_spec
from worldmodels.control.policy import act, controller_features
from worldmodels.core.errors import UserError
from worldmodels.core.layout import stage_dir
from worldmodels.data.episodes import load_episode
from worldmodels.data.rollouts import rollout_ids, rollout_path
from worldmodels.memory.mdnrnn import select_rows
from worldmodels.memory.sampler import draw, sample_mixture


def first_latents(settings, z_dim: int) -> np.ndarray:
    """mu of the first frame of every real rollout: where the dreams start (thesis 3.1.4)."""
    rollouts, latents = stage_dir(settings, "random_rollouts"), stage_dir(settings, "vision") / "latents"
    action_dim = game_spec(settings.game).action_dim
    firsts = [load_episode((i, str(rollout_path(rollouts, i)), str(rollout_path(latents, i)), z_dim,
                            action_dim)).mu[0] for i in rollout_ids(rollouts)]
    if not firsts:
        raise UserError(f"{rollouts}: no rollouts to start the dreams from")
    return np.stack(firsts)


def scripted_actions(game: str, steps: int) -> np.ndarray:
    """The pre-defined actions of the dream GIFs (thesis 5.2.2): (steps, A) float32.

    Take Cover: left for 100 steps, then right for 100, repeated. CarRacing: accelerate for 50
    steps, then steer left for 25 and right for 25 while easing off, repeated. Pommerman: walk up,
    right, down and left for 10 steps each, repeated.
    """
    t = np.arange(steps)
    if game == "DoomTakeCover":
        left = (t // 100) % 2 == 0
        return np.stack([left, ~left], axis=1).astype(np.float32)
    if game == "CarRacing":
        phase = t % 100
        steer = np.where(phase < 50, 0.0, np.where(phase < 75, -1.0, 1.0))
        gas = np.where(phase < 50, 1.0, 0.3)
        return np.stack([steer, gas, np.zeros(steps)], axis=1).astype(np.float32)
    if game == "PommeTeamCompetition":  # the action index: up, right, down, left for 10 steps each
        return np.array([1, 4, 2, 3], np.float32)[(t // 10) % 4, None]
    raise ValueError(f"scripted_actions: no script for {game!r}")


@torch.no_grad()
def dream(model, z0: np.ndarray, actions: np.ndarray, temperature: float, rng: np.random.Generator,
          done_threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Dream from `z0` (B, z) under `actions` (T, B, A).

    Returns the latents (T+1, B, z) and a mask (T+1, B) of the steps each dream was alive for:
    a dream stops after the step whose done probability exceeds `done_threshold`.
    """
    device = next(model.parameters()).device
    T, B = actions.shape[:2]
    z = np.zeros((T + 1, B, z0.shape[1]), np.float32)
    alive = np.zeros((T + 1, B), bool)
    z[0], alive[0] = z0, True
    state = None
    running = np.ones(B, bool)
    for t in range(T):
        prediction, state = model.step(torch.as_tensor(z[t], device=device),
                                       torch.as_tensor(actions[t], device=device), state, in_place=True)
        mixture = prediction.mixture
        shared = mixture.logpi.shape[-2] == 1
        uniforms, normals = draw(rng, B, z0.shape[1], shared)
        z[t + 1] = sample_mixture(mixture.logpi.cpu().numpy(), mixture.mu.cpu().numpy(),
                                  mixture.logsigma.cpu().numpy(), uniforms, normals, temperature)
        alive[t + 1] = running
        if prediction.done_logit is not None:
            running &= model.done_probability(prediction.done_logit).cpu().numpy() <= done_threshold
        if not running.any():
            break
    return z, alive


COMPACT_SHARE = 1 / 8
"""Finished episodes stay in the batch (masked) until they are this share of it: removing them copies
the whole state, which for a DNC costs about what a step does."""


@torch.no_grad()
def dream_returns(model, shape, params: np.ndarray, z0: np.ndarray, max_steps: int, temperature: float,
                  done_threshold: float, rngs: list[np.random.Generator],
                  record: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Cumulative rewards of a batch of dreamed episodes, all stepping together (thesis 3.1.4).

    Episode b is played by the controller `params[b]` (B, n) from the latent `z0[b]` (B, z) and draws
    its samples from its own generator `rngs[b]`, so its return is the same whether it is dreamed
    alone or in a batch. It earns 1 per step survived and ends when the done head exceeds
    `done_threshold` or after `max_steps`. Finished episodes leave the batch (a few at a time, see
    `COMPACT_SHARE`), so a generation costs about what its living episodes cost. With `record`, also
    returns the latents (T+1, z) of episode 0.
    """
    device = next(model.parameters()).device
    B, z_dim = len(params), z0.shape[1]
    returns = np.zeros(B, np.float32)
    episode = np.arange(B)  # the episode in each row of the batch
    live = np.ones(B, bool)  # whether that episode still runs (finished ones wait to be removed)
    weights = torch.as_tensor(params, dtype=torch.float32, device=device)
    z = torch.as_tensor(z0, dtype=torch.float32, device=device)
    state = model.initial_state(B, device)
    trace = [z0[0]] if record else None
    for _ in range(max_steps):
        actions = act(shape, weights[episode], controller_features(shape, z, state))
        prediction, state = model.step(z, actions, state, in_place=True)
        mixture = prediction.mixture
        shared = mixture.logpi.shape[-2] == 1
        draws = [draw(rngs[b], 1, z_dim, shared) for b in episode[live]]
        uniforms, normals = np.concatenate([u for u, _ in draws]), np.concatenate([n for _, n in draws])
        z_next = np.zeros((len(episode), z_dim), np.float32)
        z_next[live] = sample_mixture(*(m.cpu().numpy()[live] for m in (mixture.logpi, mixture.mu, mixture.logsigma)),
                                      uniforms, normals, temperature)
        returns[episode[live]] += 1.0  # the reward of the dream: 1 per step alive (Table 4.6)
        if record and episode[0] == 0 and live[0]:
            trace.append(z_next[0])
        if prediction.done_logit is not None:
            live &= (model.done_probability(prediction.done_logit) <= done_threshold).cpu().numpy()
        if not live.any():
            break
        if (~live).sum() >= COMPACT_SHARE * len(live):
            episode, z_next = episode[live], z_next[live]
            state = select_rows(state, torch.as_tensor(live, device=device))
            live = np.ones(len(episode), bool)
        z = torch.as_tensor(z_next, dtype=torch.float32, device=device)
    return returns, (np.stack(trace) if record else None)
