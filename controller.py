"""Stage 4: evolve the Controller with CMA-ES, in the real environment or inside the dream
(thesis 3.1.4, 3.1.4.2, 3.3.2; Tables 4.3, 4.6).

Reads   vision/vision.npz, model/model.npz (and, in the dream, vision/latents/ for first frames)
Writes  DATA_DIR/GAME/EXPERIMENT/controller/
          controller.npz        the final mean and best parameters + settings
          snapshot_GGGGG.npz    the complete CMA-ES state, curriculum, history and generation
          log.csv, rewards.png  fitness per generation, and the real-environment tests of the mean
          samples/*.gif         the mean controller in the dream and in the real environment

Each generation, CMA-ES proposes --lambda_ candidates; each is scored by its mean cumulative reward
over --trials episodes with their own seeds. In the dream (--in_dream) all lambda x trials episodes
step the MDN-RNN together as one batch (`train_controller`).

Pommerman evolves a pair of controllers with two CMA-ES, one per team member (`train_pair`;
thesis 3.1.4.3, Table 4.12): candidate i of the first and candidate i of the second play as one
team, --trials games, and both CMA-ES are told the pair's number of wins. The opponents are a frozen
copy of the two current means, refreshed every --self_play_interval generations (`--opponent
self-play`), or two SimpleAgents (`--opponent simple`); every --eval_interval generations the mean
pair plays --eval_rollouts games against SimpleAgents (`worldmodels/pommerman/pair.py`).

    python controller.py --tag dtc/mdn-lstm
    python controller.py --tag cr0/mdn-lstm --cores 48
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from envs import game_spec, make_env
from worldmodels import dream_check
from worldmodels.control.agent import EpisodeJob, play_episode, run_jobs
from worldmodels.control.cmaes import CMAES
from worldmodels.control.curriculum import Curriculum
from worldmodels.control.dream import dream_returns, first_latents
from worldmodels.control.policy import ControllerShape, controller_shape
from worldmodels.control.snapshots import latest_snapshot, load_snapshot, save_snapshot
from worldmodels.core import seeding
from worldmodels.core.artefacts import load_npz, save_npz
from worldmodels.core.cli import resolve
from worldmodels.core.devices import set_threads, torch_device
from worldmodels.core.errors import UserError, report_errors
from worldmodels.core.executors import Stragglers, make_executor
from worldmodels.core.layout import finish_stage, prepare_stage, stage_dir, stage_status, stage_threads
from worldmodels.core.logs import CSVLog
from worldmodels.core.media import write_gif
from worldmodels.core.plots import plot_log
from worldmodels.core.records import Inputs, Status
from worldmodels.core.settings import ControllerSettings
from worldmodels.data.rollouts import rollout_ids, rollout_path
from worldmodels.memory.mdnrnn import MODEL_FILE, load_model
from worldmodels.pommerman import pair
from worldmodels.pommerman.team import MEMBERS, team_shape
from worldmodels.vision.files import VISION_FILE, load_vision
from worldmodels.vision.vae import tensor_to_frames

STAGE = "controller"
CONTROLLER_FILE = "controller.npz"
COLUMNS = ["generation", "mean", "best", "worst", "std", "sigma", "max_timesteps", "eval_mean", "eval_std",
           "seconds"]


def dream_starts(settings, starts: np.ndarray, generation: int, count: int,
                 key: tuple[int, ...] = seeding.CONTROLLER_DREAM_STARTS):
    """Per dreamed episode (candidate-major, --trials each): its generator and first latent, a random
    real rollout's first z plus --initial_z_noise (Table 4.6: z+ = N(0, 0.5))."""
    rngs = [seeding.generator(settings.seed, key, generation, c, t)
            for c in range(count) for t in range(settings.trials)]
    z0 = np.stack([starts[rng.integers(len(starts))] + settings.initial_z_noise * rng.standard_normal(starts.shape[1])
                   for rng in rngs])
    return rngs, z0


def dream_fitness(settings, model, shape, candidates, starts, generation, cap) -> np.ndarray:
    """Mean dreamed reward of each candidate over --trials episodes, all in one batch."""
    rngs, z0 = dream_starts(settings, starts, generation, len(candidates))
    params = np.repeat(candidates, settings.trials, axis=0)  # (lambda * trials, n), candidate-major
    returns, _ = dream_returns(model, shape, params, z0, cap, settings.temperature, settings.done_threshold, rngs)
    return returns.reshape(len(candidates), settings.trials).mean(1)


def real_jobs(settings, shape, paths, candidates, seeds, cap) -> list[EpisodeJob]:
    return [EpisodeJob(paths[0], paths[1], shape, candidate.astype(np.float32), seed, cap)
            for candidate in candidates for seed in seeds]


def real_fitness(settings, executor, shape, paths, candidates, generation, cap) -> np.ndarray:
    """Mean real reward of each candidate over --trials episodes with seeds per (generation, trial)."""
    seeds = [seeding.int_seed(settings.seed, seeding.CONTROLLER_TRIALS, generation, t) for t in range(settings.trials)]
    jobs = real_jobs(settings, shape, paths, candidates, seeds, cap)
    rewards = np.zeros(len(jobs))
    for index, result in run_jobs(executor, jobs):  # a candidate's trials in lockstep
        rewards[index] = result.reward
    return rewards.reshape(len(candidates), settings.trials).mean(1)


def evaluate_mean(settings, executor, shape, paths, mean, generation) -> tuple[float, float]:
    """The current mean in the real environment over --eval_rollouts episodes (thesis Figure 5.2)."""
    seeds = [seeding.int_seed(settings.seed, seeding.CONTROLLER_EVAL, generation, i)
             for i in range(settings.eval_rollouts)]
    jobs = real_jobs(settings, shape, paths, mean[None], seeds, settings.max_episode_steps)
    rewards = np.array([r.reward for _, r in run_jobs(executor, jobs)])
    return float(rewards.mean()), float(rewards.std())


def write_samples(settings, folder, vae, model, shape, mean, starts, generation) -> None:
    """GIFs of the mean controller in the dream and in the real environment (thesis 4.2.1.4)."""
    if settings.in_dream:
        rngs, z0 = dream_starts(settings, starts, generation, 1, seeding.CONTROLLER_DREAM_GIF)
        _, latents = dream_returns(model, shape, mean[None], z0[:1], settings.dream_max_len, settings.temperature,
                                   settings.done_threshold, rngs[:1], record=True)
        with torch.no_grad():
            decoded = vae.decode(torch.as_tensor(latents, dtype=torch.float32)).clamp(0, 1)
        write_gif(folder / "samples" / f"dream_{generation:05d}.gif", tensor_to_frames(decoded), fps=30, scale=4)
    env = make_env(settings.game, 64, settings.max_episode_steps)
    try:
        seed = seeding.int_seed(settings.seed, seeding.CONTROLLER_REAL_GIF, generation)
        result = play_episode(env, vae, model, shape, mean.astype(np.float32), seed, record=True)
    finally:
        env.close()
    write_gif(folder / "samples" / f"real_{generation:05d}.gif", result.frames, fps=30, scale=4)


def inputs(settings: ControllerSettings) -> dict[str, Inputs]:
    """What the controller is trained on: the Vision and the Model, and in the dream the latents its
    dreams start from (`worldmodels.core.records`)."""
    vision, model = stage_dir(settings, "vision"), stage_dir(settings, "model")
    groups = {VISION_FILE: Inputs(vision, (VISION_FILE,)), MODEL_FILE: Inputs(model, (MODEL_FILE,))}
    if settings.in_dream:
        rollouts = stage_dir(settings, "random_rollouts")
        groups["the latents"] = Inputs(vision, tuple(f"latents/{rollout_path('', i).name}"
                                                     for i in rollout_ids(rollouts)))
    return groups


def sidecars(settings: ControllerSettings) -> list[str]:
    """The reward curve and the GIFs of the final mean (in the dream and the real game; Pommerman's
    pair against SimpleAgents), named after the generation `controller.npz` records."""
    path = stage_dir(settings, STAGE) / CONTROLLER_FILE
    try:
        generation = load_npz(path)["settings"].get("generation") if path.exists() else None
    except UserError:  # corrupt: the stage writes it again (`status`)
        generation = None
    if not isinstance(generation, int):
        return ["rewards.png"]
    gifs = ["real"] + (["dream"] if settings.in_dream else [])
    return ["rewards.png"] + [f"samples/{kind}_{generation:05d}.gif" for kind in gifs]


def status(settings: ControllerSettings) -> Status:
    """Whether the controller is trained for these settings on this Vision and Model."""
    return stage_status(settings, STAGE, inputs(settings), [CONTROLLER_FILE], sidecars(settings), "this controller")


def is_complete(settings: ControllerSettings) -> bool:
    return status(settings).complete


def write_sidecars(settings: ControllerSettings) -> None:
    """The missing reward curve and GIFs, from `controller.npz` and its log."""
    folder = stage_dir(settings, STAGE)
    if settings.game == "PommeTeamCompetition":
        return pair.write_pair_sidecars(settings, folder)
    if not (folder / "rewards.png").exists():
        ys = ["best", "mean"] + (["eval_mean"] if settings.eval_interval else [])
        plot_log(folder / "log.csv", "generation", ys, folder / "rewards.png",
                 title=f"Controller ({settings.game}, {'dream' if settings.in_dream else 'real'})")
    if all((folder / name).exists() for name in sidecars(settings)):
        return
    data = load_npz(folder / CONTROLLER_FILE)
    vae, vision_settings = load_vision(stage_dir(settings, "vision") / VISION_FILE)
    model, model_settings = load_model(stage_dir(settings, "model") / MODEL_FILE)
    shape = controller_shape(settings.game, settings.weights_type, settings.controller_inputs,
                             model_settings["z_dim"], model_settings["hidden_dim"], game_spec(settings.game).action_dim)
    starts = first_latents(settings, model_settings["z_dim"]) if settings.in_dream else None
    write_samples(settings, folder, vae, model, shape, data["mean"].astype(np.float64), starts,
                  data["settings"]["generation"])


def train_controller(settings: ControllerSettings) -> Path:
    """Stage 4 for the pixel games: one controller, in the real game or in the dream (thesis 3.1.4)."""
    # 1. The Vision and Model it reads.
    paths = (str(stage_dir(settings, "vision") / VISION_FILE), str(stage_dir(settings, "model") / MODEL_FILE))
    for path, stage in zip(paths, ("vision", "model"), strict=True):
        if not Path(path).exists():
            raise UserError(f"{path}: not found; run {stage}.py first")
    if settings.generations is None and settings.target_cumulative_reward is None:
        raise UserError("--generations and --target_cumulative_reward are both unset: give one to stop")
    vae, vision_settings = load_vision(paths[0])
    model, model_settings = load_model(paths[1])
    if model_settings["z_dim"] != vision_settings["z_dim"]:
        raise UserError(f"{paths[1]}: the Model has z_dim {model_settings['z_dim']}, the Vision "
                        f"{vision_settings['z_dim']}; retrain model.py on this Vision's latents")
    if settings.in_dream and not model_settings["predict_done"]:
        raise UserError(f"{paths[1]}: dreaming needs a Model trained with --predict_done")
    shape: ControllerShape = controller_shape(settings.game, settings.weights_type, settings.controller_inputs,
                                              model_settings["z_dim"], model_settings["hidden_dim"],
                                              game_spec(settings.game).action_dim)
    folder = prepare_stage(settings, STAGE, inputs(settings))
    set_threads(stage_threads(folder) if settings.in_dream else 1)  # real episodes run in the workers
    if settings.in_dream:  # the dreams batch the population on CUDA with --gpu; real episodes load their own
        model = model.to(torch_device(settings.gpu))
    starts = first_latents(settings, model_settings["z_dim"]) if settings.in_dream else None

    if settings.in_dream and settings.dream_check and not (folder / dream_check.CSV).exists():
        # Fixed policies dreamed and played for real, before any generation (thesis 5.2.2).
        dream_check.write_csv(folder / dream_check.CSV, dream_check.run(settings, model, starts))

    # 2. CMA-ES from x0 ~ N(0, I) (thesis 3.1.4), or the latest snapshot.
    snapshot = Path(settings.resume_from) if settings.resume_from else latest_snapshot(folder)  # only read
    if snapshot is not None:
        (es,), curriculum, history, _ = load_snapshot(snapshot, ("cma",), shape.parameters, "a controller snapshot")
        print(f"resuming from {snapshot} after generation {es.generation}")
    else:
        x0 = seeding.generator(settings.seed, seeding.CONTROLLER_X0).standard_normal(shape.parameters)
        es = CMAES(x0, settings.sigma_init, seed=seeding.generator(settings.seed, seeding.CONTROLLER_CMAES),
                   lambda_=settings.lambda_, mu=settings.mu, diagonal=settings.diagonal, maximize=True)
        curriculum, history = Curriculum.from_setting(settings.curriculum), []

    # 3. Generations: ask, score every candidate over --trials episodes, tell.
    limit = settings.dream_max_len if settings.in_dream else settings.max_episode_steps
    target = settings.target_cumulative_reward
    stragglers = None if settings.straggler_timeout == 0 else Stragglers(settings.straggler_timeout or None)
    with make_executor(settings.cores, cluster=settings.cluster, stragglers=stragglers) as executor, \
            CSVLog(folder / "log.csv", COLUMNS, resume_after=("generation", es.generation)) as log, \
            tqdm(total=settings.generations, initial=es.generation, unit="generation", desc=STAGE,
                 dynamic_ncols=True) as bar:
        while not es.stop(max_generations=settings.generations) and not (
                target is not None and history and history[-1]["best"] >= target):
            start = time.perf_counter()
            candidates = es.ask()
            cap = curriculum.cap(limit)
            if settings.in_dream:
                fitness = dream_fitness(settings, model, shape, candidates, starts, es.generation, cap)
            else:
                fitness = real_fitness(settings, executor, shape, paths, candidates, es.generation, cap)
            if not np.isfinite(fitness).all():
                raise UserError(f"generation {es.generation + 1}: a fitness is not finite; the last snapshot "
                                "is kept")
            es.tell(candidates, fitness)
            curriculum.update(float(fitness.max()))
            row = dict(generation=es.generation, mean=float(fitness.mean()), best=float(fitness.max()),
                       worst=float(fitness.min()), std=float(fitness.std()), sigma=es.sigma,
                       max_timesteps=cap if cap is not None else "", eval_mean="", eval_std="")
            if settings.eval_interval and es.generation % settings.eval_interval == 0:
                row["eval_mean"], row["eval_std"] = evaluate_mean(settings, executor, shape, paths, es.mean,
                                                                  es.generation)
            row["seconds"] = round(time.perf_counter() - start, 3)
            history.append(row)
            log.write(row)
            bar.update()
            bar.set_postfix(best=f"{row['best']:.0f}", mean=f"{row['mean']:.0f}", cap=cap)
            if es.generation % settings.snapshot_interval == 0:
                save_snapshot(folder, {"cma": es}, curriculum, history, settings)
    save_snapshot(folder, {"cma": es}, curriculum, history, settings)

    # 4. The controller, the record of what is complete, its reward curve and GIFs of it.
    (folder / "rewards.png").unlink(missing_ok=True)  # of an earlier run's log, if any
    save_npz(folder / CONTROLLER_FILE, {"mean": es.mean.astype(np.float32), "best": es.best_x.astype(np.float32)},
             dataclasses.asdict(settings) | {"parameters": shape.parameters, "generation": es.generation})
    finish_stage(folder, [CONTROLLER_FILE])
    write_sidecars(settings)
    best = max(h["best"] for h in history) if history else math.nan
    print(f"controller after {es.generation} generations in {folder / CONTROLLER_FILE} (best mean reward {best:.1f})")
    return folder



def save_pair(folder, optimizers, opponent, opponent_generation, curriculum, history, settings) -> None:
    """The pair's snapshot: both CMA-ES (`cma0/`, `cma1/`) and the frozen opponent pair."""
    save_snapshot(folder, {f"cma{m}": es for m, es in enumerate(optimizers)}, curriculum, history, settings,
                  {"opponent": np.asarray(opponent, np.float64),
                   "opponent_generation": np.asarray(opponent_generation, np.int64)})


def train_pair(settings: ControllerSettings) -> Path:
    """Stage 4 for Pommerman: the controller pair, two CMA-ES (thesis 3.1.4.3, Table 4.12)."""
    # 1. The Vision and Model every agent uses.
    team_shape(settings.weights_type, settings.controller_inputs, 1, 1)  # a bad --weights_type fails first
    if settings.in_dream:
        raise UserError("--in_dream: the Pommerman pair is evolved in the real game (Table 4.12); pass "
                        "--no-in_dream")
    if settings.generations is None and settings.target_cumulative_reward is None:
        raise UserError("--generations and --target_cumulative_reward are both unset: give one to stop")
    set_threads(1)
    paths = pair.paths_of(settings)
    shape = pair.shape_for(settings.weights_type, settings.controller_inputs, paths)
    folder = prepare_stage(settings, STAGE, inputs(settings))

    # 2. Two CMA-ES from x0 ~ N(0, I) each (thesis 3.1.4.3: each its own state), or the latest snapshot.
    snapshot = Path(settings.resume_from) if settings.resume_from else latest_snapshot(folder)
    if snapshot is not None:
        optimizers, curriculum, history, data = load_snapshot(snapshot, ("cma0", "cma1"), shape.parameters,
                                                              "a snapshot of a Pommerman controller pair",
                                                              pair.SNAPSHOT_FIELDS)
        if data["opponent"].shape[1] != shape.parameters:
            raise UserError(f"{snapshot}: its frozen opponent has {data['opponent'].shape[1]} parameters per "
                            f"member, but these settings need {shape.parameters}; pass --no_resume to start over")
        opponent, opponent_generation = data["opponent"], int(data["opponent_generation"])
        print(f"resuming from {snapshot} after generation {optimizers[0].generation}")
    else:
        optimizers = [CMAES(seeding.generator(settings.seed, seeding.PAIR_X0, m).standard_normal(
                                shape.parameters), settings.sigma_init,
                            seed=seeding.generator(settings.seed, seeding.PAIR_CMAES, m),
                            lambda_=settings.lambda_, mu=settings.mu, diagonal=settings.diagonal, maximize=True)
                      for m in range(MEMBERS)]
        opponent = np.stack([es.mean for es in optimizers])  # the first frozen pair: the starting means
        opponent_generation, curriculum, history = 0, Curriculum.from_setting(settings.curriculum), []

    # 3. Generations: pair candidate i with candidate i, play, tell both the same wins.
    limit = settings.max_episode_steps or pair.GAME_STEPS
    target = settings.target_cumulative_reward
    stragglers = None if settings.straggler_timeout == 0 else Stragglers(settings.straggler_timeout or None)
    with make_executor(settings.cores, cluster=settings.cluster, stragglers=stragglers) as executor, \
            CSVLog(folder / "log.csv", pair.COLUMNS, resume_after=("generation", optimizers[0].generation)) as log, \
            tqdm(total=settings.generations, initial=optimizers[0].generation, unit="generation",
                 desc="controller pair", dynamic_ncols=True) as bar:
        while not any(es.stop(max_generations=settings.generations) for es in optimizers) and not (
                target is not None and history and history[-1]["best"] >= target):
            start = time.perf_counter()
            generation = optimizers[0].generation
            pairs = np.stack([es.ask() for es in optimizers], axis=1)  # (lambda, 2, n): pair i = candidates i
            cap = curriculum.cap(limit)
            fitness = pair.pair_fitness(settings, executor, paths, shape, pairs, opponent, generation, cap)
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
                rates = pair.evaluate_pair(settings, executor, paths, shape, np.stack([es.mean for es in optimizers]),
                                      generation + 1)
                row |= {f"eval_{key}": rates[key] for key in ("win_rate", "tie_rate", "loss_rate")}
            row["seconds"] = round(time.perf_counter() - start, 3)
            history.append(row)
            log.write(row)
            bar.update()
            bar.set_postfix(best=f"{row['best']:.0f}", mean=f"{row['mean']:.2f}", cap=cap)
            if (generation + 1) % settings.snapshot_interval == 0:
                save_pair(folder, optimizers, opponent, opponent_generation, curriculum, history, settings)
    save_pair(folder, optimizers, opponent, opponent_generation, curriculum, history, settings)

    # 4. The pair, the record of what is complete, its fitness curve and a GIF of it against SimpleAgents.
    (folder / "rewards.png").unlink(missing_ok=True)  # of an earlier run's log, if any
    means = np.stack([es.mean for es in optimizers]).astype(np.float32)
    save_npz(folder / CONTROLLER_FILE,
             {"mean": means, "best": np.stack([es.best_x for es in optimizers]).astype(np.float32)},
             dataclasses.asdict(settings) | {"parameters": shape.parameters, "members": MEMBERS,
                                             "generation": optimizers[0].generation})
    finish_stage(folder, [CONTROLLER_FILE])
    pair.write_pair_sidecars(settings, folder)
    best = max(h["best"] for h in history) if history else math.nan
    print(f"controller pair after {optimizers[0].generation} generations in {folder / CONTROLLER_FILE} "
          f"(best: {best:.0f} wins out of {settings.trials})")
    return folder


def main(argv: list[str] | None = None) -> Path:
    # 1. Settings (thesis 3.1.4; Tables 4.3, 4.6, 4.12).
    settings = resolve(STAGE, argv, __doc__)
    # 2.-4. The pair of controllers for Pommerman's team, one controller for the pixel games.
    if settings.game == "PommeTeamCompetition":
        return train_pair(settings)
    return train_controller(settings)


if __name__ == "__main__":
    report_errors(main)()
