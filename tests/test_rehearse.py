"""`python -m worldmodels.rehearse TAG`: the slice keeps the tag's sizes and cuts only how far each stage
goes; its verdict on a measured time."""

from __future__ import annotations

import numpy as np
import pytest

from worldmodels import rehearse
from worldmodels.core.cli import resolve
from worldmodels.core.settings import STAGES

SIZES = {"random_rollouts": ("frame_resize", "max_episode_steps", "repeat_probability"),
         "vision": ("z_dim", "batch_size", "vision_type", "learning_rate"),
         "model": ("model_type", "hidden_dim", "memory_slots", "memory_width", "read_heads", "batch_size",
                   "sequence_length", "mixtures"),
         "controller": ("lambda_", "trials", "dream_max_len", "curriculum", "temperature", "in_dream"),
         "test": ("max_episode_steps",)}


@pytest.mark.parametrize("tag", ["dtc/mdn-dnc", "cr0/mdn-lstm", "ptc/vision-ae/mdn-lstm"])
def test_a_slice_keeps_every_size_and_cuts_only_the_extents(tmp_path, tag):
    sliced = str(rehearse.write_slice_tag(tag, tmp_path))
    for stage in STAGES:
        own, cut = resolve(stage, ["--tag", tag]), resolve(stage, ["--tag", sliced])
        for key in SIZES[stage]:
            assert getattr(cut, key) == getattr(own, key), (tag, stage, key)
        for key, value in rehearse.SLICE[stage].items():
            theirs = getattr(own, key)
            if key == "eval_interval":
                assert cut.eval_interval == (value if theirs else 0)
            else:
                assert getattr(cut, key) == (value if theirs is None else min(value, theirs)), (tag, stage, key)
    assert resolve("model", ["--tag", sliced]).experiment_name == f"{tag.replace('/', '-')}-slice"


def test_a_measured_time_agrees_within_a_quarter_of_the_range():
    assert rehearse.agrees(100.0, 100.0, 200.0) and rehearse.agrees(76.0, 100.0, 200.0)
    assert rehearse.agrees(249.0, 100.0, 200.0) and not rehearse.agrees(251.0, 100.0, 200.0)
    assert not rehearse.agrees(74.0, 100.0, 200.0)
    assert rehearse.agrees(30.0, 10.0, 20.0) is None  # too short to judge: fixed costs outweigh the work
    # an estimate summed from NumPy numbers (a curriculum's caps) still gives a plain bool, for the JSON
    assert rehearse.agrees(150.0, np.float64(100.0), np.float64(200.0)) is True


@pytest.mark.slow
def test_the_smoke_rehearsal_times_every_stage(tmp_path, monkeypatch):
    monkeypatch.setenv("WORLDMODELS_ESTIMATE", "0")
    rows = rehearse.main(["smoke/DoomTakeCover", "--data_dir", str(tmp_path), "--cores", "1"])
    assert [row["stage"] for row in rows] == list(STAGES)
    assert all(row["measured_s"] > 0 and row["estimate_high_s"] >= row["estimate_low_s"] >= 0 for row in rows)
    assert (tmp_path / "reports" / "rehearsal" / "smoke-DoomTakeCover-slice.json").exists()
    assert (tmp_path / "DoomTakeCover" / "smoke-DoomTakeCover-slice" / "test").is_dir()
