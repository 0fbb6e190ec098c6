"""The stage record (`worldmodels.core.records`): a stage is complete only for its settings and inputs.

The runner's cases start from one smoke pipeline (a module fixture) copied with its timestamps, and
change a user's tag file (`--tag PATH.toml`), an upstream artefact or a sidecar the way a user or a
kill would; each asserts which stages ran again and why.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tests.conftest import ROOT
from worldmodels import run
from worldmodels.core import records
from worldmodels.core.artefacts import load_npz, save_npz
from worldmodels.core.cli import resolve
from worldmodels.core.errors import UserError
from worldmodels.core.layout import lock_path, prepare_stage, release_locks, stage_dir
from worldmodels.core.logs import CSVLog, read_log
from worldmodels.core.records import Inputs

GAME = "DoomTakeCover"
EXPERIMENT = "mine"


def write_tag(folder, body: str = "") -> str:
    """A user's tag file `mine.toml` extending the smoke tag; returns its path (the runner's tag)."""
    path = folder / f"{EXPERIMENT}.toml"
    path.write_text('description = "a user\'s smoke run"\nextends = "smoke/DoomTakeCover"\n' + textwrap.dedent(body))
    return str(path)


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """A complete smoke pipeline run through a user's tag file."""
    root = tmp_path_factory.mktemp("records")
    tag = write_tag(root)
    run.run(tag, ["--data_dir", str(root / "data"), "--cores", "1"])
    release_locks()
    return root


@pytest.fixture
def copy(pipeline, tmp_path):
    """A copy of the pipeline's data (mtimes kept, so the records' digests stay cached)."""
    shutil.copytree(pipeline / "data", tmp_path / "data", copy_function=shutil.copy2)
    return tmp_path


def rerun(root, capsys, body: str = "") -> list[str]:
    """Run the user's tag (rewritten with `body`) again; return the runner's `[stage] ...` lines."""
    capsys.readouterr()
    run.run(write_tag(root, body), ["--data_dir", str(root / "data"), "--cores", "1"])
    return [line for line in capsys.readouterr().out.splitlines() if line.startswith("[")]


def folder(root, stage):
    return root / "data" / GAME / EXPERIMENT / stage


def skipped(lines, stage) -> bool:
    return f"[{stage}] complete for these settings and inputs; skipped" in lines


def test_a_complete_pipeline_is_skipped_whole(copy, capsys):
    lines = rerun(copy, capsys)
    assert all(skipped(lines, stage) for stage in ("random_rollouts", "vision", "model", "controller", "test"))


def test_a_tag_edited_in_the_controller_reruns_the_controller_and_the_test(copy, capsys):
    before = load_npz(folder(copy, "controller") / "controller.npz")
    lines = rerun(copy, capsys, "[controller]\ntemperature = { value = 1.5, source = 'test' }\n")
    assert all(skipped(lines, stage) for stage in ("random_rollouts", "vision", "model"))
    assert any(line.startswith("[controller] this controller was made with other settings (--temperature 1.0 "
                               "there, 1.5 here): starting it over") for line in lines)
    assert "[test] controller.npz changed since this test was made: starting it over" in lines
    after = load_npz(folder(copy, "controller") / "controller.npz")
    assert after["settings"]["temperature"] == 1.5 and before["settings"]["temperature"] == 1.0


def test_more_model_epochs_continue_the_model_and_retrain_what_is_built_on_it(copy, capsys):
    lines = rerun(copy, capsys, "[model]\nepoch = { value = 3, source = 'test' }\n")
    assert skipped(lines, "vision")
    assert "[model] this Model continues (--epoch 2 there, 3 here)" in lines
    assert "[controller] model.npz changed since this controller was made: starting it over" in lines
    assert any(line.startswith("[test] ") and "changed since this test was made" in line for line in lines)
    assert load_npz(folder(copy, "model") / "model.npz")["settings"]["epoch"] == 3
    assert len(read_log(folder(copy, "model") / "log.csv")) == 3  # one row per epoch, none twice
    lines = rerun(copy, capsys, "[model]\nepoch = { value = 3, source = 'test' }\n")
    assert all(skipped(lines, stage) for stage in ("model", "controller", "test"))


def test_fewer_epochs_than_trained_start_the_model_over(copy, capsys):
    lines = rerun(copy, capsys, "[model]\nepoch = { value = 1, source = 'test' }\n")
    assert "[model] this Model went further (--epoch 2 there, 1 here): starting it over" in lines
    assert load_npz(folder(copy, "model") / "model.npz")["settings"]["epoch"] == 1


def test_run_directly_a_stage_refuses_changed_inputs_and_fewer_epochs(copy):
    flags = ["--tag", write_tag(copy), "--data_dir", str(copy / "data"), "--cores", "1"]
    model_file = folder(copy, "model") / "model.npz"
    weights = load_npz(model_file)  # another Model than the controller was trained on
    save_npz(model_file, {k: v * 1.01 if v.dtype == np.float32 else v for k, v in weights.items() if k != "settings"},
             weights["settings"])
    import controller

    with pytest.raises(UserError, match=r"controller: model.npz changed since it started; pass --no_resume"):
        controller.main(flags)
    import model

    with pytest.raises(UserError, match=r"snapshot.npz: trained 2 epochs, more than --epoch 1|went further"):
        model.main([*flags, "--epoch", "1"])


def test_sidecars_missing_after_a_kill_are_written_again_without_training(copy, capsys):
    model_folder, controller_folder = folder(copy, "model"), folder(copy, "controller")
    weights = (model_folder / "model.npz").read_bytes()
    gifs = sorted(p.name for p in (controller_folder / "samples").glob("*.gif"))
    for path in (model_folder / "loss.png", model_folder / "samples" / "dream.gif", controller_folder / "rewards.png",
                 *(controller_folder / "samples").glob("*.gif")):
        path.unlink()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    leftover = model_folder / "samples" / f".dream.gif.{dead}.tmp"  # a writer killed mid-GIF
    leftover.write_bytes(b"GIF8")
    lines = rerun(copy, capsys)
    assert "[model] complete; writing its missing loss.png, samples/dream.gif" in lines
    assert any(line.startswith("[controller] complete; writing its missing rewards.png") for line in lines)
    assert (model_folder / "loss.png").exists() and (model_folder / "samples" / "dream.gif").exists()
    assert sorted(p.name for p in (controller_folder / "samples").glob("*.gif")) == gifs
    assert (model_folder / "model.npz").read_bytes() == weights  # nothing trained
    assert not leftover.exists()
    assert skipped(lines, "test")


def test_a_corrupt_rollout_is_collected_again_and_nothing_downstream_reruns(copy, capsys):
    rollout = folder(copy, "random_rollouts") / "rollout_000001.npz"
    original = rollout.read_bytes()
    rollout.write_bytes(original[: len(original) // 2])
    lines = rerun(copy, capsys)
    assert any(line.startswith("[random_rollouts] ") and "rollout_000001.npz is not the file" in line
               for line in lines)
    assert rollout.read_bytes() == original  # regenerated from its seed, bit for bit
    assert all(skipped(lines, stage) for stage in ("vision", "model", "controller", "test"))


def test_a_retrained_vision_reruns_everything_built_on_it(copy, capsys):
    lines = rerun(copy, capsys, "[vision]\nlearning_rate = { value = 2e-3, source = 'test' }\n")
    assert skipped(lines, "random_rollouts")
    assert any(line.startswith("[vision] this Vision was made with other settings (--learning_rate") for line in lines)
    assert "[model] the latents and vision.npz changed since this Model was made: starting it over" in lines
    assert "[controller] vision.npz and model.npz and the latents changed since this controller was made: " \
           "starting it over" in lines


def test_a_bad_value_in_a_tag_file_fails_before_any_stage_names_the_file_and_key(tmp_path):
    tag = write_tag(tmp_path, "[controller]\ntemperature = { value = 0.0, source = 'test' }\n")
    with pytest.raises(UserError, match=r"mine.toml \[controller\] temperature: expected a value > 0.0, got 0.0"):
        run.run(tag, ["--data_dir", str(tmp_path / "data"), "--cores", "1"])
    assert not (tmp_path / "data").exists()
    (tmp_path / "bad.toml").write_text('description = "x"\n[model]\nmu = { value = 1, source = "x" }\n')
    with pytest.raises(UserError, match=r"bad.toml \[model\] mu: unknown setting"):
        run.run(str(tmp_path / "bad.toml"), ["--data_dir", str(tmp_path / "data")])
    with pytest.raises(UserError, match=r"--seed: expected a value >= 0, got -1"):
        run.run(write_tag(tmp_path), ["--data_dir", str(tmp_path / "data"), "--seed", "-1"])
    assert not (tmp_path / "data").exists()


# ------------------------------------------------------------------------------------------ the record

def test_status_names_what_differs(tmp_path):
    upstream = tmp_path / "up"
    upstream.mkdir()
    (upstream / "a.bin").write_bytes(b"one")
    stage = tmp_path / "stage"
    stage.mkdir()
    inputs = records.digest_inputs({"a.bin": Inputs(upstream, ("a.bin",))})
    records.start(stage, {"seed": 0}, {"epoch": 2}, inputs)
    assert records.status(stage, {"seed": 0}, {"epoch": 2}, inputs, []).reason == "interrupted; it resumes"
    (stage / "out.npz").write_bytes(b"out")
    records.finish(stage, ["out.npz"])
    assert records.status(stage, {"seed": 0}, {"epoch": 2}, inputs, ["out.npz"]).complete
    assert records.status(stage, {"seed": 1}, {"epoch": 2}, inputs, ["out.npz"]).stale
    assert not records.status(stage, {"seed": 0}, {"epoch": 3}, inputs, ["out.npz"]).stale  # continues
    assert records.status(stage, {"seed": 0}, {"epoch": 1}, inputs, ["out.npz"]).stale  # went further
    (upstream / "a.bin").write_bytes(b"two")
    changed = records.digest_inputs({"a.bin": Inputs(upstream, ("a.bin",))})
    state = records.status(stage, {"seed": 0}, {"epoch": 2}, changed, ["out.npz"])
    assert state.stale and state.reason == "a.bin changed since this stage was made"
    (stage / "out.npz").write_bytes(b"tampered")
    state = records.status(stage, {"seed": 0}, {"epoch": 2}, inputs, ["out.npz"])
    assert not state.complete and not state.stale and "not the file this stage wrote" in state.reason
    with pytest.raises(UserError, match="a.bin: not found"):
        records.digest_inputs({"b": Inputs(tmp_path, ("a.bin",))})


def test_an_input_digest_is_read_from_the_upstream_record_while_the_file_is_unchanged(tmp_path, monkeypatch):
    (tmp_path / "x.npz").write_bytes(b"payload")
    records.start(tmp_path, {}, {}, {})
    records.finish(tmp_path, ["x.npz"])
    calls = []
    real = records.sha256_file
    monkeypatch.setattr(records, "sha256_file", lambda path: calls.append(path) or real(path))
    first = records.digest_inputs({"x": Inputs(tmp_path, ("x.npz",))})
    assert calls == []  # size and mtime as recorded: the recorded digest
    os.utime(tmp_path / "x.npz", ns=(1, 1))
    assert records.digest_inputs({"x": Inputs(tmp_path, ("x.npz",))}) == first and len(calls) == 1


@pytest.mark.parametrize("content", [b"\xff\xfe\x00garbage", b"[]", b"{}"])
def test_a_malformed_settings_json_is_one_line_naming_it(data_dir, content):
    settings = resolve("model", ["--tag", "smoke/DoomTakeCover", "--data_dir", str(data_dir)])
    folder = stage_dir(settings, "model")
    folder.mkdir(parents=True)
    (folder / "settings.json").write_bytes(content)
    with pytest.raises(UserError, match=r"model/settings.json: (unreadable JSON|not a model stage's settings)"):
        prepare_stage(settings, "model")


def test_a_second_copy_of_a_stage_is_refused_and_a_dead_holders_lock_taken_over(data_dir):
    settings = resolve("vision", ["--tag", "smoke/DoomTakeCover", "--data_dir", str(data_dir)])
    target = stage_dir(settings, "vision")
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(ROOT)!r})
        from pathlib import Path
        from worldmodels.core.layout import lock_stage
        lock_stage(Path({str(target)!r}))
        print("locked", flush=True)
        time.sleep(60)
        """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(UserError, match=rf"vision: in use by another run of this stage \(process {holder.pid} on"):
            prepare_stage(settings, "vision")
    finally:
        holder.kill()
        holder.wait()
    assert lock_path(target).read_text().startswith(str(holder.pid))  # its lock file stays, stale
    prepare_stage(settings, "vision")  # the kernel dropped the dead holder's lock
    assert lock_path(target).read_text().startswith(str(os.getpid()))


def test_a_resumed_log_drops_the_rows_logged_after_its_snapshot(tmp_path):
    with CSVLog(tmp_path / "log.csv", ["epoch", "loss"]) as log:
        for epoch in (1, 2, 3):
            log.write({"epoch": epoch, "loss": 1.0 / epoch})
    with CSVLog(tmp_path / "log.csv", ["epoch", "loss"], resume_after=("epoch", 2)) as log:
        log.write({"epoch": 3, "loss": 0.3})
    assert [row["epoch"] for row in read_log(tmp_path / "log.csv")] == ["1", "2", "3"]


def test_resume_from_is_read_and_never_written(data_dir, tmp_path):
    import model
    import random_rollouts
    import vision

    flags = ["--tag", "smoke/DoomTakeCover", "--data_dir", str(data_dir), "--cores", "1"]
    with pytest.raises(UserError, match=r"--resume_from: .*missing.npz: no readable snapshot file there"):
        model.main([*flags, "--resume_from", str(tmp_path / "missing.npz")])
    random_rollouts.main(flags)
    vision.main(flags)
    other = tmp_path / "other.npz"
    folder = model.main([*flags, "--epoch", "1"])
    shutil.copy2(folder / "snapshot.npz", other)
    before = other.read_bytes()
    model.main([*flags, "--epoch", "2", "--resume_from", str(other)])
    assert other.read_bytes() == before
    assert json.loads(str(load_npz(folder / "snapshot.npz")["progress"]))["epoch"] == 2


def test_a_rollout_of_the_wrong_schema_is_refused_before_the_vision_trains(data_dir):
    import random_rollouts
    import vision

    flags = ["--tag", "smoke/DoomTakeCover", "--data_dir", str(data_dir), "--cores", "1"]
    random_rollouts.main(flags)
    rollouts = stage_dir(resolve("vision", flags), "random_rollouts")
    good = load_npz(rollouts / "rollout_000002.npz")
    arrays = {k: v for k, v in good.items() if k != "settings"}
    cases = {"has shape": arrays | {"frames": arrays["frames"][:, :32]},
             "has dtype float32": arrays | {"frames": arrays["frames"].astype(np.float32)}}
    for message, bad in cases.items():
        save_npz(rollouts / "rollout_000002.npz", bad, good["settings"])
        with pytest.raises(UserError, match=rf"rollout_000002.npz: key 'frames' {message}"):
            vision.main(flags)
        assert not (stage_dir(resolve("vision", flags), "vision") / "snapshot.npz").exists()
    np.savez(rollouts / "rollout_000002.npz", **(arrays | {"frames": np.array([None], object)}))
    with pytest.raises(UserError, match=r"rollout_000002.npz: key 'frames' holds Python objects"):
        vision.main(flags)


def test_the_runner_never_starts_over_a_folder_of_another_experiment(copy):
    (copy / "other.toml").write_text(textwrap.dedent('''\
        description = "reads mine's rollouts, with another policy"
        extends = "smoke/DoomTakeCover"
        [common]
        rollouts_from = { value = "mine", source = "test" }
        [random_rollouts]
        repeat_probability = { value = 0.5, source = "test" }
        '''))
    rollouts = sorted(p.read_bytes() for p in folder(copy, "random_rollouts").glob("rollout_*.npz"))
    with pytest.raises(UserError, match=r"mine/random_rollouts: this rollout set was made with other settings "
                                        r"\(--repeat_probability 0.9 there, 0.5 here\), and the folder is another "
                                        r"experiment's \(--rollouts_from\)"):
        run.run(str(copy / "other.toml"), ["--data_dir", str(copy / "data"), "--cores", "1"])
    assert sorted(p.read_bytes() for p in folder(copy, "random_rollouts").glob("rollout_*.npz")) == rollouts
