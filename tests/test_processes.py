"""Processes and signals (issue 18): Ctrl-C, a file-size limit, kill -9 and a crashing engine end a
stage cleanly, with one line, and leave neither half-written files nor engines behind."""

from __future__ import annotations

import contextlib
import os
import re
import resource
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import random_rollouts
from tests.conftest import ROOT
from worldmodels.core.errors import report_errors
from worldmodels.data import rollouts
from worldmodels.data.rollouts import read_rollout

pytestmark = pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs Linux's /proc")


def session_processes(session: int) -> dict[int, tuple[str, list[str]]]:
    """The live processes of `session` (zombies hold nothing): pid -> (name, command line)."""
    found = {}
    for proc in Path("/proc").iterdir():
        try:
            stat = (proc / "stat").read_text()
            fields = stat.rpartition(")")[2].split()  # state, ppid, pgrp, session, ...
            if proc.name.isdigit() and int(fields[3]) == session and fields[0] != "Z":
                found[int(proc.name)] = (stat[stat.index("(") + 1:stat.rindex(")")],
                                         (proc / "cmdline").read_bytes().decode().split("\0"))
        except (OSError, ValueError, IndexError):
            pass
    return found


def engines(session: int) -> dict[int, list[str]]:
    """The ViZDoom engines of `session`: pid -> command line."""
    return {pid: args for pid, (_, args) in session_processes(session).items()
            if any("take_cover.wad" in arg for arg in args)}


@pytest.fixture
def start_stage():
    """`start_stage(data_dir, *argv)`: `random_rollouts.py` in a session of its own (its pid is the
    session's id), its stdout a pipe, with Ctrl-C's default handling (a shell ignores SIGINT in
    background jobs); whatever a failing test leaves of its sessions is killed afterwards."""
    sessions = []

    def start(data_dir, *argv, limit_file_size: int | None = None) -> subprocess.Popen:
        def prepare():
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            if limit_file_size is not None:
                resource.setrlimit(resource.RLIMIT_FSIZE, (limit_file_size, limit_file_size))

        stage = subprocess.Popen([sys.executable, "random_rollouts.py", "--data_dir", str(data_dir), *argv],
                                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 start_new_session=True, preexec_fn=prepare)
        sessions.append(stage.pid)
        return stage

    yield start
    for pid in [pid for session in sessions for pid in session_processes(session)]:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)


def wait_for(condition, seconds: float = 60.0) -> bool:
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def messages(stderr: str) -> list[str]:
    """The lines of stderr, less the progress bar's."""
    return [line for line in stderr.replace("\r", "\n").splitlines() if line.strip() and "rollout/s" not in line
            and "random_rollouts:" not in line]


def assert_only_complete_files(folder: Path, action_dim: int = 2) -> None:
    assert not list(folder.rglob(".*.tmp"))
    for path in folder.rglob("rollout_*.npz"):
        read_rollout(path, 64, action_dim)


# ------------------------------------------------------------------------------------ 1. Ctrl-C

def test_ctrl_c_while_the_engine_starts_is_one_line_and_exit_130(tmp_path, start_stage):
    """A terminal's Ctrl-C signals the whole process group, the engine included; one interrupted
    while it starts made the binding crash (SIGSEGV, rc -11)."""
    stage = start_stage(tmp_path, "--tag", "smoke/DoomTakeCover", "--cores", "1", "--num_rollouts", "50")
    assert wait_for(lambda: engines(stage.pid), 60)
    os.killpg(stage.pid, signal.SIGINT)
    _, err = stage.communicate(timeout=60)
    assert stage.returncode == 130, err
    assert messages(err) == ["interrupted: completed artefacts are kept; rerun the same command to resume"]
    assert_only_complete_files(tmp_path)
    assert wait_for(lambda: not engines(stage.pid), 10)


@pytest.mark.slow
@pytest.mark.parametrize("game, action_dim", [("DoomTakeCover", 2), ("CarRacing", 3), ("PommeTeamCompetition", 1)])
def test_ctrl_c_mid_run_is_one_line_and_exit_130(tmp_path, start_stage, game, action_dim):
    stage = start_stage(tmp_path, "--tag", f"smoke/{game}", "--cores", "1", "--num_rollouts", "2000")
    assert wait_for(lambda: len(list(tmp_path.rglob("rollout_*.npz"))) >= 2, 120)
    os.killpg(stage.pid, signal.SIGINT)
    _, err = stage.communicate(timeout=60)
    assert stage.returncode == 130, err
    assert messages(err) == ["interrupted: completed artefacts are kept; rerun the same command to resume"]
    if game != "PommeTeamCompetition":  # its rollouts have states, not frames
        assert_only_complete_files(tmp_path, action_dim)
    assert not list(tmp_path.rglob(".*.tmp")) and wait_for(lambda: not engines(stage.pid), 10)


# ------------------------------------------------------------------------- 1. a file-size limit

def test_a_file_size_limit_below_the_engines_shared_memory_is_one_line_and_exit_2(tmp_path, start_stage):
    """`ulimit -f 100`: the engine could not create its shared memory, and the binding crashed (SIGSEGV)."""
    stage = start_stage(tmp_path, "--tag", "smoke/DoomTakeCover", "--cores", "1", limit_file_size=100 * 1024)
    _, err = stage.communicate(timeout=60)
    assert stage.returncode == 2, err
    assert len(messages(err)) == 1 and messages(err)[0].startswith("error: /dev/shm: ViZDoom's engine needs a "
                                                                   "file-size limit (ulimit -f)")
    assert_only_complete_files(tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("limit, record, too_large", [
    (32, "0", "rollout_000000.npz"),  # a smoke rollout is about 90 KB
    (150, "1", "samples/rollout_000000.gif"),  # its GIF about 500 KB (imageio printed a traceback after the line)
])
def test_a_file_larger_than_the_file_size_limit_is_one_line_naming_it(tmp_path, start_stage, limit, record,
                                                                       too_large):
    """Python ignores SIGXFSZ, so a write past the limit raises EFBIG, which names the file."""
    stage = start_stage(tmp_path, "--tag", "smoke/CarRacing", "--cores", "1", "--num_rollouts", "1",
                        "--record", record, limit_file_size=limit * 1024)
    _, err = stage.communicate(timeout=120)
    assert stage.returncode == 2, err
    [line] = messages(err)
    assert line.startswith(f"error: {tmp_path}") and line.split(": ")[1].endswith(too_large)
    assert "File too large" in line or "ulimit -f" in line  # EFBIG, as worldmodels.core.artefacts words it
    assert_only_complete_files(tmp_path, 3)
    assert not list(tmp_path.rglob("*.gif"))


# ----------------------------------------------------------------------- 2. kill -9 of the stage

@pytest.mark.parametrize("cores", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_kill_9_of_the_stage_takes_its_engines_and_workers_with_it(tmp_path, start_stage, cores):
    """The engines (and workers) held the stage's stdout for minutes: a `| tee` hung."""
    stage = start_stage(tmp_path, "--game", "DoomTakeCover", "--cores", str(cores), "--num_rollouts", "500")
    assert wait_for(lambda: len(engines(stage.pid)) == cores, 120)
    instances = [args[args.index("+viz_instance_id") + 1] for args in engines(stage.pid).values()]
    os.kill(stage.pid, signal.SIGKILL)
    killed = time.monotonic()
    while time.monotonic() - killed < 10 and select.select([stage.stdout], [], [], 10 - (time.monotonic() - killed))[0]:
        if not os.read(stage.stdout.fileno(), 65536):
            break  # end of file: nothing holds the pipe any more
    else:
        pytest.fail(f"the pipe is still held 10 s after kill -9: {session_processes(stage.pid)}")
    stage.wait()
    assert wait_for(lambda: not session_processes(stage.pid), 5), session_processes(stage.pid)
    # The engines' 10 MB of shared memory is removed too.
    assert not [name for name in os.listdir("/dev/shm") if any(name.endswith(i) for i in instances)]


# ------------------------------------------------------------------------ 3. an engine that crashes

def kill_engine_mid_rollout(monkeypatch, rollouts_to_crash: set[int]):
    """Kill -9 the engine at the 10th step of the `rollouts_to_crash`-th (1-based) rollouts played."""
    real = rollouts.play_rollout
    played = {"n": 0}

    def crashing(env, *args):
        played["n"] += 1
        if played["n"] in rollouts_to_crash:
            step, steps = env.step, {"n": 0}
            marker = env.unwrapped._workdir

            def killing_step(action):
                steps["n"] += 1
                if steps["n"] == 10:
                    for proc in Path("/proc").iterdir():
                        try:
                            if proc.name.isdigit() and marker.encode() in (proc / "cmdline").read_bytes():
                                os.kill(int(proc.name), signal.SIGKILL)
                        except OSError:
                            pass
                    time.sleep(0.2)
                return step(action)

            monkeypatch.setattr(env, "step", killing_step)
        return real(env, *args)

    monkeypatch.setattr(rollouts, "play_rollout", crashing)


def folder_of(data_dir: Path) -> Path:
    return data_dir / "DoomTakeCover" / "smoke-DoomTakeCover" / "random_rollouts"


SMOKE = ["--tag", "smoke/DoomTakeCover", "--cores", "1", "--num_rollouts", "3"]


def test_an_engine_that_crashes_once_is_replaced_and_the_rollout_replayed(tmp_path, monkeypatch, capsys):
    random_rollouts.main([*SMOKE, "--data_dir", str(tmp_path / "plain")])
    kill_engine_mid_rollout(monkeypatch, {2})
    capsys.readouterr()
    summary = random_rollouts.main([*SMOKE, "--data_dir", str(tmp_path / "crashed")])
    assert summary.collected == 3
    assert re.search(r"warning: \S+rollout_000001.npz: rollout 1: ViZDoom's engine crashed", capsys.readouterr().out)
    for path in folder_of(tmp_path / "plain").glob("rollout_*.npz"):
        assert (folder_of(tmp_path / "crashed") / path.name).read_bytes() == path.read_bytes()


def test_an_engine_that_crashes_twice_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    kill_engine_mid_rollout(monkeypatch, {2, 3})
    capsys.readouterr()
    with pytest.raises(SystemExit) as exited:
        report_errors(random_rollouts.main)([*SMOKE, "--data_dir", str(tmp_path)])
    assert exited.value.code == 2
    [line] = messages(capsys.readouterr().err)
    assert line.startswith(f"error: {folder_of(tmp_path) / 'rollout_000001.npz'}: rollout 1: ViZDoom's engine "
                           "crashed (ViZDoom")  # the binding's exception, which depends on its version
    assert line.endswith("again after a retry with a fresh engine; completed work is kept, rerun to resume")
    assert sorted(p.name for p in folder_of(tmp_path).glob("rollout_*.npz")) == ["rollout_000000.npz"]
    assert_only_complete_files(tmp_path)


@pytest.mark.slow
def test_a_workers_engine_killed_mid_run_gives_the_same_files(tmp_path, start_stage):
    """`--cores 2`: an engine killed from outside (as by the out-of-memory killer) is replaced in its worker."""
    argv = ["--tag", "smoke/DoomTakeCover", "--num_rollouts", "40", "--max_episode_steps", "100"]
    random_rollouts.main([*argv, "--cores", "1", "--data_dir", str(tmp_path / "plain")])
    stage = start_stage(tmp_path / "killed", *argv, "--cores", "2")
    assert wait_for(lambda: len(list(folder_of(tmp_path / "killed").glob("rollout_*.npz"))) >= 5, 120)
    os.kill(min(engines(stage.pid)), signal.SIGKILL)
    out, err = stage.communicate(timeout=120)
    assert stage.returncode == 0, err
    assert "replayed it with a fresh engine" in out
    for path in folder_of(tmp_path / "plain").glob("rollout_*.npz"):
        assert (folder_of(tmp_path / "killed") / path.name).read_bytes() == path.read_bytes()


def test_an_episode_whose_engine_crashes_is_replayed_once_with_a_fresh_engine(monkeypatch):
    """Stages 4 and 5 (`worldmodels.control.agent.run_episode`): one crash replays the episode, two are
    one line."""
    from types import SimpleNamespace

    from worldmodels.control import agent
    from worldmodels.core.errors import EngineCrash, UserError

    built, closed, played = [], [], []

    class Env:
        def close(self):
            closed.append(self)

    def play(envs, vae, model, shape, params, seeds, record, fail=frozenset({1})):
        played.extend(envs)
        if len(played) in fail:
            raise EngineCrash("ViZDoom's engine crashed (test)")
        return [agent.EpisodeResult(7.0, 3, 0.0)] * len(envs)

    monkeypatch.setattr(agent, "_WORKER", {})
    monkeypatch.setattr(agent, "play_episodes", play)
    monkeypatch.setattr(agent, "closed_at_exit", lambda build: built.append(Env()) or built[-1])
    monkeypatch.setattr(agent, "load_vision", lambda path: (None, {}))
    monkeypatch.setattr(agent, "load_model", lambda path: (None, {}))
    job = agent.EpisodeJob("vision.npz", "model.npz", SimpleNamespace(game="DoomTakeCover"), np.zeros(1, np.float32),
                           5, None)
    assert agent.run_episode(job).reward == 7.0
    assert len(built) == 2 and closed == [built[0]] and played == built  # the replay ran on a fresh engine
    monkeypatch.setattr(agent, "play_episodes", lambda *args: play(*args, fail=frozenset(range(10))))
    with pytest.raises(UserError, match=r"^episode of seed 5: ViZDoom's engine crashed \(test\), again after a retry"):
        agent.run_episode(job)
