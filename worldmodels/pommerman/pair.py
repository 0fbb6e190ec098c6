"""Stages 4 and 5 for Pommerman: the controller pair and its win rate (thesis 3.1.4.3, 4.3.1.4-5,
Table 4.12). `controller.py` and `test.py` hand a PommeTeamCompetition run to `train_pair` and
`pair_win_rate`.

Stage 4. Two CMA-ES, one per team member, each with its own state, evolve the pair. Each
generation, candidate i of the first and candidate i of the second play as one team, --trials
games (each a seeded task of the executor: board, sides and corners, SimpleAgent generators); the
pair's fitness is its number of wins over those games (Table 4.12: the target of 15 is 15 wins out
of 16), and both CMA-ES are told the same fitness vector. The opponents are a frozen copy of the
two current means, refreshed every --self_play_interval generations (`--opponent self-play`), or
two SimpleAgents (`--opponent simple`). `--curriculum START,STEP` caps the games' steps (an
undecided game is not a win). Every --eval_interval generations the mean pair plays
--eval_rollouts games against SimpleAgents.

    controller/controller.npz      `mean`, `best` float32 (2, n): the pair + settings
    controller/snapshot_GGGGG.npz  `cma0/*`, `cma1/*` (both CMA-ES states), `opponent` (2, n) and
                                   `opponent_generation` (the frozen pair), `curriculum`, `history`
    controller/log.csv, rewards.png, samples/real_GGGGG.gif

Stage 5. The trained pair (the two means) plays --rollouts games against SimpleAgents (thesis
4.3.1.5: 100); with --random_agent a pair of N(0, 1) weights, new for every game. The win rate is
printed and saved:

    test/results.npz (random_agent.npz)  rewards float32 (N,), steps int64 (N,), seeds int64 (N,),
                                         outcomes int64 (N,) (1 win, 0 tie, -1 loss), summary (JSON)
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from worldmodels.control.cmaes import CMAES
from worldmodels.control.curriculum import Curriculum
from worldmodels.core import seeding
from worldmodels.core.artefacts import Field, load_npz, read_json, save_npz
from worldmodels.core.devices import set_threads
from worldmodels.core.errors import UserError
from worldmodels.core.executors import Stragglers, make_executor
from worldmodels.core.layout import finish_stage, prepare_stage, stage_dir
from worldmodels.core.logs import CSVLog
from worldmodels.core.media import write_gif
from worldmodels.core.plots import plot_log
from worldmodels.core.records import Inputs
from worldmodels.memory.mdnrnn import MODEL_FILE
from worldmodels.pommerman import team
from worldmodels.pommerman.team import MEMBERS, WIN, TeamJob, play_games, run_team_game, tally, team_shape, trial_setup
from worldmodels.vision.files import VISION_FILE

CONTROLLER_FILE = "controller.npz"
SNAPSHOT = re.compile(r"snapshot_(\d{5})\.npz$")
KEEP_SNAPSHOTS = 2
GAME_STEPS = 800  # the game's own time-out (a tie), envs.GAMES
# Keys of the draws under seeding.CONTROLLER (0-6 are the single controller's, controller.py) and
# seeding.TEST (0-1 are test.py's).
X0, CMA_RNG, TRIAL, EVAL, SAMPLE = 8, 9, 10, 11, 12
TEST_GAME, RANDOM_PAIR = 2, 3
SURVIVAL_WEIGHT = 0.5  # --pair_fitness wins+survival: at most half a win, so it only orders equal wins
COLUMNS = ["generation", "mean", "best", "worst", "std", "sigma_0", "sigma_1", "max_timesteps",
           "opponent_generation", "eval_win_rate", "eval_tie_rate", "eval_loss_rate", "seconds"]


def paths_of(settings) -> tuple[str, str]:
    return str(stage_dir(settings, "vision") / VISION_FILE), str(stage_dir(settings, "model") / MODEL_FILE)


def shape_for(weights_type: int, inputs: str | None, paths: tuple[str, str]):
    """A member's controller for the Vision and Model in `paths`; the settings are checked first."""
    team_shape(weights_type, inputs, 1, 1)  # a bad --weights_type or --controller_inputs fails before any file
    _, model = team.load_agent_models(*paths)
    return team_shape(weights_type, inputs, model.z_dim, model.hidden_dim)


# ------------------------------------------------------------------------------------ stage 4

def pair_fitness(settings, executor, paths, shape, pairs: np.ndarray, opponent: np.ndarray, generation: int,
                 cap: int | None) -> np.ndarray:
    """The fitness of each pair (lambda,) over --trials games; `pairs` (lambda, 2, n). Game t is the
    same for every pair of a generation (its board, sides, corners and SimpleAgents).

    `--pair_fitness wins`: the number of wins (Table 4.12). `wins+survival`: the wins plus half the
    mean share of the steps its members stayed alive (`GameResult.survival`), which orders pairs of
    equal wins (in [0, 0.5], so one more win always ranks higher)."""
    setups = [trial_setup(settings.seed, seeding.CONTROLLER, TRIAL, generation, t) for t in range(settings.trials)]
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
                    trial_setup(settings.seed, seeding.CONTROLLER, EVAL, generation, i), "simple", None, None,
                    settings.max_episode_steps or GAME_STEPS) for i in range(settings.eval_rollouts)]
    return tally([r.outcome for r in play_games(executor, jobs)])


def latest_snapshot(folder: Path) -> Path | None:
    snapshots = sorted(p for p in folder.glob("snapshot_*.npz") if SNAPSHOT.search(p.name))
    return snapshots[-1] if snapshots else None


def save_state(folder: Path, optimizers: list[CMAES], opponent: np.ndarray, opponent_generation: int,
               curriculum: Curriculum, history: list[dict], settings) -> None:
    path = folder / f"snapshot_{optimizers[0].generation:05d}.npz"
    arrays = {f"cma{k}/{key}": value for k, es in enumerate(optimizers) for key, value in es.state_arrays().items()}
    arrays["opponent"] = np.asarray(opponent, np.float64)
    arrays["opponent_generation"] = np.asarray(opponent_generation, np.int64)
    arrays["curriculum"] = np.asarray(json.dumps(dataclasses.asdict(curriculum)))
    arrays["history"] = np.asarray(json.dumps(history))
    save_npz(path, arrays, dataclasses.asdict(settings))
    for old in sorted(folder.glob("snapshot_*.npz"))[:-KEEP_SNAPSHOTS]:
        old.unlink()


def load_state(path: Path, n: int):
    """(optimizers, opponent, opponent_generation, curriculum, history) from a pair's snapshot."""
    data = load_npz(path, {"opponent": Field(np.float64, (MEMBERS, "n")), "opponent_generation": Field(np.int64, ())})
    try:
        optimizers = [CMAES.from_state_arrays({k[len(f"cma{m}/"):]: v for k, v in data.items()
                                               if k.startswith(f"cma{m}/")}) for m in range(MEMBERS)]
    except ValueError as error:
        raise UserError(f"{path}: not a snapshot of a Pommerman controller pair ({error})") from error
    if any(es.n != n for es in optimizers) or data["opponent"].shape[1] != n:
        raise UserError(f"{path}: a snapshot of {optimizers[0].n} parameters per member, but these settings "
                        f"need {n}; pass --no_resume to start over")
    return (optimizers, data["opponent"], int(data["opponent_generation"]),
            Curriculum(**json.loads(str(data["curriculum"]))), json.loads(str(data["history"])))


def write_sample(settings, folder: Path, paths, shape, means: np.ndarray, generation: int) -> None:
    """A GIF of the mean pair against SimpleAgents (half size: 176 x 176)."""
    job = TeamJob(*paths, shape, means.astype(np.float32), trial_setup(settings.seed, seeding.CONTROLLER, SAMPLE,
                                                                       generation),
                  "simple", None, None, settings.max_episode_steps or GAME_STEPS, record=True)
    result = run_team_game(job)
    write_gif(folder / "samples" / f"real_{generation:05d}.gif", result.frames[:, ::2, ::2], fps=8)


def agent_inputs(settings) -> dict[str, Inputs]:
    """The Vision and Model every learned agent uses (`worldmodels.core.records`)."""
    vision, model = stage_dir(settings, "vision"), stage_dir(settings, "model")
    return {VISION_FILE: Inputs(vision, (VISION_FILE,)), MODEL_FILE: Inputs(model, (MODEL_FILE,))}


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


def train_pair(settings) -> Path:
    """Stage 4 for Pommerman (the module's docstring); returns the controller's folder."""
    # 1. Settings; the Vision and Model every agent uses (thesis 3.1.4.3, Table 4.12).
    team_shape(settings.weights_type, settings.controller_inputs, 1, 1)  # a bad --weights_type fails first
    if settings.in_dream:
        raise UserError("--in_dream: the Pommerman pair is evolved in the real game (Table 4.12); pass "
                        "--no-in_dream")
    if settings.generations is None and settings.target_cumulative_reward is None:
        raise UserError("--generations and --target_cumulative_reward are both unset: give one to stop")
    set_threads(1)
    paths = paths_of(settings)
    shape = shape_for(settings.weights_type, settings.controller_inputs, paths)
    folder = prepare_stage(settings, "controller", agent_inputs(settings))

    # 2. Two CMA-ES from x0 ~ N(0, I) each (thesis 3.1.4.3: each its own state), or the latest snapshot.
    snapshot = Path(settings.resume_from) if settings.resume_from else latest_snapshot(folder)
    if snapshot is not None:
        optimizers, opponent, opponent_generation, curriculum, history = load_state(snapshot, shape.parameters)
        print(f"resuming from {snapshot} after generation {optimizers[0].generation}")
    else:
        optimizers = [CMAES(seeding.generator(settings.seed, seeding.CONTROLLER, X0, m).standard_normal(
                                shape.parameters), settings.sigma_init,
                            seed=seeding.generator(settings.seed, seeding.CONTROLLER, CMA_RNG, m),
                            lambda_=settings.lambda_, mu=settings.mu, diagonal=settings.diagonal, maximize=True)
                      for m in range(MEMBERS)]
        opponent = np.stack([es.mean for es in optimizers])  # the first frozen pair: the starting means
        opponent_generation, curriculum, history = 0, Curriculum.from_setting(settings.curriculum), []

    # 3. Generations: pair candidate i with candidate i, play, tell both the same wins.
    limit = settings.max_episode_steps or GAME_STEPS
    target = settings.target_cumulative_reward
    stragglers = None if settings.straggler_timeout == 0 else Stragglers(settings.straggler_timeout or None)
    with make_executor(settings.cores, cluster=settings.cluster, stragglers=stragglers) as executor, \
            CSVLog(folder / "log.csv", COLUMNS, resume_after=("generation", optimizers[0].generation)) as log, \
            tqdm(total=settings.generations, initial=optimizers[0].generation, unit="generation",
                 desc="controller pair", dynamic_ncols=True) as bar:
        while not any(es.stop(max_generations=settings.generations) for es in optimizers) and not (
                target is not None and history and history[-1]["best"] >= target):
            start = time.perf_counter()
            generation = optimizers[0].generation
            pairs = np.stack([es.ask() for es in optimizers], axis=1)  # (lambda, 2, n): pair i = candidates i
            cap = curriculum.cap(limit)
            fitness = pair_fitness(settings, executor, paths, shape, pairs, opponent, generation, cap)
            for member, es in enumerate(optimizers):
                es.tell(pairs[:, member], fitness)  # the same fitness vector for both
            curriculum.update(float(fitness.max()))
            row = dict(generation=generation + 1, mean=float(fitness.mean()), best=float(fitness.max()),
                       worst=float(fitness.min()), std=float(fitness.std()), sigma_0=optimizers[0].sigma,
                       sigma_1=optimizers[1].sigma, max_timesteps=cap if cap is not None else "",
                       opponent_generation=opponent_generation if settings.opponent == "self-play" else "",
                       eval_win_rate="", eval_tie_rate="", eval_loss_rate="")
            if settings.opponent == "self-play" and (generation + 1) % settings.self_play_interval == 0:
                opponent, opponent_generation = np.stack([es.mean for es in optimizers]), generation + 1
            if settings.eval_interval and (generation + 1) % settings.eval_interval == 0:
                rates = evaluate_pair(settings, executor, paths, shape, np.stack([es.mean for es in optimizers]),
                                      generation + 1)
                row |= {f"eval_{key}": rates[key] for key in ("win_rate", "tie_rate", "loss_rate")}
            row["seconds"] = round(time.perf_counter() - start, 3)
            history.append(row)
            log.write(row)
            bar.update()
            bar.set_postfix(best=f"{row['best']:.0f}", mean=f"{row['mean']:.2f}", cap=cap)
            if (generation + 1) % settings.snapshot_interval == 0:
                save_state(folder, optimizers, opponent, opponent_generation, curriculum, history, settings)
    save_state(folder, optimizers, opponent, opponent_generation, curriculum, history, settings)

    # 4. The pair, the record of what is complete, its fitness curve and a GIF of it against SimpleAgents.
    (folder / "rewards.png").unlink(missing_ok=True)  # of an earlier run's log, if any
    means = np.stack([es.mean for es in optimizers]).astype(np.float32)
    save_npz(folder / CONTROLLER_FILE,
             {"mean": means, "best": np.stack([es.best_x for es in optimizers]).astype(np.float32)},
             dataclasses.asdict(settings) | {"parameters": shape.parameters, "members": MEMBERS,
                                             "generation": optimizers[0].generation})
    finish_stage(folder, [CONTROLLER_FILE])
    write_pair_sidecars(settings, folder)
    best = max(h["best"] for h in history) if history else math.nan
    print(f"controller pair after {optimizers[0].generation} generations in {folder / CONTROLLER_FILE} "
          f"(best: {best:.0f} wins out of {settings.trials})")
    return folder


# ------------------------------------------------------------------------------------ stage 5

def pair_win_rate(settings, controller: dict, inputs: dict[str, Inputs], record: str) -> dict:
    """Stage 5 for Pommerman: the win rate against SimpleAgents over --rollouts games; `controller`
    holds the controller's settings (from its file, or the tag's for the random pair); `inputs` and
    `record` are test.py's (`worldmodels.core.records`)."""
    paths = paths_of(settings)
    shape = shape_for(controller["weights_type"], controller.get("controller_inputs"), paths)
    n = shape.parameters
    if settings.random_agent:  # thesis 5.3.1: "a randomly initialized team"; new weights every game
        pairs = [seeding.generator(settings.seed, seeding.TEST, RANDOM_PAIR, i).standard_normal((MEMBERS, n))
                 for i in range(settings.rollouts)]
    else:
        path = stage_dir(settings, "controller") / CONTROLLER_FILE
        if not path.exists():
            raise UserError(f"{path}: no trained controller; run controller.py first (or test --random_agent)")
        pairs = [load_npz(path, {"mean": Field(np.float32, (MEMBERS, n))})["mean"]] * settings.rollouts
    folder = prepare_stage(settings, "test", inputs, record, resumable=False)

    # Every game against two SimpleAgents, its board, sides and corners seeded by its number.
    setups = [trial_setup(settings.seed, seeding.TEST, TEST_GAME, i) for i in range(settings.rollouts)]
    jobs = [TeamJob(*paths, shape, pairs[i].astype(np.float32), setups[i], "simple", None, None,
                    settings.max_episode_steps or GAME_STEPS, record=i < settings.record)
            for i in range(settings.rollouts)]
    name = "random_agent" if settings.random_agent else "results"
    results = {}
    with make_executor(settings.cores, len(jobs)) as executor:
        for i, result in tqdm(executor.map_unordered(run_team_game, jobs), total=len(jobs), unit="game",
                              desc=f"test ({'random pair' if settings.random_agent else 'trained pair'})",
                              dynamic_ncols=True):
            results[i] = result
            if result.frames is not None:
                write_gif(folder / "samples" / f"{'random_pair' if settings.random_agent else 'pair'}_{i:04d}.gif",
                          result.frames[:, ::2, ::2], fps=8)
    results = [results[i] for i in range(len(jobs))]
    rewards = np.array([r.reward for r in results], np.float32)
    stats = tally([r.outcome for r in results]) | {
        "episodes": len(results), "mean": float(rewards.mean()), "std": float(rewards.std()),
        "best": float(rewards.max()), "worst": float(rewards.min())}
    save_npz(folder / f"{name}.npz",
             {"rewards": rewards, "steps": np.array([r.steps for r in results], np.int64),
              "seeds": np.array([s.env_seed for s in setups], np.int64),
              "outcomes": np.array([r.outcome for r in results], np.int64), "summary": np.asarray(json.dumps(stats))},
             dataclasses.asdict(settings))
    print_win_rates(folder)
    return stats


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
