"""Stage 1 end to end on the smoke settings: files, reproducibility, resume and errors."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

import random_rollouts
from tests.conftest import ROOT
from worldmodels.core.artefacts import load_npz
from worldmodels.core.errors import UserError
from worldmodels.core.logs import read_log
from worldmodels.data.rollouts import read_rollout

SMOKE = ["--tag", "smoke/DoomTakeCover", "--cores", "1"]


def folder_of(data_dir, game="DoomTakeCover", experiment="smoke-DoomTakeCover"):
    return data_dir / game / experiment / "random_rollouts"


def run(data_dir, *extra) -> random_rollouts.Summary:
    return random_rollouts.main([*SMOKE, "--data_dir", str(data_dir), *extra])


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """The smoke rollouts, collected once with 1 worker."""
    data_dir = tmp_path_factory.mktemp("smoke") / "data"
    summary = run(data_dir, "--record", "2")
    return data_dir, summary


def test_files_have_the_documented_keys_shapes_and_dtypes(smoke):
    data_dir, summary = smoke
    folder = folder_of(data_dir)
    files = sorted(folder.glob("rollout_*.npz"))
    assert [f.name for f in files] == [f"rollout_{i:06d}.npz" for i in range(4)]
    for path in files:
        data = np.load(path, allow_pickle=False)
        assert set(data.files) == {"frames", "actions", "rewards", "terminated", "seed", "settings"}
        T = len(data["actions"])
        assert data["frames"].shape == (T + 1, 64, 64, 3) and data["frames"].dtype == np.uint8
        assert data["actions"].shape == (T, 2) and data["actions"].dtype == np.float32
        assert data["rewards"].shape == (T,) and data["rewards"].dtype == np.float32
        assert data["terminated"].shape == (T,) and data["terminated"].dtype == np.bool_
        assert data["seed"].shape == () and data["seed"].dtype == np.int64
        assert T <= 40  # the smoke cap
        assert not data["terminated"][:-1].any()  # only the last step can end the episode
        settings = json.loads(str(data["settings"]))
        assert settings["game"] == "DoomTakeCover" and settings["balance_no_actions"] is True
        assert set(np.unique(data["actions"])) <= {0.0, 1.0}
    assert summary.rollouts == 4 and summary.collected == 4 and summary.kept == 0


def test_frames_change_and_seeds_differ(smoke):
    folder = folder_of(smoke[0])
    seeds = set()
    for path in folder.glob("rollout_*.npz"):
        data = read_rollout(path, 64, 2)
        seeds.add(int(data["seed"]))
    assert len(seeds) == 4
    moving = [read_rollout(p, 64, 2) for p in folder.glob("rollout_*.npz")]
    assert any(np.abs(d["frames"][-1].astype(int) - d["frames"][0]).mean() > 1 for d in moving)


def test_stage_writes_settings_log_summary_and_gifs(smoke):
    data_dir, _ = smoke
    folder = folder_of(data_dir)
    settings = json.loads((folder / "settings.json").read_text())
    assert settings["num_rollouts"] == 4 and settings["max_episode_steps"] == 40
    rows = read_log(folder / "log.csv")
    assert sorted(int(r["rollout"]) for r in rows) == [0, 1, 2, 3]
    assert json.loads((folder / "summary.json").read_text())["rollouts"] == 4
    gifs = sorted((folder / "samples").glob("*.gif"))
    assert [g.name for g in gifs] == ["rollout_000000.gif", "rollout_000001.gif"]
    frames = iio.imread(gifs[0], index=None)
    T = len(read_rollout(folder / "rollout_000000.npz", 64, 2)["actions"])
    # GIF writers merge repeated frames, so there can be fewer than T + 1.
    assert 2 <= frames.shape[0] <= T + 1 and frames.shape[1:] == (256, 256, 3)


def test_same_seed_identical_files_with_1_and_2_workers(smoke, tmp_path):
    run(tmp_path / "again")
    run(tmp_path / "two", "--cores", "2")
    for path in folder_of(smoke[0]).glob("rollout_*.npz"):
        assert (folder_of(tmp_path / "again") / path.name).read_bytes() == path.read_bytes()
        assert (folder_of(tmp_path / "two") / path.name).read_bytes() == path.read_bytes()


def test_another_seed_other_rollouts(smoke, tmp_path):
    run(tmp_path / "other", "--seed", "1", "--num_rollouts", "1")
    a = read_rollout(folder_of(smoke[0]) / "rollout_000000.npz", 64, 2)
    b = read_rollout(folder_of(tmp_path / "other") / "rollout_000000.npz", 64, 2)
    assert a["seed"] != b["seed"]


def test_offset_collects_other_ids_with_the_same_content(smoke, tmp_path):
    run(tmp_path / "offset", "--offset", "2", "--num_rollouts", "2")
    folder = folder_of(tmp_path / "offset")
    assert sorted(p.name for p in folder.glob("rollout_*.npz")) == ["rollout_000002.npz", "rollout_000003.npz"]
    assert (folder / "rollout_000003.npz").read_bytes() == \
        (folder_of(smoke[0]) / "rollout_000003.npz").read_bytes()


def test_resume_keeps_complete_files_and_redoes_deleted_and_corrupt_ones(smoke, tmp_path, capsys):
    data_dir = tmp_path / "resume"
    run(data_dir)
    folder = folder_of(data_dir)
    originals = {p.name: p.read_bytes() for p in folder.glob("rollout_*.npz")}
    (folder / "rollout_000001.npz").unlink()
    corrupt = folder / "rollout_000002.npz"
    corrupt.write_bytes(originals["rollout_000002.npz"][:1000])
    (folder / ".rollout_000003.npz.999.tmp").write_bytes(b"left by a killed worker")
    capsys.readouterr()
    summary = run(data_dir)
    assert (summary.kept, summary.collected) == (2, 2)
    assert f"{corrupt}: corrupt or unreadable" in capsys.readouterr().out
    assert {p.name: p.read_bytes() for p in folder.glob("rollout_*.npz")} == originals
    assert not list(folder.glob(".*.tmp"))
    # More rollouts later: the first ones are kept.
    summary = run(data_dir, "--num_rollouts", "5")
    assert (summary.kept, summary.collected) == (4, 1)


def test_different_settings_refuse_unless_no_resume(smoke, tmp_path):
    data_dir = tmp_path / "refuse"
    run(data_dir, "--num_rollouts", "1")
    with pytest.raises(UserError, match=r"settings.json: this folder was made with other settings "
                                        r"\(--frame_resize 64 there, 32 here\)"):
        run(data_dir, "--num_rollouts", "1", "--frame_resize", "32")
    summary = run(data_dir, "--num_rollouts", "1", "--frame_resize", "32", "--no_resume")
    assert summary.collected == 1
    data = load_npz(folder_of(data_dir) / "rollout_000000.npz")
    assert data["frames"].shape[1:] == (32, 32, 3)


def test_unwritable_data_dir_is_one_clear_error(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(UserError, match="cannot write"):
        run(blocker / "data", "--num_rollouts", "1")


def test_car_racing_rollouts_force_actions(tmp_path):
    summary = random_rollouts.main(["--tag", "smoke/CarRacing", "--data_dir", str(tmp_path), "--cores", "1",
                                    "--num_rollouts", "1", "--max_episode_steps", "30"])
    data = read_rollout(folder_of(tmp_path, "CarRacing", "smoke-CarRacing") / "rollout_000000.npz", 64, 3)
    assert data["actions"].any(axis=1).all()  # force_actions: never the all-zero action
    assert data["frames"].shape == (31, 64, 64, 3) and summary.collected == 1


@pytest.mark.parametrize("argv, message", [
    (["--tag", "nope/none"], "--tag nope/none: unknown tag"),
    (["--game", "Pong"], "--game Pong: unknown game"),
    (["--num_rollouts", "0"], "--num_rollouts: expected a value >= 1, got 0"),
])
def test_command_line_errors_are_one_line_and_exit_2(tmp_path, argv, message):
    result = subprocess.run([sys.executable, "random_rollouts.py", "--data_dir", str(tmp_path), *argv],
                            cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip() == f"error: {result.stderr.strip()[7:]}" and message in result.stderr
    assert result.stderr.strip().count("\n") == 0


def doom_engines() -> set[int]:
    """Process ids of running ViZDoom engines (each env runs one as a child process)."""
    found = set()
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and b"take_cover.wad" in (proc / "cmdline").read_bytes():
                found.add(int(proc.name))
        except OSError:
            pass
    return found


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs Linux's /proc")
def test_ctrl_c_leaves_only_complete_files_and_no_engines(tmp_path):
    before = doom_engines()
    # Restore the default SIGINT handling, which a shell ignores for background jobs.
    process = subprocess.Popen([sys.executable, "random_rollouts.py", "--game", "DoomTakeCover",
                                "--data_dir", str(tmp_path), "--num_rollouts", "5000", "--cores", "2",
                                "--max_episode_steps", "200"], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    folder = folder_of(tmp_path, experiment="default")
    deadline = time.monotonic() + 60
    while len(list(folder.glob("rollout_*.npz"))) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130 and "rerun the same command to resume" in err
    files = list(folder.glob("rollout_*.npz"))
    assert 3 <= len(files) < 5000
    for path in files:
        read_rollout(path, 64, 2)  # every file that looks complete is complete
    deadline = time.monotonic() + 10
    while doom_engines() - before and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not doom_engines() - before  # the workers closed their engines


def test_a_full_disk_stops_with_one_line_and_keeps_complete_files(tmp_path, monkeypatch):
    import errno
    import os

    from worldmodels.core import artefacts

    data_dir = tmp_path / "full"
    run(data_dir, "--num_rollouts", "2")
    folder = folder_of(data_dir)
    kept = {p.name: p.read_bytes() for p in folder.glob("rollout_*.npz")}

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(artefacts, "_write_npz", full)
    with pytest.raises(UserError, match=r"rollout_000002.npz: disk full while writing"):
        run(data_dir, "--num_rollouts", "4")
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in folder.glob("rollout_*.npz")} == kept
    assert not list(folder.glob(".*.tmp"))


def test_pommerman_games_give_four_rollouts_of_states(tmp_path):
    argv = ["--tag", "smoke/PommeTeamCompetition", "--cores", "1", "--num_rollouts", "2"]
    summary = random_rollouts.main([*argv, "--data_dir", str(tmp_path / "a")])
    folder = folder_of(tmp_path / "a", "PommeTeamCompetition", "smoke-PommeTeamCompetition")
    files = sorted(folder.glob("rollout_*.npz"))
    assert [f.name for f in files] == [f"rollout_{i:06d}.npz" for i in range(8)]  # games 0 and 1
    game = [load_npz(files[i]) for i in range(4)]
    for agent, data in enumerate(game):
        T = len(data["actions"])
        assert data["states"].shape == (T + 1, 375) and data["states"].dtype == np.uint8
        assert data["actions"].shape == (T, 1) and set(np.unique(data["actions"])) <= set(range(6))
        assert data["settings"]["agent"] == agent and data["settings"]["game_id"] == 0
        assert T == len(game[0]["actions"])  # the four views of one game last as long as it
    positions = {tuple(d["states"][0][363:365]) for d in game}
    assert positions == {(1, 1), (9, 1), (9, 9), (1, 9)}  # each rollout is one agent's view
    assert summary.rollouts == 2
    # The same seed gives the same files, and a rerun keeps them.
    random_rollouts.main([*argv, "--data_dir", str(tmp_path / "b"), "--cores", "2"])
    again = folder_of(tmp_path / "b", "PommeTeamCompetition", "smoke-PommeTeamCompetition")
    assert all((again / f.name).read_bytes() == f.read_bytes() for f in files)
    assert random_rollouts.main([*argv, "--data_dir", str(tmp_path / "a")]).kept == 2
