"""Stage 1: collect random rollouts (thesis 3.1.1, Algorithm 1; experiments 4.1.1.1, 4.2.1.1).

An agent acting with the random policy of Algorithm 1 plays `--num_rollouts` episodes in `--cores`
worker processes (Pommerman: `--num_rollouts` games of four random agents, each game written as four
rollouts, one per agent's view, with `states` (T+1, 375) uint8 in place of `frames`, thesis
4.3.1.1). Each episode is written as one compressed file,

    DATA_DIR/GAME/EXPERIMENT/random_rollouts/rollout_NNNNNN.npz
        frames (T+1, 64, 64, 3) uint8, actions (T, A) float32, rewards (T,) float32,
        terminated (T,) bool, seed () int64, settings (JSON)

with `log.csv` (a row per rollout), `summary.json`, and with `--record N` the first N rollouts as
GIFs in `samples/`. A rerun keeps complete rollouts and redoes missing, corrupt or stale ones.

    python random_rollouts.py --tag dtc/mdn-lstm --num_rollouts 300 --record 4
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from envs import game_spec
from worldmodels.core.artefacts import write_json
from worldmodels.core.cli import resolve
from worldmodels.core.errors import report_errors
from worldmodels.core.executors import make_executor
from worldmodels.core.layout import finish_stage, prepare_stage, stage_dir, stage_status
from worldmodels.core.logs import CSVLog
from worldmodels.core.media import write_gif
from worldmodels.core.records import Status
from worldmodels.core.settings import RolloutSettings, identity
from worldmodels.data.rollouts import (
    AGENTS_PER_GAME,
    RolloutJob,
    collect_game,
    collect_rollout,
    read_rollout,
    rollout_path,
)

STAGE = "random_rollouts"
SUMMARY = "summary.json"


@dataclass
class Summary:
    rollouts: int
    collected: int  # played in this run (including redone ones)
    kept: int  # found complete on disk
    frames: int  # frames of all rollouts (T + 1 each)
    mean_length: float  # actions per rollout
    std_length: float
    mean_reward: float
    disk_mb: float
    seconds: float
    frames_per_second: float  # frames played per second of this run (0 if nothing was played)


def fill_game_defaults(settings: RolloutSettings) -> RolloutSettings:
    """Settings the game decides unless given: Algorithm 1's switches and the episode cap."""
    spec = game_spec(settings.game)
    if settings.force_actions is None:
        settings.force_actions = spec.force_actions
    if settings.balance_no_actions is None:
        settings.balance_no_actions = spec.balance_no_actions
    if settings.max_episode_steps is None:
        settings.max_episode_steps = spec.max_episode_steps
    return settings


def make_jobs(settings: RolloutSettings, folder) -> list[RolloutJob]:
    """One job per rollout id in `[offset, offset + num_rollouts)`."""
    same = identity(settings)
    return [RolloutJob(rollout_id, str(rollout_path(folder, rollout_id)), settings.game,
                       settings.frame_resize, settings.max_episode_steps, settings.seed,
                       settings.repeat_probability, settings.force_actions,
                       settings.balance_no_actions, same)
            for rollout_id in range(settings.offset, settings.offset + settings.num_rollouts)]


def outputs(settings: RolloutSettings) -> list[str]:
    """The files of these rollouts (Pommerman: four per game) and the summary."""
    per_game = 1 if game_spec(settings.game).pixels else AGENTS_PER_GAME
    ids = range(per_game * settings.offset, per_game * (settings.offset + settings.num_rollouts))
    return [rollout_path("", i).name for i in ids] + [SUMMARY]


def sidecars(settings: RolloutSettings) -> list[str]:
    """The GIFs of the first `--record` rollouts (thesis 5.1.1); Pommerman games are watched with
    `python -m envs.pommerman play --gif` instead."""
    if not game_spec(settings.game).pixels:
        return []
    ids = range(settings.offset, settings.offset + min(settings.record, settings.num_rollouts))
    return [f"samples/rollout_{i:06d}.gif" for i in ids]


def status(settings: RolloutSettings) -> Status:
    """Whether every rollout of these settings is on disk as this stage wrote it
    (`worldmodels.core.records`)."""
    settings = fill_game_defaults(settings)
    return stage_status(settings, STAGE, {}, outputs(settings), sidecars(settings), "this rollout set")


def is_complete(settings: RolloutSettings) -> bool:
    return status(settings).complete


def write_sidecars(settings: RolloutSettings) -> None:
    """Write the missing GIFs of the first `--record` rollouts from their files."""
    settings = fill_game_defaults(settings)
    folder = stage_dir(settings, STAGE)
    action_dim = game_spec(settings.game).action_dim
    for name in sidecars(settings):
        if not (folder / name).exists():
            rollout = rollout_path(folder, int(Path(name).stem.split("_")[1]))
            frames = read_rollout(rollout, settings.frame_resize, action_dim)["frames"]
            write_gif(folder / name, frames, fps=30, scale=4)


def main(argv: list[str] | None = None) -> Summary:
    # 1. Settings: defaults < --tag < flags; the game fills in Algorithm 1's switches.
    settings = fill_game_defaults(resolve(STAGE, argv, __doc__))
    folder = prepare_stage(settings, STAGE)

    # 2. Collect every rollout id in parallel; complete files are kept.
    jobs = make_jobs(settings, folder)
    results = []
    start = time.perf_counter()
    played_frames = 0
    with CSVLog(folder / "log.csv", ["rollout", "status", "steps", "reward", "terminated", "seconds"]) as log, \
            make_executor(settings.cores, len(jobs)) as executor, \
            tqdm(total=len(jobs), unit="rollout", desc=STAGE, dynamic_ncols=True) as bar:
        collect = collect_rollout if game_spec(settings.game).pixels else collect_game
        for _, result in executor.map_unordered(collect, jobs):
            results.append(result)
            if result.reason:
                tqdm.write(f"warning: {result.reason}")
            if result.status != "kept":
                played_frames += result.steps + 1
                log.write(dict(rollout=result.rollout_id, status=result.status, steps=result.steps,
                               reward=f"{result.total_reward:.2f}", terminated=result.terminated,
                               seconds=f"{result.seconds:.3f}"))
            bar.update()
            bar.set_postfix(frames_per_s=f"{played_frames / (time.perf_counter() - start):.0f}")
    seconds = time.perf_counter() - start

    # 3. The summary, the record of what is complete, and samples for inspection.
    lengths = np.array([r.steps for r in results])
    summary = Summary(
        rollouts=len(results), collected=sum(r.status != "kept" for r in results),
        kept=sum(r.status == "kept" for r in results), frames=int((lengths + 1).sum()),
        mean_length=float(lengths.mean()), std_length=float(lengths.std()),
        mean_reward=float(np.mean([r.total_reward for r in results])),
        disk_mb=sum(r.bytes for r in results) / 2**20, seconds=seconds,
        frames_per_second=played_frames / seconds if played_frames else 0.0)
    write_json(folder / SUMMARY, summary.__dict__)
    finish_stage(folder, outputs(settings), keep_recorded=True)
    write_sidecars(settings)
    unit = "rollouts" if game_spec(settings.game).pixels else f"games ({AGENTS_PER_GAME} rollouts each)"
    print(f"{summary.rollouts} {unit} in {folder} ({summary.collected} collected, {summary.kept} kept): "
          f"{summary.frames:,} frames, length {summary.mean_length:.0f} ± {summary.std_length:.0f}, "
          f"reward {summary.mean_reward:.1f}, {summary.disk_mb:.1f} MB, {summary.seconds:.1f} s"
          + (f", {summary.frames_per_second:,.0f} frames/s" if summary.collected else ""))
    return summary


if __name__ == "__main__":
    report_errors(main)()
