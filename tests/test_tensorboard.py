"""TensorBoard event files, read back with TensorBoard's own reader."""

import numpy as np
import pytest

pytest.importorskip("tensorboard")
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

import random_rollouts  # noqa: E402
from worldmodels.core import tensorboard  # noqa: E402
from worldmodels.core.logs import CSVLog  # noqa: E402
from worldmodels.core.media import write_gif, write_png  # noqa: E402


def events(folder):
    tensorboard.close_all()  # flush and close this process's writers
    accumulator = EventAccumulator(str(folder), size_guidance={"images": 0, "scalars": 0})
    accumulator.Reload()
    return accumulator


def test_each_log_row_is_a_scalar_per_numeric_column_at_the_first_columns_step(tmp_path):
    with CSVLog(tmp_path / "log.csv", ["epoch", "loss", "note", "val_nll"]) as log:
        for epoch in (1, 2, 3):
            log.write({"epoch": epoch, "loss": 1.0 / epoch, "note": "text", "val_nll": "" if epoch == 2 else -epoch})
    board = events(tmp_path)
    assert sorted(board.Tags()["scalars"]) == ["loss", "val_nll"]
    assert [(e.step, e.value) for e in board.Scalars("loss")] == [(1, 1.0), (2, 0.5), (3, pytest.approx(1 / 3))]
    assert [(e.step, e.value) for e in board.Scalars("val_nll")] == [(1, -1.0), (3, -3.0)]  # blank: no point


def test_a_resumed_log_purges_the_events_after_its_snapshot(tmp_path):
    with CSVLog(tmp_path / "log.csv", ["generation", "best"]) as log:
        for generation in range(1, 6):
            log.write({"generation": generation, "best": generation})
    tensorboard.close_all()
    with CSVLog(tmp_path / "log.csv", ["generation", "best"], resume_after=("generation", 3)) as log:
        for generation in (4, 5):
            log.write({"generation": generation, "best": 10 * generation})
    values = [(e.step, e.value) for e in events(tmp_path).Scalars("best")]
    assert values == [(1, 1.0), (2, 2.0), (3, 3.0), (4, 40.0), (5, 50.0)]


def test_samples_are_images_tagged_by_name_at_their_number(tmp_path):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    write_png(tmp_path / "samples" / "iteration_0000500.png", image)
    frames = rng.integers(0, 256, (40, 8, 6, 3), dtype=np.uint8)
    write_gif(tmp_path / "samples" / "dream_00002.gif", frames, scale=4)
    write_gif(tmp_path / "other.gif", frames)  # not a stage's sample: no event
    board = events(tmp_path)
    assert sorted(board.Tags()["images"]) == ["samples/dream", "samples/iteration"]
    (png,) = board.Images("samples/iteration")
    assert (png.step, png.height, png.width) == (500, 20, 30)
    (gif,) = board.Images("samples/dream")
    assert (gif.step, gif.height, gif.width) == (2, 8, 6 * tensorboard.STRIP_FRAMES)  # before the GIF's upscaling


def test_switched_off_nothing_is_written(tmp_path, monkeypatch):
    monkeypatch.setenv("WORLDMODELS_TENSORBOARD", "0")
    with CSVLog(tmp_path / "log.csv", ["epoch", "loss"]) as log:
        log.write({"epoch": 1, "loss": 0.5})
    write_png(tmp_path / "samples" / "epoch_0001.png", np.zeros((4, 4, 3), np.uint8))
    assert not list(tmp_path.rglob("events.out.tfevents.*"))


def test_a_stage_writes_its_event_files_in_its_folder(tmp_path):
    random_rollouts.main(["--tag", "smoke/DoomTakeCover", "--data_dir", str(tmp_path), "--cores", "1",
                          "--num_rollouts", "3", "--record", "1"])
    folder = tmp_path / "DoomTakeCover" / "smoke-DoomTakeCover" / "random_rollouts"
    board = events(folder)
    assert {"steps", "reward", "seconds"} <= set(board.Tags()["scalars"])
    assert sorted(e.step for e in board.Scalars("steps")) == [0, 1, 2]
