"""Stage 5: test the trained agent in the real environment (thesis 3.1.5; 4.1.1.5, 4.2.1.5).

Reads   vision/vision.npz, model/model.npz, controller/controller.npz
Writes  DATA_DIR/GAME/EXPERIMENT/test/
          results.npz        rewards (N,) float32, steps (N,) int64, seeds (N,) int64, summary (JSON)
          random_agent.npz   the same for the random agent (--random_agent)
          samples/*.gif      with --record N, the first N episodes

`--rollouts` episodes in parallel worker processes, each with its own seed; the mean, standard
deviation, best and worst cumulative reward are printed as a table beside the random agent's when
that has been tested. The random agent (thesis 4.1.1.5) uses the trained Vision and Model with
controller weights drawn from N(0, 1), new ones for every episode (`test_agent`). Pommerman tests
the controller pair's win rate against two SimpleAgents (`test_pair`; thesis 4.3.1.5): the trained
pair and the random pair play the same games, and their wins, ties and losses are printed side by
side.

    python test.py --tag dtc/mdn-lstm
    python test.py --tag dtc/mdn-lstm --random_agent
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from envs import game_spec
from worldmodels.control.agent import EpisodeJob, lockstep_tasks, run_jobs
from worldmodels.control.policy import ControllerShape, controller_shape
from worldmodels.core import seeding, tags
from worldmodels.core.artefacts import Field, load_npz, save_npz
from worldmodels.core.cli import resolve
from worldmodels.core.errors import UserError, report_errors
from worldmodels.core.executors import make_executor
from worldmodels.core.layout import finish_stage, prepare_stage, stage_dir, stage_status, upstream_settings
from worldmodels.core.media import write_gif
from worldmodels.core.records import Inputs, Status
from worldmodels.core.settings import ControllerSettings, TestSettings
from worldmodels.memory.mdnrnn import MODEL_FILE
from worldmodels.pommerman import pair
from worldmodels.pommerman.team import MEMBERS, TeamJob, run_team_game, tally, trial_setup
from worldmodels.vision.files import VISION_FILE

STAGE = "test"
CONTROLLER_FILE = "controller.npz"


def controller_settings(settings: TestSettings) -> dict:
    """The Controller's settings: from its file when trained, else the tag's (for the random agent)."""
    path = stage_dir(settings, "controller") / CONTROLLER_FILE
    if path.exists():
        return load_npz(path)["settings"]
    values = dataclasses.asdict(ControllerSettings())
    if settings.tag:
        values |= tags.preset(settings.tag, "controller")
    return values


def shape_of(settings: TestSettings, controller: dict) -> ControllerShape:
    vision = upstream_settings(stage_dir(settings, "vision"), "vision")
    model = upstream_settings(stage_dir(settings, "model"), "model")
    return controller_shape(settings.game, controller["weights_type"], controller.get("controller_inputs"),
                            vision["z_dim"], model["hidden_dim"], game_spec(settings.game).action_dim)


def candidate(settings: TestSettings, shape: ControllerShape, episode: int) -> np.ndarray:
    """The parameters the episode is played with: the trained mean, or N(0, 1) for the random agent."""
    if settings.random_agent:
        return seeding.generator(settings.seed, seeding.TEST_RANDOM_AGENT, episode).standard_normal(
            shape.parameters).astype(np.float32)
    path = stage_dir(settings, "controller") / CONTROLLER_FILE
    if not path.exists():
        raise UserError(f"{path}: no trained controller; run controller.py first (or test --random_agent)")
    data = load_npz(path, {"mean": Field(np.float32, (shape.parameters,))})
    return data["mean"]


def summary(rewards: np.ndarray) -> dict:
    return {"episodes": int(len(rewards)), "mean": float(rewards.mean()), "std": float(rewards.std()),
            "best": float(rewards.max()), "worst": float(rewards.min())}


def print_table(folder: Path) -> None:
    """The results of the agent and of the random agent, side by side (thesis Tables 5.1, 5.2)."""
    if pair.is_team_folder(folder):
        return pair.print_win_rates(folder)
    print(f"\n{'agent':<16}{'episodes':>9}{'mean':>10}{'std':>9}{'best':>9}{'worst':>9}")
    for name, file in (("random agent", "random_agent.npz"), ("trained agent", "results.npz")):
        if (folder / file).exists():
            s = json.loads(str(load_npz(folder / file)["summary"]))
            print(f"{name:<16}{s['episodes']:>9}{s['mean']:>10.1f}{s['std']:>9.1f}{s['best']:>9.1f}{s['worst']:>9.1f}")


def result_name(settings: TestSettings) -> str:
    """The results' file, without `.npz`: the trained agent's or the random agent's."""
    return "random_agent" if settings.random_agent else "results"


def record_name(settings: TestSettings) -> str:
    """Each agent's results have a record of their own (`worldmodels.core.records`)."""
    return f"record-{result_name(settings)}.json"


def inputs(settings: TestSettings) -> dict[str, Inputs]:
    """What the agent is made of: the Vision, the Model and (not for the random agent) the controller."""
    groups = {VISION_FILE: Inputs(stage_dir(settings, "vision"), (VISION_FILE,)),
              MODEL_FILE: Inputs(stage_dir(settings, "model"), (MODEL_FILE,))}
    if not settings.random_agent:
        groups[CONTROLLER_FILE] = Inputs(stage_dir(settings, "controller"), (CONTROLLER_FILE,))
    return groups


def gif_names(settings: TestSettings) -> list[str]:
    """The GIFs of the first `--record` episodes."""
    pommerman = settings.game == "PommeTeamCompetition"
    name = ("random_" if settings.random_agent else "") + ("pair" if pommerman else "agent")
    return [f"samples/{name}_{i:04d}.gif" for i in range(min(settings.record, settings.rollouts))]


def status(settings: TestSettings) -> Status:
    """Whether this agent was tested for these settings with this Vision, Model and controller (its GIFs
    are part of the run: a missing one runs the test again)."""
    return stage_status(settings, STAGE, inputs(settings), [f"{result_name(settings)}.npz", *gif_names(settings)],
                        what="this test", record=record_name(settings))


def is_complete(settings: TestSettings) -> bool:
    return status(settings).complete


def test_agent(settings: TestSettings) -> dict:
    """Stage 5 for the pixel games: the agent's cumulative reward over --rollouts episodes."""
    # 1. The Vision, Model and Controller to test.
    vision_path = stage_dir(settings, "vision") / VISION_FILE
    model_path = stage_dir(settings, "model") / MODEL_FILE
    for path, stage in ((vision_path, "vision"), (model_path, "model")):
        if not path.exists():
            raise UserError(f"{path}: not found; run {stage}.py first")
    controller_path = stage_dir(settings, "controller") / CONTROLLER_FILE
    if not settings.random_agent and not controller_path.exists():
        raise UserError(f"{controller_path}: no trained controller; run controller.py first (or test --random_agent)")
    shape = shape_of(settings, controller_settings(settings))
    folder = prepare_stage(settings, STAGE, inputs(settings), record_name(settings), resumable=False)

    # 2. Play --rollouts episodes in parallel, each with its own seed.
    seeds = [seeding.int_seed(settings.seed, seeding.TEST_EPISODES, i) for i in range(settings.rollouts)]
    jobs = [EpisodeJob(str(vision_path), str(model_path), shape, candidate(settings, shape, i), seeds[i],
                       settings.max_episode_steps, record=i < settings.record) for i in range(settings.rollouts)]
    results = {}
    label = "random agent" if settings.random_agent else "trained agent"
    with make_executor(settings.cores, lockstep_tasks(len(jobs))) as executor:
        for i, result in tqdm(run_jobs(executor, jobs), total=len(jobs), unit="episode",
                              desc=f"{STAGE} ({label})", dynamic_ncols=True):
            results[i] = result
            if result.frames is not None:
                name = "random_agent" if settings.random_agent else "agent"
                write_gif(folder / "samples" / f"{name}_{i:04d}.gif", result.frames, fps=30, scale=4)

    # 3. The table, and the results on disk.
    rewards = np.array([results[i].reward for i in range(len(jobs))], np.float32)
    steps = np.array([results[i].steps for i in range(len(jobs))], np.int64)
    stats = summary(rewards)
    save_npz(folder / f"{result_name(settings)}.npz",
             {"rewards": rewards, "steps": steps, "seeds": np.array(seeds, np.int64),
              "summary": np.asarray(json.dumps(stats))}, dataclasses.asdict(settings))
    finish_stage(folder, [f"{result_name(settings)}.npz", *gif_names(settings)], record_name(settings))
    print_table(folder)
    return stats



def test_pair(settings: TestSettings) -> dict:
    """Stage 5 for Pommerman: the pair's win rate against two SimpleAgents over --rollouts games
    (thesis 4.3.1.5); with --random_agent a pair of N(0, 1) weights, new for every game."""
    # 1. The pair to test.
    controller = controller_settings(settings)
    paths = pair.paths_of(settings)
    shape = pair.shape_for(controller["weights_type"], controller.get("controller_inputs"), paths)
    n = shape.parameters
    if settings.random_agent:  # thesis 5.3.1: "a randomly initialized team"; new weights every game
        pairs = [seeding.generator(settings.seed, seeding.PAIR_TEST_RANDOM, i).standard_normal((MEMBERS, n))
                 for i in range(settings.rollouts)]
    else:
        path = stage_dir(settings, "controller") / CONTROLLER_FILE
        if not path.exists():
            raise UserError(f"{path}: no trained controller; run controller.py first (or test --random_agent)")
        pairs = [load_npz(path, {"mean": Field(np.float32, (MEMBERS, n))})["mean"]] * settings.rollouts
    folder = prepare_stage(settings, STAGE, inputs(settings), record_name(settings), resumable=False)

    # 2. Every game against two SimpleAgents, its board, sides and corners seeded by its number.
    setups = [trial_setup(settings.seed, seeding.PAIR_TEST_GAMES, i) for i in range(settings.rollouts)]
    jobs = [TeamJob(*paths, shape, pairs[i].astype(np.float32), setups[i], "simple", None, None,
                    settings.max_episode_steps or pair.GAME_STEPS, record=i < settings.record)
            for i in range(settings.rollouts)]
    name = result_name(settings)
    results = {}
    with make_executor(settings.cores, len(jobs)) as executor:
        for i, result in tqdm(executor.map_unordered(run_team_game, jobs), total=len(jobs), unit="game",
                              desc=f"test ({'random pair' if settings.random_agent else 'trained pair'})",
                              dynamic_ncols=True):
            results[i] = result
            if result.frames is not None:
                write_gif(folder / "samples" / f"{'random_pair' if settings.random_agent else 'pair'}_{i:04d}.gif",
                          result.frames[:, ::2, ::2], fps=8)

    # 3. The win rates, and the results on disk.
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
    finish_stage(folder, [f"{name}.npz", *gif_names(settings)], record_name(settings))
    pair.print_win_rates(folder)
    return stats


def main(argv: list[str] | None = None) -> dict:
    # 1. Settings (thesis 3.1.5; 4.1.1.5, 4.2.1.5, 4.3.1.5).
    settings = resolve(STAGE, argv, __doc__)
    # 2.-3. The pair's win rate for Pommerman's team, the agent's rewards for the pixel games.
    if settings.game == "PommeTeamCompetition":
        return test_pair(settings)
    return test_agent(settings)


if __name__ == "__main__":
    report_errors(main)()
