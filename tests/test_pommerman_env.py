"""The Pommerman PettingZoo env, agents, renderer, frame and command line."""

from __future__ import annotations

import random
import warnings
from pathlib import Path

import numpy as np
import pytest

from envs.pommerman import (
    FRAME_LAYOUT,
    FRAME_SIZE,
    PommeTeamCompetition,
    RandomAgent,
    Result,
    SimpleAgent,
    flatten_observation,
    make_agent,
    unflatten_frame,
)
from envs.pommerman.__main__ import main as cli_main
from envs.pommerman.__main__ import play
from envs.pommerman.render import render_ansi, render_rgb

AGENTS = ["agent_0", "agent_1", "agent_2", "agent_3"]
# the original's recorded games, kept with the tests (tests/data/README.md)
TRACES = Path(__file__).resolve().parent / "data" / "pommerman" / "dev_traces.jsonl.gz"


def pettingzoo_tests():
    """PettingZoo's test functions; importing them warns about PettingZoo's own old API."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from pettingzoo.test import parallel_api_test, parallel_seed_test
    return parallel_api_test, parallel_seed_test


def random_actions(env, rng):
    return {a: rng.randrange(6) for a in env.agents}


# ---- PettingZoo ---------------------------------------------------------------------------------

def test_parallel_api():
    parallel_api_test, _ = pettingzoo_tests()
    parallel_api_test(PommeTeamCompetition(), num_cycles=1000)
    parallel_api_test(PommeTeamCompetition(max_steps=15), num_cycles=1000)  # time-outs too


def test_parallel_seed():
    _, parallel_seed_test = pettingzoo_tests()
    parallel_seed_test(lambda: PommeTeamCompetition(), num_cycles=200)


def test_same_seed_same_rollout_and_different_seeds_differ():
    def rollout(seed):
        env = PommeTeamCompetition()
        obs, _ = env.reset(seed=seed)
        rng = random.Random(7)
        boards = [obs["agent_0"]["board"].tobytes()]
        while env.agents:
            obs, *_ = env.step(random_actions(env, rng))
            boards.append(obs["agent_2"]["board"].tobytes())
        return boards, env.get_state()

    assert rollout(3) == rollout(3)
    assert rollout(3)[0][0] != rollout(4)[0][0]


def test_observations_lie_in_their_space_with_documented_dtypes():
    env = PommeTeamCompetition()
    obs, infos = env.reset(seed=1)
    rng = random.Random(1)
    for _ in range(60):
        for agent in AGENTS:
            o = obs[agent]
            assert env.observation_space(agent).contains(o), agent
            assert o["board"].dtype == np.uint8 and o["board"].shape == (11, 11)
            for key in ("bomb_blast_strength", "bomb_life", "bomb_moving_direction", "flame_life"):
                assert o[key].dtype == np.float64 and o[key].shape == (11, 11)
            assert isinstance(o["can_kick"], bool) and isinstance(o["position"], tuple)
        if not env.agents:
            obs, _ = env.reset()
            continue
        obs, *_ = env.step(random_actions(env, rng))
    assert obs["agent_0"]["game_env"] == "pommerman.envs.v0:Pomme"
    assert obs["agent_1"]["enemies"] == (10, 12, 9) and obs["agent_1"]["teammate"] == 13


def test_all_four_agents_stay_listed_until_the_end():
    env = PommeTeamCompetition()
    env.reset(seed=5)
    rng = random.Random(5)
    saw_dead_listed = False
    while env.agents:
        assert env.agents == AGENTS
        obs, rewards, terminations, truncations, infos = env.step(random_actions(env, rng))
        alive = obs["agent_0"]["alive"]
        if env.agents and len(alive) < 4:
            saw_dead_listed = True
            dead = next(a for i, a in enumerate(AGENTS) if 10 + i not in alive)
            assert rewards[dead] == 0 and not terminations[dead]
    assert saw_dead_listed
    assert all(terminations.values()) and not any(truncations.values())
    assert infos["agent_0"]["result"] in (Result.Win, Result.Tie)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({a: 0 for a in AGENTS})


def test_timeout_tie_is_a_truncation_and_a_win_a_termination():
    env = PommeTeamCompetition(max_steps=5)
    env.reset(seed=0)
    for _ in range(5):
        obs, rewards, terminations, truncations, infos = env.step({a: 0 for a in AGENTS})
    assert not env.agents
    assert all(truncations.values()) and not any(terminations.values())
    assert list(rewards.values()) == [-1] * 4 and infos["agent_3"] == {"result": Result.Tie}

    env = PommeTeamCompetition()
    env.reset(seed=0)
    state = env.get_state()
    state["agents"][1][3] = False  # agent 1 dead (and no longer drawn)
    state["board"][9][1] = 0
    state["flames"].append([1, 8, 1])  # agent 3 at (1, 9) is about to walk into a flame
    state["board"][1][8] = 4
    env.reset(options={"state": state})
    assert env.agents == AGENTS
    _, rewards, terminations, truncations, infos = env.step({**{a: 0 for a in AGENTS},
                                                             "agent_3": 3})
    assert not env.agents
    assert all(terminations.values()) and not any(truncations.values())
    assert list(rewards.values()) == [1, -1, 1, -1]
    assert infos["agent_0"] == {"result": Result.Win, "winners": [0, 2]}
    state["agents"][3][3] = False  # a decided state lists nobody
    env.set_state(state)
    assert not env.agents


@pytest.mark.parametrize("bad", [6, -1, 2.0, "up", None, True, np.int64(9)])
def test_invalid_actions_raise_naming_agent_and_value(bad):
    env = PommeTeamCompetition()
    env.reset(seed=0)
    actions = {a: 0 for a in AGENTS}
    actions["agent_2"] = bad
    with pytest.raises(ValueError, match=r"agent_2") as err:
        env.step(actions)
    assert repr(bad) in str(err.value)


def test_numpy_actions_are_accepted_and_missing_living_agents_are_not():
    env = PommeTeamCompetition()
    env.reset(seed=0)
    env.step({a: np.int64(0) for a in AGENTS})
    env.step({a: np.array(1) for a in AGENTS})
    with pytest.raises(ValueError, match="agent_3"):
        env.step({a: 0 for a in AGENTS[:3]})
    with pytest.raises(ValueError, match="agent_9"):
        env.step({**{a: 0 for a in AGENTS}, "agent_9": 0})


def test_legacy_board_generator_gives_the_original_board():
    from envs.pommerman.replay import read_traces

    trace = next(t for t in read_traces(str(TRACES)) if t["meta"]["mode"] == "game")
    env = PommeTeamCompetition(board_generator="legacy")
    env.reset(seed=trace["meta"]["python_random_seed_for_board"])
    assert env.get_state() == trace["init"]


def test_metadata_and_bad_arguments():
    assert PommeTeamCompetition.metadata["name"] == "PommeTeamCompetition-v0"
    assert "rgb_array" in PommeTeamCompetition.metadata["render_modes"]
    with pytest.raises(ValueError, match="render_mode"):
        PommeTeamCompetition(render_mode="human")
    with pytest.raises(ValueError, match="board_generator"):
        PommeTeamCompetition(board_generator="x")


# ---- agents -------------------------------------------------------------------------------------

def test_simple_team_beats_random_team():
    wins = 0
    for seed in range(20):
        sides = ["simple", "random"] * 2 if seed % 2 == 0 else ["random", "simple"] * 2
        out = play(sides, seed=seed)
        simple_team = [0, 2] if seed % 2 == 0 else [1, 3]
        wins += out["result"] == Result.Win and out["winners"] == simple_team
    assert wins >= 19, f"SimpleAgents won only {wins} of 20"


def test_agents_are_reproducible_from_their_rng():
    env = PommeTeamCompetition()
    obs, _ = env.reset(seed=2)
    a, b = SimpleAgent(random.Random(4)), SimpleAgent(random.Random(4))
    assert [a.act(obs["agent_0"]) for _ in range(5)] == [b.act(obs["agent_0"]) for _ in range(5)]
    r = RandomAgent(random.Random(0))
    assert all(0 <= r.act(obs["agent_0"]) < 6 for _ in range(50))
    assert make_agent("biased", 1).act(obs["agent_0"]) in range(6)
    with pytest.raises(ValueError, match="unknown agent"):
        make_agent("clever")


# ---- renderer -----------------------------------------------------------------------------------

def test_render_shape_dtype_and_that_it_changes():
    env = PommeTeamCompetition(render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (352, 352, 3) and first.dtype == np.uint8
    env.step({"agent_0": 5, "agent_1": 2, "agent_2": 0, "agent_3": 0})
    second = env.render()
    assert not np.array_equal(first, second)
    fogged = render_rgb(env.game, cell_size=8, fog_agent=0)
    assert fogged.shape == (88, 88, 3)
    assert not np.array_equal(fogged, render_rgb(env.game, cell_size=8))
    # Each team has its colour: agents 0 and 1 are drawn differently.
    tile = lambda img, r, c: img[r * 8:(r + 1) * 8, c * 8:(c + 1) * 8]  # noqa: E731
    plain = render_rgb(env.game, cell_size=8)
    assert not np.array_equal(tile(plain, 1, 1), tile(plain, 9, 1))
    text = render_ansi(env.game)
    assert text.splitlines()[1][1] == "0" and "step 1" in text


def test_cli_play_writes_a_gif(tmp_path, capsys):
    gif = tmp_path / "game.gif"
    assert cli_main(["play", "--agents", "simple,random,simple,random", "--seed", "1",
                     "--gif", str(gif), "--cell-size", "8"]) == 0
    out = capsys.readouterr().out
    assert ("Win" in out or "Tie" in out) and gif.stat().st_size > 0
    import imageio.v3 as iio

    frames = iio.imread(gif)
    assert frames.ndim == 4 and frames.shape[1:3] == (88, 88)


# ---- frame (thesis 4.3.1.2) ---------------------------------------------------------------------

def test_frame_layout_sums_to_375_and_round_trips():
    assert FRAME_SIZE == 375 and sum(s.stop - s.start for s in FRAME_LAYOUT.values()) == 375
    env = PommeTeamCompetition()
    obs, _ = env.reset(seed=8)
    rng = random.Random(8)
    for _ in range(30):
        if not env.agents:
            obs, _ = env.reset()
        for agent in AGENTS:
            o = obs[agent]
            frame = flatten_observation(o)
            assert frame.shape == (375,)
            back = unflatten_frame(frame)
            for key, value in back.items():
                if isinstance(value, np.ndarray):
                    np.testing.assert_array_equal(value, o[key])
                    assert value.dtype == o[key].dtype
                else:
                    assert value == o[key], key
            assert np.array_equal(flatten_observation(back), frame)
        obs, *_ = env.step(random_actions(env, rng))


def test_frame_fields_and_order():
    env = PommeTeamCompetition()
    obs, _ = env.reset(seed=0)
    frame = flatten_observation(obs["agent_1"])
    assert frame[FRAME_LAYOUT["board"]][9 * 11 + 1] == 11
    assert list(frame[363:375]) == [9, 1, 1, 2, 0, 13, 10, 12, 10, 11, 12, 13]
    with pytest.raises(ValueError, match="375"):
        unflatten_frame(np.zeros(10))


# ---- the env against the traces, and invariants under play ------------------------------------

def test_env_replays_traces_through_step():
    from envs.pommerman import observation_sha
    from envs.pommerman.replay import read_traces

    for trace in read_traces(str(TRACES))[::25]:
        env = PommeTeamCompetition()
        obs, _ = env.reset(options={"state": trace["init"]})
        assert [observation_sha(obs[a]) for a in AGENTS] == trace["init_obs_sha"]
        for t, step in enumerate(trace["steps"], 1):
            obs, rewards, terminations, truncations, infos = env.step(
                dict(zip(AGENTS, step["actions"], strict=True)))
            where = f"trace seed {trace['meta']['seed']}, step {t}"
            assert [observation_sha(obs[a]) for a in AGENTS] == step["obs_sha"], where
            assert [rewards[a] for a in AGENTS] == step["rewards"], where
            assert terminations["agent_0"] or truncations["agent_0"] or not step["done"], where
            assert (not env.agents) == step["done"], where
            assert infos["agent_0"]["result"].name == step["result"], where


def check_state_invariants(game):
    board = game.board
    cells = {}
    for a in game.agents:
        if a.alive:
            assert board[a.position] == 10 + a.agent_id
            assert a.position not in cells
            cells[a.position] = a
        assert 0 <= a.ammo <= 10 and 2 <= a.blast_strength <= 4
    bomb_cells = [b.position for b in game.bombs]
    assert len(bomb_cells) == len(set(bomb_cells)), "two bombs on one cell"
    for b in game.bombs:
        assert 1 <= b.life <= 9 and b.moving_direction in range(5)
        assert board[b.position] == 3 or b.position in cells
    for f in game.flames:
        assert board[f.position] == 4 and 0 <= f.life <= 2
    for cell in game.items:
        assert board[cell] in (2, 4), "an item hidden under something else than wood or flames"


@pytest.mark.parametrize("policy", ["random", "biased", "simple"])
def test_invariants_hold_during_play(policy):
    for seed in range(6):
        env = PommeTeamCompetition()
        obs, _ = env.reset(seed=seed)
        agents = [make_agent(policy, random.Random(seed * 10 + i)) for i in range(4)]
        while env.agents:
            check_state_invariants(env.game)
            obs, *_ = env.step({a: agents[i].act(obs[a]) if 10 + i in obs[a]["alive"] else 0
                                for i, a in enumerate(AGENTS)})
        check_state_invariants(env.game)


@pytest.mark.slow
def test_simple_team_beats_random_team_over_many_games():
    wins = 0
    for seed in range(400):
        sides = ["simple", "random"] * 2 if seed % 2 == 0 else ["random", "simple"] * 2
        out = play(sides, seed=1000 + seed)
        wins += out["result"] == Result.Win and out["winners"] == ([0, 2] if seed % 2 == 0 else [1, 3])
    # Measured: 375 of 400 (SimpleAgents sometimes blow themselves up, as in the original).
    assert wins >= 0.9 * 400, f"SimpleAgents won {wins} of 400"


def random_mid_game_state(seed: int) -> dict:
    """A dense random state: agents anywhere, kickers, rolling bombs, flames, hidden items."""
    from envs.pommerman.engine import make_board

    rng = np.random.default_rng(seed)
    board = make_board(rng)
    board[board >= 10] = 0
    free = [tuple(p) for p in np.argwhere(board == 0).tolist()]
    rng.shuffle(free)
    cells = iter(free)
    agents = [[i, *next(cells), bool(rng.random() < 0.85), int(rng.integers(0, 4)),
               int(rng.integers(2, 5)), bool(rng.random() < 0.5)] for i in range(4)]
    bombs = []
    for _ in range(int(rng.integers(0, 8))):
        r, c = next(cells)
        bombs.append([r, c, int(rng.integers(4)), int(rng.integers(1, 10)), int(rng.integers(2, 5)),
                      int(rng.integers(0, 5))])
    flames = [[*next(cells), int(rng.integers(0, 3))] for _ in range(int(rng.integers(0, 6)))]
    wood = [tuple(p) for p in np.argwhere(board == 2).tolist()]
    items = sorted([*wood[k], int(rng.integers(6, 9))] for k in rng.permutation(len(wood))[:10])
    for r, c, *_ in bombs:
        board[r, c] = 3
    for r, c, _ in flames:
        board[r, c] = 4
    for i, r, c, alive, *_ in agents:
        if alive:
            board[r, c] = 10 + i
    return {"board": board.tolist(), "agents": agents, "bombs": bombs, "flames": flames,
            "items": items, "step_count": int(rng.integers(0, 700))}


def test_random_mid_game_states_keep_the_invariants():
    """Like the traces' fuzz states, but many more: no crash, a consistent board every step."""
    from envs.pommerman.engine import Game

    for seed in range(150):
        game = Game()
        game.set_state(random_mid_game_state(seed))
        check_state_invariants(game)
        rng = random.Random(seed)
        for _ in range(30):
            if game.done():
                break
            game.step([rng.randrange(6) for _ in range(4)])
            check_state_invariants(game)
            restored = Game()
            restored.set_state(game.get_state())
            assert restored.get_state() == game.get_state()
