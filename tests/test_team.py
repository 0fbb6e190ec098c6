"""The Pommerman controller pair (thesis 3.1.4.3, Table 4.12) and its win-rate test (4.3.1.5).

The Pommerman Vision is stood in for by a tiny dense encoder with the Vision's interface
(`encode(states (B, 375)) -> (mu, logvar)`) and the Model by a small MDN-LSTM, both built here;
`team.load_agent_models` is patched to return them (so these tests run with `--cores 1`). The
last test runs the smoke tag's five stages through their files once the dense Vision exists.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys

import numpy as np
import pytest
import torch
from torch import nn

import controller as controller_stage
import test as test_stage
from envs.pommerman import PommeTeamCompetition, SimpleAgent
from envs.pommerman.constants import Result
from tests.conftest import ROOT, assert_same_arrays, interrupted_then_resumed
from worldmodels.control.cmaes import CMAES
from worldmodels.core import seeding, tags
from worldmodels.core.artefacts import load_npz
from worldmodels.core.cli import resolve
from worldmodels.core.errors import UserError
from worldmodels.core.logs import read_log
from worldmodels.memory.mdnrnn import MDNRNN
from worldmodels.pommerman import pair, team
from worldmodels.pommerman.team import (
    LOSS,
    TIE,
    WIN,
    GameResult,
    TeamJob,
    play_team_game,
    tally,
    team_shape,
    trial_setup,
)

Z, H = 3, 4  # the stand-ins' sizes: 6 x (375 + 4 + 4) + 6 = 2,304 parameters per member
SMOKE = ["--tag", "smoke/PommeTeamCompetition", "--cores", "1"]


class StandInVision(nn.Module):
    """A dense encoder with the Vision's interface: `encode(frames_to_tensor(states))` -> `mu`,
    `logvar` (B, z)."""

    variational = True

    def __init__(self, z_dim: int = Z):
        super().__init__()
        self.z_dim = z_dim
        self.linear = nn.Linear(375, z_dim)

    @staticmethod
    def frames_to_tensor(states) -> torch.Tensor:
        return torch.as_tensor(states).float() / 13.0  # (B, 375)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu = self.linear(x)  # (B, z)
        return mu, torch.zeros_like(mu)


def stand_in_models(vision_path: str, model_path: str):
    torch.manual_seed(0)
    return StandInVision().eval(), MDNRNN(Z, 1, H, 2).eval()


@pytest.fixture
def stand_ins():
    """Every agent's Vision and Model are the stand-ins, whatever the files (a patch of its own, which
    outlives the test's `monkeypatch.undo()`)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(team, "load_agent_models", stand_in_models)
        # No Vision or Model files to record as the stages' inputs (`worldmodels.core.records`).
        patch.setattr(controller_stage, "inputs", lambda settings: {})
        patch.setattr(test_stage, "inputs", lambda settings: {})
        yield stand_in_models("", "")


def shape():
    return team_shape(1, "s,h,c", Z, H)


def job(params, setup, opponent="simple", opponent_team=None, cap=None, max_steps=800):
    return TeamJob("vision.npz", "model.npz", shape(), np.asarray(params, np.float32), setup, opponent,
                   None if opponent_team is None else np.asarray(opponent_team, np.float32), cap, max_steps)


def random_pair(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((2, shape().parameters))


# ------------------------------------------------------------------------------------- the games

def test_the_pairs_controller_is_table_4_12s():
    assert team_shape(1, "s,h,c", 16, 512).parameters == 8400  # 6 x (375 + 512 + 512) + 6, per member
    s = shape()
    params = torch.zeros(2, s.parameters)
    params[0, s.outputs * s.input_dim + 4] = 1.0  # bias of output 4 (Right) is the largest
    params[1, s.outputs * s.input_dim + 5] = 1.0  # Bomb
    state = type("State", (), {"h": torch.zeros(2, H), "c": torch.zeros(2, H)})()
    features = team.controller_features(s, torch.zeros(2, Z), state, torch.zeros(2, 375))
    assert team.act(s, params, features).tolist() == [[4.0], [5.0]]  # the argmax of the six outputs


def test_corners_are_randomised_within_the_team_and_seeded():
    setups = [trial_setup(7, seeding.PAIR_TRIALS, 0, t) for t in range(64)]
    assert {s.team_slots for s in setups} == {(0, 2), (2, 0), (1, 3), (3, 1)}  # both sides, both orders
    for s in setups:
        assert {s.team_slots[0] % 2, s.team_slots[1] % 2} == {s.team_slots[0] % 2}  # partners kitty-corner
        assert set(s.team_slots) | set(s.opponent_slots) == {0, 1, 2, 3}
    assert len({s.env_seed for s in setups}) == 64
    assert trial_setup(7, seeding.PAIR_TRIALS, 0, 3) == setups[3]
    assert trial_setup(8, seeding.PAIR_TRIALS, 0, 3) != setups[3]


def test_the_same_seed_gives_the_same_game_whatever_was_played_before(stand_ins):
    vision, model = stand_ins
    jobs = [job(random_pair(i), trial_setup(0, seeding.PAIR_TRIALS, 0, i), opponent) for i, opponent in
            enumerate(["simple", "simple", "self-play", "simple"])]
    jobs[2] = job(random_pair(2), jobs[2].setup, "self-play", random_pair(9))
    env = PommeTeamCompetition()
    forward = [play_team_game(env, vision, model, j) for j in jobs]
    backward = [play_team_game(PommeTeamCompetition(), vision, model, j) for j in reversed(jobs)][::-1]
    assert [(r.outcome, r.reward, r.steps) for r in forward] == [(r.outcome, r.reward, r.steps) for r in backward]


def test_simple_agents_play_the_opponents_from_their_own_generators(stand_ins, monkeypatch):
    """Replaying the recorded game: the opponents' actions are those of SimpleAgents drawing from
    random.Random(seed) of the game's setup, acting only while alive."""
    vision, model = stand_ins
    recorded = []
    real_step = PommeTeamCompetition.step

    def step(self, actions):
        recorded.append((self.game.get_state(), dict(actions)))
        return real_step(self, actions)

    monkeypatch.setattr(PommeTeamCompetition, "step", step)
    setup = trial_setup(0, seeding.PAIR_TRIALS, 0, 5)
    result = play_team_game(PommeTeamCompetition(), vision, model, job(random_pair(5), setup))
    monkeypatch.undo()
    assert len(recorded) == result.steps > 10
    env = PommeTeamCompetition()
    agents = {slot: SimpleAgent(random.Random(seed)) for slot, seed in zip(setup.opponent_slots,
                                                                          setup.opponent_seeds, strict=True)}
    for state, actions in recorded:
        env.reset(options={"state": state})
        observations = env._observations()
        for slot, agent in agents.items():
            name = f"agent_{slot}"
            if 10 + slot in observations[name]["alive"]:
                assert actions[name] == agent.act(observations[name])
            else:
                assert name not in actions


class ScriptedEnd(PommeTeamCompetition):
    """The game, ending at its second step with a chosen info."""

    def __init__(self, info):
        super().__init__()
        self.info = info

    def step(self, actions):
        observations, rewards, terminations, truncations, infos = super().step(actions)
        if self.game.step_count == 2:
            winners = self.info.get("winners", [])
            rewards = {a: (1.0 if i in winners else -1.0) for i, a in enumerate(self.possible_agents)}
            infos = {a: dict(self.info) for a in self.possible_agents}
            self.agents = []
        return observations, rewards, terminations, truncations, infos


@pytest.mark.parametrize("info, team_slots, outcome, reward", [
    ({"result": Result.Win, "winners": [1, 3]}, (3, 1), WIN, 1.0),
    ({"result": Result.Win, "winners": [1, 3]}, (0, 2), LOSS, -1.0),
    ({"result": Result.Win, "winners": [0, 2]}, (2, 0), WIN, 1.0),
    ({"result": Result.Tie}, (0, 2), TIE, -1.0),
])
def test_the_outcome_is_the_teams(stand_ins, info, team_slots, outcome, reward):
    vision, model = stand_ins
    setup = team.TrialSetup(11, team_slots, tuple(sorted({0, 1, 2, 3} - set(team_slots))), (1, 2))
    result = play_team_game(ScriptedEnd(info), vision, model, job(random_pair(0), setup))
    assert (result.outcome, result.reward, result.steps) == (outcome, reward, 2)


def test_a_game_cut_by_the_curriculum_is_undecided(stand_ins):
    vision, model = stand_ins
    setup = trial_setup(0, seeding.PAIR_TRIALS, 0, 0)
    result = play_team_game(PommeTeamCompetition(), vision, model, job(random_pair(0), setup, cap=3))
    assert (result.outcome, result.reward, result.steps) == (TIE, 0.0, 3)


def test_survival_is_the_share_of_steps_each_member_outlived(stand_ins, monkeypatch):
    """`GameResult.survival`, counted here from the game's own `alive` lists after every step."""
    vision, model = stand_ins
    setup = trial_setup(0, seeding.PAIR_TRIALS, 0, 7)
    alive_after = []
    real_step = PommeTeamCompetition.step

    def step(env, actions):
        out = real_step(env, actions)
        alive_after.append([a.alive for a in env.game.agents])
        return out

    monkeypatch.setattr(PommeTeamCompetition, "step", step)
    shares = []
    for seed in range(4):
        alive_after.clear()
        result = play_team_game(PommeTeamCompetition(), vision, model, job(random_pair(seed), setup, cap=150))
        expected = np.mean([[alive[slot] for slot in setup.team_slots] for alive in alive_after])
        assert len(alive_after) == result.steps and result.survival == pytest.approx(expected)
        shares.append(result.survival)
    assert 0.0 <= min(shares) < max(shares) <= 1.0  # the pairs' games differ


def test_wins_plus_survival_orders_equal_wins_by_survival_only(monkeypatch):
    games = {0: [(WIN, 0.2), (LOSS, 0.1)], 1: [(WIN, 0.9), (LOSS, 0.8)], 2: [(LOSS, 1.0), (TIE, 1.0)],
             3: [(WIN, 0.0), (WIN, 0.0)]}  # pair -> (outcome, survival) per trial

    def play(executor, jobs):
        return [GameResult(games[int(j.team[0, 0])][t % 2][0], 0.0, 10, 0.0, None, games[int(j.team[0, 0])][t % 2][1])
                for t, j in enumerate(jobs)]

    monkeypatch.setattr(pair, "play_games", play)
    pairs = np.zeros((4, 2, 3))
    pairs[:, 0, 0] = np.arange(4)
    fitness = {}
    for name in ("wins", "wins+survival"):
        settings = resolve("controller", [*SMOKE, "--trials", "2", "--pair_fitness", name, "--opponent", "simple"])
        fitness[name] = pair.pair_fitness(settings, None, ("v", "m"), shape(), pairs, pairs[0], 0, None)
    assert fitness["wins"].tolist() == [1, 1, 0, 2]  # Table 4.12
    assert fitness["wins+survival"] == pytest.approx([1 + 0.5 * 0.15, 1 + 0.5 * 0.85, 0.5, 2.0])
    assert np.argsort(fitness["wins+survival"]).tolist() == [2, 0, 1, 3]  # a win outranks any survival


def test_a_model_with_one_hot_actions_is_fed_one_hot():
    class Model:
        action_dim = 6

    one_hot = team.model_actions(Model(), torch.tensor([[2.0], [5.0]]))
    assert one_hot.tolist() == [[0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0, 1]]
    Model.action_dim = 3
    with pytest.raises(UserError, match="3 action inputs"):
        team.model_actions(Model(), torch.tensor([[2.0]]))


# ------------------------------------------------------------------------------ stage 4: the pair

class Spy:
    """Records every game played and every CMA-ES tell, and the means after each tell."""

    def __init__(self, monkeypatch):
        self.games: list[list[tuple[TeamJob, GameResult]]] = []
        self.tells: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        real_play, real_tell = pair.play_games, CMAES.tell

        def play_games(executor, jobs):
            results = real_play(executor, jobs)
            if jobs[0].cap is not None or jobs[0].opponent == "self-play":  # a generation, not an evaluation
                self.games.append(list(zip(jobs, results, strict=True)))
            return results

        def tell(es, solutions, fitnesses):
            real_tell(es, solutions, fitnesses)
            self.tells.setdefault(id(es), []).append((np.array(solutions), np.array(fitnesses), es.mean.copy()))

        monkeypatch.setattr(pair, "play_games", play_games)
        monkeypatch.setattr(CMAES, "tell", tell)


def test_candidate_i_plays_with_candidate_i_and_both_learn_the_same_wins(stand_ins, data_dir, monkeypatch):
    spy = Spy(monkeypatch)
    folder = controller_stage.main([*SMOKE, "--data_dir", str(data_dir), "--opponent", "simple", "--generations",
                                    "3", "--lambda_", "5", "--trials", "3", "--curriculum", "30,20"])
    first, second = spy.tells.values()
    assert len(first) == len(second) == len(spy.games) == 3
    for generation, games in enumerate(spy.games):
        assert len(games) == 5 * 3
        for index, (j, _) in enumerate(games):
            i, t = divmod(index, 3)
            assert np.array_equal(j.team[0], first[generation][0][i].astype(np.float32))  # candidate i of each
            assert np.array_equal(j.team[1], second[generation][0][i].astype(np.float32))
            assert j.setup == games[t][0].setup  # trial t is the same game for every pair
            assert j.opponent == "simple" and j.opponent_team is None
        wins = np.array([[r.outcome == WIN for _, r in games[i * 3:(i + 1) * 3]] for i in range(5)]).sum(1)
        assert np.array_equal(first[generation][1], wins) and np.array_equal(second[generation][1], wins)
    assert [g[0][0].cap for g in spy.games][0] == 20  # the smoke's 20-step game is within the first cap (30)
    controller_file = load_npz(folder / "controller.npz")
    assert controller_file["mean"].shape == controller_file["best"].shape == (2, shape().parameters)
    assert np.allclose(controller_file["mean"], [first[-1][2], second[-1][2]])
    rows = read_log(folder / "log.csv")
    assert [int(r["generation"]) for r in rows] == [1, 2, 3]
    assert [float(r["best"]) for r in rows] == [float(g[1].max()) for g in first]
    assert (folder / "rewards.png").exists() and list((folder / "samples").glob("real_*.gif"))


def test_the_curriculum_caps_the_games(stand_ins, data_dir, monkeypatch):
    spy = Spy(monkeypatch)
    controller_stage.main([*SMOKE, "--data_dir", str(data_dir), "--opponent", "simple", "--generations", "3",
                           "--curriculum", "5,3"])
    caps = [g[0][0].cap for g in spy.games]
    assert caps[0] == 5 and all(r.steps <= 5 for _, r in spy.games[0])
    assert caps[1] == 8  # the first generation's best is always a new best
    assert [int(r["max_timesteps"]) for r in read_log(data_dir / "PommeTeamCompetition" /
                                                      "smoke-PommeTeamCompetition" / "controller" / "log.csv")] == caps


def test_self_play_refreshes_the_frozen_pair_every_interval(stand_ins, data_dir, monkeypatch):
    spy = Spy(monkeypatch)
    folder = controller_stage.main([*SMOKE, "--data_dir", str(data_dir), "--generations", "5",
                                    "--self_play_interval", "2", "--eval_interval", "0"])
    first, second = spy.tells.values()
    means_after = {g + 1: np.stack([first[g][2], second[g][2]]).astype(np.float32) for g in range(5)}
    start = np.stack([seeding.generator(0, seeding.PAIR_X0, m).standard_normal(shape().parameters)
                      for m in range(2)]).astype(np.float32)  # x0 of each member
    expected = [start, start, means_after[2], means_after[2], means_after[4]]  # generations 1..5
    for games, frozen in zip(spy.games, expected, strict=True):
        for j, _ in games:
            assert j.opponent == "self-play" and np.array_equal(j.opponent_team, frozen)
    assert [int(r["opponent_generation"]) for r in read_log(folder / "log.csv")] == [0, 0, 2, 2, 4]


@pytest.mark.parametrize("opponent", ["self-play", "simple"])
def test_a_killed_run_resumes_to_the_same_pair(stand_ins, tmp_path, monkeypatch, opponent):
    argv = [*SMOKE, "--opponent", opponent, "--generations", "5", "--self_play_interval", "2",
            "--snapshot_interval", "1", "--curriculum", "20,10", "--max_episode_steps", "60"]
    whole = controller_stage.main([*argv, "--data_dir", str(tmp_path / "whole")])
    resumed = interrupted_then_resumed(monkeypatch, pair, "pair_fitness", 4,  # in generation 4
                                       lambda: controller_stage.main([*argv, "--data_dir", str(tmp_path / "broken")]))
    assert_same_arrays(load_npz(whole / "controller.npz"), load_npz(resumed / "controller.npz"))
    a, b = load_npz(whole / "snapshot_00005.npz"), load_npz(resumed / "snapshot_00005.npz")
    histories = [[{k: v for k, v in row.items() if k != "seconds"} for row in json.loads(str(x.pop("history")))]
                 for x in (a, b)]
    assert histories[0] == histories[1] and len(histories[0]) == 5
    assert_same_arrays(a, b)  # both CMA-ES states, the frozen pair, the curriculum
    assert sorted(p.name for p in resumed.glob("snapshot_*.npz")) == ["snapshot_00004.npz", "snapshot_00005.npz"]
    assert a["opponent"].shape == (2, shape().parameters)
    assert int(a["opponent_generation"]) == (4 if opponent == "self-play" else 0)  # refreshed after generation 4
    assert {k.split("/")[0] for k in a if "/" in k} == {"cma0", "cma1"}


def test_bad_settings_are_one_line_errors(stand_ins, data_dir):
    with pytest.raises(UserError, match="^--weights_type 2: the split scalar action is defined for Take Cover"):
        controller_stage.main([*SMOKE, "--data_dir", str(data_dir), "--weights_type", "2"])
    with pytest.raises(UserError, match="^--in_dream: the Pommerman pair is evolved in the real game"):
        controller_stage.main([*SMOKE, "--data_dir", str(data_dir), "--in_dream"])


def test_weights_type_2_on_the_command_line_exits_2_with_one_line(tmp_path):
    run = subprocess.run([sys.executable, str(ROOT / "controller.py"), "--game", "PommeTeamCompetition",
                          "--weights_type", "2", "--data_dir", str(tmp_path)], capture_output=True, text=True)
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and run.stderr.startswith("error: --weights_type 2")


# ------------------------------------------------------------------------------- stage 5: win rate

def test_win_rates_are_counted_from_the_outcomes(stand_ins, data_dir, monkeypatch, capsys):
    outcomes = [WIN, TIE, LOSS, WIN, LOSS]  # by game: 2 wins, 1 tie, 2 losses
    seeds = [trial_setup(0, seeding.PAIR_TEST_GAMES, i).env_seed for i in range(5)]

    def scripted(j: TeamJob) -> GameResult:
        outcome = outcomes[seeds.index(j.setup.env_seed)]
        return GameResult(outcome, 1.0 if outcome == WIN else -1.0, 10, 0.0)

    monkeypatch.setattr(test_stage, "run_team_game", scripted)
    stats = test_stage.main([*SMOKE, "--data_dir", str(data_dir), "--rollouts", "5", "--random_agent"])
    assert (stats["games"], stats["wins"], stats["ties"], stats["losses"]) == (5, 2, 1, 2)
    assert stats["win_rate"] == 0.4 and stats["tie_rate"] == 0.2 and stats["loss_rate"] == 0.4
    results = load_npz(data_dir / "PommeTeamCompetition" / "smoke-PommeTeamCompetition" / "test" / "random_agent.npz")
    assert results["outcomes"].tolist() == outcomes and results["seeds"].tolist() == seeds
    assert results["rewards"].dtype == np.float32 and results["steps"].dtype == np.int64
    assert json.loads(str(results["summary"]))["wins"] == 2
    assert capsys.readouterr().out.splitlines()[-1].split() == ["random", "pair", "5", "2", "1", "2", "40.0%"]
    assert tally([1, 1, 0, -1]) == {"games": 4, "wins": 2, "ties": 1, "losses": 1, "win_rate": 0.5,
                                     "tie_rate": 0.25, "loss_rate": 0.25}


def test_the_trained_and_the_random_pair_play_the_same_games(stand_ins, data_dir, capsys):
    argv = [*SMOKE, "--data_dir", str(data_dir)]
    with pytest.raises(UserError, match="no trained controller; run controller.py first"):
        test_stage.main(argv)
    controller_stage.main([*argv, "--generations", "1"])
    trained = test_stage.main([*argv, "--rollouts", "4", "--record", "1"])
    random_stats = test_stage.main([*argv, "--rollouts", "4", "--random_agent"])
    assert trained["games"] == random_stats["games"] == 4
    folder = data_dir / "PommeTeamCompetition" / "smoke-PommeTeamCompetition" / "test"
    a, b = load_npz(folder / "results.npz"), load_npz(folder / "random_agent.npz")
    assert np.array_equal(a["seeds"], b["seeds"]) and len(set(a["seeds"].tolist())) == 4
    assert set(a["outcomes"].tolist()) <= {-1, 0, 1} and (a["steps"] <= 20).all()  # the smoke's 20-step games
    assert list((folder / "samples").glob("pair_0000.gif"))
    table = capsys.readouterr().out.splitlines()[-3:]
    assert table[0].split() == ["team", "games", "wins", "ties", "losses", "win", "rate"]
    assert table[1].startswith("random pair") and table[2].startswith("trained pair")
    assert test_stage.is_complete(resolve("test", [*argv, "--rollouts", "4"]))


# ------------------------------------------------------------------------------------- the tags

def test_the_tags_follow_table_4_12():
    pair = resolve("controller", ["--tag", "ptc/vision-ae/mdn-lstm"])
    assert (pair.lambda_, pair.mu, pair.trials, pair.target_cumulative_reward) == (64, 0.25, 16, 15)
    assert (pair.weights_type, pair.controller_inputs, pair.curriculum) == (1, "s,h,c", (50, 25))
    assert (pair.opponent, pair.self_play_interval, pair.in_dream, pair.generations) == ("self-play", 10, False, 50)
    simple = resolve("controller", ["--tag", "ptc/vision-ae/mdn-lstm-simpleagent"])
    assert (simple.opponent, simple.generations, simple.vision_from) == ("simple", 325, "ptc-vision-ae-mdn-lstm")
    assert resolve("test", ["--tag", "ptc/vision-ae/mdn-lstm"]).rollouts == 100  # thesis 4.3.1.5
    for name in ("ptc-quick/vision-ae/mdn-lstm", "ptc-quick/vision-ae/mdn-lstm-simpleagent"):
        assert name in tags.names()
    quick = resolve("controller", ["--tag", "ptc-quick/vision-ae/mdn-lstm-simpleagent"])
    assert quick.opponent == "simple" and quick.model_from == "ptc-quick-vision-ae-mdn-lstm"
    assert quick.curriculum == (300, 25) and quick.controller_inputs == "s,h,c"
    assert (pair.pair_fitness, simple.pair_fitness, quick.pair_fitness) == ("wins", "wins", "wins+survival")
    assert quick.max_episode_steps == 300 and resolve("test", ["--tag", "ptc-quick/vision-ae/mdn-lstm-simpleagent"]
                                                      ).max_episode_steps is None  # the test plays whole games


# ---------------------------------------------------------------- real files, worker processes

def write_agent_files(data_dir) -> None:
    """A small dense AE and MDN-LSTM written as the Vision's and Model's files of the smoke tag."""
    import dataclasses

    from worldmodels.core.artefacts import save_npz
    from worldmodels.core.checkpoints import module_arrays
    from worldmodels.core.settings import ModelSettings, VisionSettings
    from worldmodels.memory.mdnrnn import build_model
    from worldmodels.vision.files import build_vision, save_vision

    folder = data_dir / "PommeTeamCompetition" / "smoke-PommeTeamCompetition"
    torch.manual_seed(0)
    vision_settings = dataclasses.asdict(VisionSettings()) | {"game": "PommeTeamCompetition", "vision_type": "ae",
                                                              "z_dim": Z, "hidden_dims": [8]}
    model_settings = dataclasses.asdict(ModelSettings()) | {"game": "PommeTeamCompetition", "z_dim": Z,
                                                            "action_dim": 6, "hidden_dim": H, "mixtures": 2}
    try:
        vision = build_vision(vision_settings)
    except UserError as error:
        pytest.skip(f"the dense Vision is not built yet ({error})")
    for stage, settings in (("vision", vision_settings), ("model", model_settings)):
        (folder / stage).mkdir(parents=True)
        (folder / stage / "settings.json").write_text(json.dumps(settings))
    save_vision(folder / "vision" / "vision.npz", vision, vision_settings)
    save_npz(folder / "model" / "model.npz", module_arrays(build_model(model_settings)), model_settings)


def test_worker_processes_give_the_same_pair_as_one_process(tmp_path):
    """Through real files (a dense AE, an MDN-LSTM with one-hot actions): --cores 2 == --cores 1."""
    folders = []
    for cores in ("1", "2"):
        data_dir = tmp_path / f"cores{cores}"
        write_agent_files(data_dir)
        argv = ["--tag", "smoke/PommeTeamCompetition", "--data_dir", str(data_dir), "--cores", cores,
                "--max_episode_steps", "40"]
        folders.append(controller_stage.main([*argv, "--opponent", "simple", "--curriculum", "20,10",
                                              "--generations", "3"]))
        test_stage.main([*argv, "--rollouts", "3"])
    assert_same_arrays(load_npz(folders[0] / "controller.npz"), load_npz(folders[1] / "controller.npz"))
    a, b = (load_npz(f.parent / "test" / "results.npz") for f in folders)
    assert_same_arrays({k: v for k, v in a.items() if k != "summary"}, {k: v for k, v in b.items() if k != "summary"})


# ------------------------------------------------------------------------- the smoke tag's files

def test_the_smoke_tag_runs_every_stage_through_its_files(tmp_path):
    """Needs the dense Pommerman Vision (Tables 4.8, 4.9); skipped until vision.py builds it."""
    import model as model_stage
    import random_rollouts
    import vision

    argv = [*SMOKE, "--data_dir", str(tmp_path)]
    random_rollouts.main(argv)
    try:
        vision.main(argv)
        model_stage.main(argv)
    except UserError as error:
        if "come with the Pommerman rollouts" in str(error):
            pytest.skip(f"the Pommerman Vision or Model is not built yet ({error})")
        raise
    folder = controller_stage.main(argv)
    assert load_npz(folder / "controller.npz")["mean"].shape[0] == 2
    assert test_stage.main(argv)["games"] == test_stage.main([*argv, "--random_agent"])["games"] == 2
