"""`python -m worldmodels.run TAG --estimate` (worldmodels/estimate.py): the work it counts is the work
the stages do, every thesis tag is estimated without writing anything, and the runner says each
stage's estimate before the stage starts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from worldmodels import estimate, run
from worldmodels.core import tags
from worldmodels.core.artefacts import load_npz

TAG = "smoke/DoomTakeCover"


def counted(monkeypatch, module, name: str, size=lambda *args: 1) -> dict:
    """Wrap `module.name` so that each call adds `size(*args)` to the returned counter."""
    real, counter = getattr(module, name), {"n": 0}

    def wrapper(*args, **kwargs):
        counter["n"] += size(*args)
        return real(*args, **kwargs)
    monkeypatch.setattr(module, name, wrapper)
    return counter


def by_step(rows) -> dict:
    return {row.step: row for row in rows}


@pytest.fixture
def quick_calibration(monkeypatch):
    """Calibrations of a few calls each: the tests check what is counted, not how well it is timed."""
    monkeypatch.setattr(estimate, "CALIBRATION_SECONDS", 0.05)
    monkeypatch.setattr(estimate, "CALIBRATION_STEPS", 8)
    monkeypatch.setattr(estimate, "DREAM_STEPS", 1)
    monkeypatch.setattr(estimate, "CALIBRATION_EPISODES", (5, 25))


def test_the_work_counted_is_the_work_the_smoke_stages_do(tmp_path, monkeypatch, capsys, quick_calibration):
    monkeypatch.setenv("WORLDMODELS_ESTIMATE", "1")
    flags = ["--data_dir", str(tmp_path / "data"), "--cores", "1"]
    before = by_step(estimate.estimate_pipeline(TAG, flags))
    assert not (tmp_path / "data").exists()  # nothing written
    assert before["random_rollouts"].counts == {"rollouts": 4}

    run.run_stage(TAG, "random_rollouts", flags)  # the later stages' work depends on the rollouts' lengths
    assert "[random_rollouts] estimate: " in capsys.readouterr().out
    rows = by_step(estimate.estimate_pipeline(TAG, flags))
    assert rows["random_rollouts"].complete and rows["random_rollouts"].seconds == 0

    vision, model, controller = (run.load_stage(s) for s in ("vision", "model", "controller"))
    batches = counted(monkeypatch, vision, "train_step")
    chunks = counted(monkeypatch, model, "train_chunk")
    steps = counted(monkeypatch, model, "train_chunk", lambda m, o, z, *rest: z.shape[0] - 1)
    settings = run.resolve("controller", ["--tag", TAG, *flags])
    episodes = counted(monkeypatch, controller, "dream_fitness",
                       lambda s, m, shape, candidates, *rest: len(candidates) * settings.trials)
    generations = counted(monkeypatch, controller, "dream_fitness")
    monkeypatch.setenv("WORLDMODELS_ESTIMATE", "0")  # its calibration would call the counted functions too
    run.run(TAG, flags)

    assert rows["vision"].counts == {"batches": batches["n"]} and batches["n"] > 0
    assert rows["model"].counts["chunks"] == chunks["n"] > 0
    assert rows["model"].counts["batch_steps"] == steps["n"]  # padded steps, summed over the chunks
    assert rows["controller"].counts == {"generations": generations["n"], "episodes": episodes["n"]}
    test = tmp_path / "data" / "DoomTakeCover" / "smoke-DoomTakeCover" / "test"
    for name, label in (("results", "trained agent"), ("random_agent", "random agent")):
        played = len(load_npz(next(test.glob(f"{name}*.npz")))["rewards"])
        assert rows[f"test: {label}"].counts == {"episodes": played}

    after = estimate.estimate_pipeline(TAG, flags)
    assert all(row.complete and row.seconds == 0 for row in after)  # a complete pipeline costs nothing


THESIS_TAGS = [t for t in tags.names() if not t.startswith("smoke/") and "-quick/" not in t]


def test_every_thesis_tag_is_estimated_without_writing_anything(tmp_path, quick_calibration):
    assert {"dtc/mdn-dnc", "cr0/mdn-lstm", "ptc/no-vision/model-dnc", "ptc/mdn-lstm"} <= set(THESIS_TAGS)
    flags = ["--data_dir", str(tmp_path / "data"), "--cores", "2"]
    workspace = estimate.Workspace(2)
    try:
        for tag in THESIS_TAGS:
            rows = estimate.estimate_pipeline(tag, flags, workspace)
            steps = [row.step.split(":")[0].split(" ")[0] for row in rows]
            for name, *_ in tags.pipeline(tag):
                assert name in steps, (tag, name)
            for row in rows:
                assert 0 <= row.low <= row.seconds <= row.high and math.isfinite(row.high), (tag, row)
                assert row.disk >= 0 and row.memory > 0 and not row.complete, (tag, row)
            text = estimate.format_table(tag, rows, 2)
            assert text.splitlines()[-1 if "plus" not in text else -2].startswith("total")
    finally:
        workspace.close()
    assert not (tmp_path / "data").exists()
    assert not workspace.folder.exists()


def test_the_estimate_flag_prints_the_table_and_runs_nothing(tmp_path, capsys, quick_calibration):
    run.main([TAG, "--estimate", "--data_dir", str(tmp_path / "data"), "--cores", "1"])
    out = capsys.readouterr().out
    assert out.startswith(f"estimate for {TAG} on 1 core(s)")
    for step in ("random_rollouts", "vision", "vision: latents", "model", "controller", "test: trained agent",
                 "test: random agent", "total"):
        assert f"\n{step} " in out
    assert not (tmp_path / "data").exists()


def test_an_episode_cost_is_fitted_from_short_and_long_episodes():
    played = []

    def play(index: int, steps: int) -> tuple[float, int]:
        played.append(steps)
        return 0.25 + 0.01 * steps + (0.5 if index in (1, 3) else 0.0), steps  # episodes 1 and 3 are slowed
    cost = estimate.episode_cost(play, cap=2100)  # episodes of 10 and 100 steps (CALIBRATION_EPISODES)
    assert played == [10, 10, 10, 100, 100]
    assert cost.per_step == pytest.approx(0.01) and cost.per_episode == pytest.approx(0.25)
    assert cost.seconds(3, 1000) == pytest.approx(3 * 0.25 + 10.0)
    short = estimate.episode_cost(lambda index, steps: (0.02 * min(steps, 4), min(steps, 4)), cap=2100)
    assert short.per_step == pytest.approx(0.02) and short.per_episode == 0  # episodes end before 10 steps


def test_real_episodes_keep_busy_the_workers_their_tasks_fill():
    """A pixel game's episodes run in lockstep batches of 8, a Pommerman game is a task of its own; the
    tasks run in waves of `cores`."""
    assert estimate.lockstep_workers("DoomTakeCover", 2, 8) == 1  # one batch: one worker
    assert estimate.lockstep_workers("DoomTakeCover", 2, 16) == 2
    assert estimate.lockstep_workers("DoomTakeCover", 2, 100) == pytest.approx(13 / 7)  # 13 batches, 7 waves
    assert estimate.lockstep_workers("CarRacing", 48, 1024) == pytest.approx(128 / 3)
    assert estimate.lockstep_workers("PommeTeamCompetition", 2, 3) == pytest.approx(1.5)
    assert estimate.lockstep_workers("DoomTakeCover", 2, 0) == 1


def test_a_curriculum_bounds_each_generations_episodes():
    settings = run.resolve("controller", ["--tag", "dtc/mdn-lstm"])  # curriculum 500,10; cap 2,100
    caps = estimate.generation_caps(settings, 200, 2100)
    assert caps[0] == 500 and caps[1] == 510 and caps[160] == 2100 and caps[-1] == 2100
    assert caps.sum() == sum(min(2100, 500 + 10 * g) for g in range(200))
    plain = estimate.generation_caps(dataclasses.replace(settings, curriculum=None), 3, 2100)
    assert np.array_equal(plain, [2100, 2100, 2100])
