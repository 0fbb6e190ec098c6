"""The Pommerman controller pair's parts for stages 4 and 5 (thesis 3.1.4.3, 4.3.1.4-5, Table 4.12).

`controller.py` (`train_pair`) evolves the pair and `test.py` (`test_pair`) measures its win rate;
this module holds what they play and count:

* `pair_fitness`: a generation's pairs, candidate i of each member's CMA-ES playing as one team,
  --trials games each (the same games for every pair of a generation); the fitness is the number
  of wins (Table 4.12), or with `--pair_fitness wins+survival` the wins plus half the members'
  mean survival;
* `evaluate_pair`: the mean pair against two SimpleAgents over --eval_rollouts games;
* `write_sample`, `write_pair_sidecars`: the pair's GIF and fitness curve;
* `print_win_rates`: the trained and the random pair side by side (thesis 5.3.1).

The files: `controller/controller.npz` holds `mean`, `best` float32 (2, n), the pair;
`controller/snapshot_GGGGG.npz` both CMA-ES states (`cma0/*`, `cma1/*`), the frozen opponent pair
`opponent` (2, n) and `opponent_generation`, the curriculum and the history
(`worldmodels.control.snapshots`); `test/results.npz` (`random_agent.npz`) `rewards` float32 (N,),
`steps`, `seeds`, `outcomes` int64 (N,) (1 win, 0 tie, -1 loss) and a JSON `summary`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from worldmodels.core import seeding
from worldmodels.core.artefacts import Field, load_npz, read_json
from worldmodels.core.layout import stage_dir
from worldmodels.core.media import write_gif
from worldmodels.core.plots import plot_log
from worldmodels.memory.mdnrnn import MODEL_FILE
from worldmodels.pommerman import team
from worldmodels.pommerman.team import MEMBERS, WIN, TeamJob, play_games, run_team_game, tally, team_shape, trial_setup
from worldmodels.vision.files import VISION_FILE

CONTROLLER_FILE = "controller.npz"
GAME_STEPS = 800  # the game's own time-out (a tie), envs.GAMES
SURVIVAL_WEIGHT = 0.5  # --pair_fitness wins+survival: at most half a win, so it only orders equal wins
SNAPSHOT_FIELDS = {"opponent": Field(np.float64, (MEMBERS, "n")), "opponent_generation": Field(np.int64, ())}
"""The pair's own entries in its snapshots, beside the two CMA-ES states."""
COLUMNS = ["generation", "mean", "best", "worst", "std", "sigma_0", "sigma_1", "max_timesteps",
           "opponent_generation", "eval_win_rate", "eval_tie_rate", "eval_loss_rate", "seconds"]


def paths_of(settings) -> tuple[str, str]:
    return str(stage_dir(settings, "vision") / VISION_FILE), str(stage_dir(settings, "model") / MODEL_FILE)


def shape_for(weights_type: int, inputs: str | None, paths: tuple[str, str]):
    """A member's controller for the Vision and Model in `paths`; the settings are checked first."""
    team_shape(weights_type, inputs, 1, 1)  # a bad --weights_type or --controller_inputs fails before any file
    _, model = team.load_agent_models(*paths)
    return team_shape(weights_type, inputs, model.z_dim, model.hidden_dim)


def pair_fitness(settings, executor, paths, shape, pairs: np.ndarray, opponent: np.ndarray, generation: int,
                 cap: int | None) -> np.ndarray:
    """The fitness of each pair (lambda,) over --trials games; `pairs` (lambda, 2, n). Game t is the
    same for every pair of a generation (its board, sides, corners and SimpleAgents).

    `--pair_fitness wins`: the number of wins (Table 4.12). `wins+survival`: the wins plus half the
    mean share of the steps its members stayed alive (`GameResult.survival`), which orders pairs of
    equal wins (in [0, 0.5], so one more win always ranks higher)."""
    setups = [trial_setup(settings.seed, seeding.PAIR_TRIALS, generation, t) for t in range(settings.trials)]
    frozen = opponent.astype(np.float32) if settings.opponent == "self-play" else None
    jobs = [TeamJob(*paths, shape, pair.astype(np.float32), setup, settings.opponent, frozen, cap,
                    settings.max_episode_steps or GAME_STEPS)
            for pair in pairs for setup in setups]  # pair-major: pair i's trials are jobs i*trials..
    results = play_games(executor, jobs)
    outcomes = np.array([r.outcome for r in results]).reshape(len(pairs), settings.trials)
    wins = (outcomes == WIN).sum(1).astype(np.float64)  # Table 4.12: the number of wins
    if settings.pair_fitness == "wins":
        return wins
    survival = np.array([r.survival for r in results]).reshape(len(pairs), settings.trials)
    return wins + SURVIVAL_WEIGHT * survival.mean(1)


def evaluate_pair(settings, executor, paths, shape, means: np.ndarray, generation: int) -> dict:
    """The mean pair against SimpleAgents over --eval_rollouts full games (thesis 4.3.1.5)."""
    jobs = [TeamJob(*paths, shape, means.astype(np.float32),
                    trial_setup(settings.seed, seeding.PAIR_EVAL, generation, i), "simple", None, None,
                    settings.max_episode_steps or GAME_STEPS) for i in range(settings.eval_rollouts)]
    return tally([r.outcome for r in play_games(executor, jobs)])


def write_sample(settings, folder: Path, paths, shape, means: np.ndarray, generation: int) -> None:
    """A GIF of the mean pair against SimpleAgents (half size: 176 x 176)."""
    job = TeamJob(*paths, shape, means.astype(np.float32), trial_setup(settings.seed, seeding.PAIR_GIF,
                                                                       generation),
                  "simple", None, None, settings.max_episode_steps or GAME_STEPS, record=True)
    result = run_team_game(job)
    write_gif(folder / "samples" / f"real_{generation:05d}.gif", result.frames[:, ::2, ::2], fps=8)


def write_pair_sidecars(settings, folder: Path) -> None:
    """The pair's missing fitness curve and GIF, from `controller.npz` and its log."""
    if not (folder / "rewards.png").exists():
        ys = ["best", "mean"] + (["eval_win_rate"] if settings.eval_interval else [])
        plot_log(folder / "log.csv", "generation", ys, folder / "rewards.png",
                 title=f"Controller pair ({settings.opponent}): wins out of {settings.trials}")
    data = load_npz(folder / CONTROLLER_FILE)
    generation = data["settings"]["generation"]
    if not (folder / "samples" / f"real_{generation:05d}.gif").exists():
        paths = paths_of(settings)
        shape = shape_for(settings.weights_type, settings.controller_inputs, paths)
        write_sample(settings, folder, paths, shape, data["mean"], generation)


def is_team_folder(folder: Path) -> bool:
    recorded = folder / "settings.json"
    return recorded.exists() and read_json(recorded).get("game") == "PommeTeamCompetition"


def print_win_rates(folder: Path) -> None:
    """The trained and the random pair against SimpleAgents (thesis 5.3.1: 18% against 12%)."""
    print(f"\n{'team':<14}{'games':>7}{'wins':>7}{'ties':>7}{'losses':>8}{'win rate':>10}")
    for label, file in (("random pair", "random_agent.npz"), ("trained pair", "results.npz")):
        if (folder / file).exists():
            s = json.loads(str(load_npz(folder / file)["summary"]))
            print(f"{label:<14}{s['games']:>7}{s['wins']:>7}{s['ties']:>7}{s['losses']:>8}{s['win_rate']:>10.1%}")
