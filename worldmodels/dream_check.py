"""Is the dream faithful enough to train in? Fixed policies in the dream and in the real game.

Before a controller is evolved inside the Model (thesis 3.1.4), play a few open-loop policies
(stand still, always left, always right, and Algorithm 1's random policy) both in the dream and in
the real environment, and compare how long each survives. A Model that is trained too little
overstates survival several-fold or ranks the policies differently (a Take Cover Model of 20 epochs
let standing still survive 951 dream steps against 163 real ones), and CMA-ES then exploits it
(thesis 5.2.2; README, "Results so far"). controller.py prints this table before its first
generation and writes `dream_check.csv` (`--dream_check N` episodes per policy, 0 to skip);

    python -m worldmodels.dream_check --tag dtc-quick/mdn-lstm

prints it for any trained Model.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
import torch

from envs import game_spec, make_env
from worldmodels.control.dream import dream, first_latents
from worldmodels.core import seeding
from worldmodels.core.artefacts import atomic_write
from worldmodels.core.cli import resolve
from worldmodels.core.errors import UserError, report_errors
from worldmodels.core.executors import closed_at_exit, make_executor, replayed_after_a_crash
from worldmodels.core.layout import stage_dir
from worldmodels.data.random_policy import RandomPolicy
from worldmodels.memory.mdnrnn import MODEL_FILE, load_model

CSV = "dream_check.csv"


def policy_names(game: str) -> tuple[str, ...]:
    """The open-loop policies checked for `game`."""
    if game == "DoomTakeCover":
        return ("still", "left", "right", "random")
    return ("still", "random")


def policy_actions(game: str, policy: str, steps: int, rng: np.random.Generator) -> np.ndarray:
    """(steps, A) float32 actions of `policy`: "still" (all zero), "left"/"right" (Take Cover's first or
    second button held) or "random" (Algorithm 1 with the game's rollout defaults, drawing from `rng`)."""
    spec = game_spec(game)
    actions = np.zeros((steps, spec.action_dim), np.float32)
    if policy in ("left", "right"):
        actions[:, 0 if policy == "left" else 1] = 1.0
    elif policy == "random":
        sample = RandomPolicy(spec.action_low, spec.action_high, rng, spec.balance_no_actions, spec.force_actions)
        actions[:] = [sample() for _ in range(steps)]
    elif policy != "still":
        raise ValueError(f"policy_actions: unknown policy {policy!r}")
    return actions


_ENVS: dict[tuple, object] = {}


def real_survival(job: tuple[str, str, int, int | None]) -> int:
    """Task: steps survived by an open-loop policy in the real game, `job` = (game, policy, seed, cap)."""
    game, policy, seed, cap = job
    steps = cap or game_spec(game).max_episode_steps
    actions = policy_actions(game, policy, steps, np.random.default_rng(seed))

    def play() -> int:
        if (game, cap) not in _ENVS:  # one engine per worker process: starting ViZDoom costs more than an episode
            _ENVS[game, cap] = closed_at_exit(lambda: make_env(game, 64, cap))
        env = _ENVS[game, cap]
        env.reset(seed=seed)
        for t, action in enumerate(actions, start=1):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                return t
        return steps

    def drop() -> None:
        if (game, cap) in _ENVS:
            _ENVS.pop((game, cap)).close()

    return replayed_after_a_crash(play, drop, f"{policy} episode of seed {seed}")


@torch.no_grad()
def dream_survival(model, z0: np.ndarray, actions: np.ndarray, temperature: float, done_threshold: float,
                   rng: np.random.Generator) -> np.ndarray:
    """Steps (B,) each dream of `actions` (T, B, A) from `z0` (B, z) survives (counting the step whose
    done probability passes `done_threshold`, as the controller's dream reward does)."""
    _, alive = dream(model, z0, actions, temperature, rng, done_threshold)
    return alive[1:].sum(0)


@dataclass(frozen=True)
class CheckRow:
    policy: str
    dream_mean: float
    dream_std: float
    real_mean: float
    real_std: float

    @property
    def ratio(self) -> float:
        return self.dream_mean / max(self.real_mean, 1.0)


def check(model, game: str, starts: np.ndarray, executor, episodes: int, dream_max_len: int,
          temperature: float, done_threshold: float, initial_z_noise: float, seed: int,
          max_episode_steps: int | None = None) -> list[CheckRow]:
    """Survival of each open-loop policy over `episodes` dreams (from random real first latents
    `starts` (N, z) plus noise, as the controller's dreams start) and `episodes` real games."""
    names = policy_names(game)
    jobs = [(game, name, seeding.int_seed(seed, seeding.DREAM_CHECK, p, e), max_episode_steps)
            for p, name in enumerate(names) for e in range(episodes)]
    real = np.zeros(len(jobs))
    for index, steps in executor.map_unordered(real_survival, jobs):
        real[index] = steps
    rows = []
    for p, name in enumerate(names):
        rng = seeding.generator(seed, seeding.DREAM_CHECK, p, episodes)
        z0 = starts[rng.integers(len(starts), size=episodes)]
        z0 = (z0 + initial_z_noise * rng.standard_normal(z0.shape)).astype(np.float32)
        actions = np.stack([policy_actions(game, name, dream_max_len, rng) for _ in range(episodes)], axis=1)
        steps = dream_survival(model, z0, actions, temperature, done_threshold, rng)
        reals = real[p * episodes:(p + 1) * episodes]
        rows.append(CheckRow(name, float(steps.mean()), float(steps.std()), float(reals.mean()), float(reals.std())))
    return rows


def verdict(rows: list[CheckRow], overstatement: float = 2.0) -> str | None:
    """A one-line warning when the dream overstates survival by more than `overstatement` times or
    ranks the policies differently from the real game; None when it looks faithful."""
    worst = max(rows, key=lambda r: r.ratio)
    if worst.ratio > overstatement:
        return (f"the dream overstates survival {worst.ratio:.1f}x for '{worst.policy}' "
                f"({worst.dream_mean:.0f} dreamed vs {worst.real_mean:.0f} real steps): train the Model longer")
    real_order = [r.policy for r in sorted(rows, key=lambda r: r.real_mean)]
    dream_order = [r.policy for r in sorted(rows, key=lambda r: r.dream_mean)]
    if real_order[0] != dream_order[0] or real_order[-1] != dream_order[-1]:
        return (f"the dream ranks the policies {' < '.join(dream_order)}, the real game {' < '.join(real_order)}: "
                "its dynamics may not respond to actions as the game does")
    return None


def format_rows(rows: list[CheckRow]) -> str:
    lines = [f"{'policy':<8} {'dream steps':>16} {'real steps':>16} {'dream/real':>10}"]
    lines += [f"{r.policy:<8} {r.dream_mean:>8.0f} ± {r.dream_std:<5.0f} {r.real_mean:>8.0f} ± {r.real_std:<5.0f} "
              f"{r.ratio:>10.2f}" for r in rows]
    return "\n".join(lines)


def write_csv(path, rows: list[CheckRow]) -> None:
    text = "policy,dream_mean,dream_std,real_mean,real_std,ratio\n" + "".join(
        f"{r.policy},{r.dream_mean:.2f},{r.dream_std:.2f},{r.real_mean:.2f},{r.real_std:.2f},{r.ratio:.3f}\n"
        for r in rows)
    with atomic_write(path) as temporary:
        temporary.write_text(text)


def run(settings, model, starts: np.ndarray) -> list[CheckRow]:
    """The check with a controller's settings (`--dream_check` episodes per policy), printed with its
    verdict."""
    episodes = settings.dream_check
    with make_executor(settings.cores, len(policy_names(settings.game)) * episodes) as executor:
        rows = check(model, settings.game, starts, executor, episodes, settings.dream_max_len, settings.temperature,
                     settings.done_threshold, settings.initial_z_noise, settings.seed, settings.max_episode_steps)
    print(f"dream check ({episodes} episodes per policy):")
    print(format_rows(rows))
    warning = verdict(rows)
    print(f"warning: {warning}" if warning else "the dream ranks and scales these policies like the real game")
    return rows


def main(argv: list[str] | None = None) -> list[CheckRow]:
    """`python -m worldmodels.dream_check --tag TAG [controller flags, --dream_check N episodes]`."""
    settings = resolve("controller", argv, __doc__)
    if settings.dream_check < 1:
        raise UserError(f"--dream_check {settings.dream_check}: give the episodes per policy (at least 1)")
    path = stage_dir(settings, "model") / MODEL_FILE
    if not path.exists():
        raise UserError(f"{path}: not found; run model.py first")
    model, model_settings = load_model(str(path))
    if not model_settings["predict_done"]:
        raise UserError(f"{path}: the dream check needs a Model trained with --predict_done")
    return run(settings, model, first_latents(settings, model_settings["z_dim"]))


if __name__ == "__main__":
    report_errors(main)(sys.argv[1:])
