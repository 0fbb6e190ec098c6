"""`--cores` never changes a training's numbers between a run and its resume.

On some CPUs the last bits of a matrix product, a convolution or a Numba kernel depend on how many
threads share it, so a stage's compute threads are chosen when it starts (`--cores`) and kept in its
record for every resume (`worldmodels.core.layout.stage_threads`); only the worker processes follow a
later `--cores`. A run interrupted on two cores and resumed on one gives the artefacts of an
unbroken run on two.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

import model
import random_rollouts
import vision
from tests.conftest import assert_same_arrays, interrupted_then_resumed
from worldmodels.core.artefacts import load_npz
from worldmodels.core.cli import resolve
from worldmodels.core.layout import prepare_stage, stage_dir, stage_threads
from worldmodels.core.logs import read_log

SMOKE = ["--tag", "smoke/DoomTakeCover"]


@pytest.fixture(autouse=True)
def _keep_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def rollouts(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("cores") / "data"
    random_rollouts.main([*SMOKE, "--cores", "1", "--data_dir", str(data_dir)])
    return data_dir


def test_the_threads_are_chosen_when_a_stage_starts_and_kept_for_its_resumes(data_dir):
    def threads(*flags):
        settings = resolve("vision", [*SMOKE, "--data_dir", str(data_dir), *flags])
        return stage_threads(prepare_stage(settings, "vision"))

    assert threads("--cores", "2") == 2
    assert threads("--cores", "1") == 2  # a resume: as it started
    assert threads("--cores", "1", "--no_resume") == 1  # started over


def test_a_training_resumed_with_other_cores_gives_the_unbroken_runs_artefacts(rollouts, tmp_path, monkeypatch):
    whole = shutil.copytree(rollouts, tmp_path / "whole")
    flags = [*SMOKE, "--data_dir", str(whole), "--cores", "2"]
    vision.main(flags)
    model.main(flags)
    broken = shutil.copytree(rollouts, tmp_path / "broken")
    flags = [*SMOKE, "--data_dir", str(broken)]

    def on_two_then_one(main, *extra):
        cores = iter(["2", "1"])
        return lambda: main([*flags, *extra, "--cores", next(cores)])

    # Ctrl-C on two cores as a snapshot is written (the Vision's second, the Model's first), after the
    # log's row for it: resumed on one core from the snapshot before, which logs that row again.
    interrupted_then_resumed(monkeypatch, vision, "save_snapshot", 2, on_two_then_one(vision.main))
    interrupted_then_resumed(monkeypatch, model, "save_snapshot", 1, on_two_then_one(model.main))
    for stage, name in (("vision", "vision.npz"), ("model", "model.npz")):
        settings = resolve(stage, [*flags, "--cores", "1"])
        assert stage_threads(stage_dir(settings, stage)) == 2
        assert_same_arrays(load_npz(stage_dir(resolve(stage, [*SMOKE, "--data_dir", str(whole)]), stage) / name),
                           load_npz(stage_dir(settings, stage) / name))
    for stage, column in (("vision", "iteration"), ("model", "epoch")):  # each logged once, as unbroken
        logged = [row[column] for row in read_log(stage_dir(resolve(stage, flags), stage) / "log.csv")]
        assert logged == [row[column] for row in read_log(stage_dir(resolve(stage, [*SMOKE, "--data_dir", str(whole)]),
                                                                    stage) / "log.csv")]
    for path in sorted((stage_dir(resolve("vision", flags), "vision") / "latents").glob("*.npz")):
        assert np.array_equal(load_npz(path)["mu"], load_npz(whole / path.relative_to(broken))["mu"])
