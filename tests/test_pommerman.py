"""The Pommerman engine: trace replay, board generation, and the rules of docs/pommerman_rules.md §4.

Scenarios are small hand-built states (``scenario``) stepped with chosen actions; positions are
(row, col); actions 0 Stop, 1 Up, 2 Down, 3 Left, 4 Right, 5 Bomb.
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from envs.pommerman.constants import BOARD_SIZE, NUM_RIGID, NUM_WOOD, Item, Result
from envs.pommerman.engine import (
    Game,
    inaccessible_passages,
    make_board,
    make_board_legacy,
    make_items,
)
from envs.pommerman.replay import first_difference, read_traces

# the original's recorded games, kept with the tests (tests/data/README.md)
TRACES = Path(__file__).resolve().parent / "data" / "pommerman" / "dev_traces.jsonl.gz"
STOP, UP, DOWN, LEFT, RIGHT, BOMB = range(6)
P, R, W, B, F = Item.Passage, Item.Rigid, Item.Wood, Item.Bomb, Item.Flames


@pytest.fixture(scope="module")
def traces():
    return read_traces(str(TRACES))


# --------------------------------------------------------------------------------------------
# Conformance with the original
# --------------------------------------------------------------------------------------------

def test_all_traces_replay_exactly(traces):
    """States, observations (full and hashed), rewards, done, result and SimpleAgent actions."""
    assert len(traces) == 624
    differences = [d for d in map(first_difference, traces) if d]
    assert not differences, f"{len(differences)} traces differ; first ones:\n" + \
        "\n".join(differences[:10])


def test_simple_agent_traces_are_covered(traces):
    simple = [t for t in traces if any(p["type"] == "simple" for p in t["meta"]["policies"])]
    assert len(simple) == 18 and sum(len(t["steps"]) for t in simple) > 1000


def test_legacy_board_generation_matches_recorded_games(traces):
    """``make_board_legacy(random.Random(s))`` is the original's board for ``random.seed(s)``."""
    games = [t for t in traces if t["meta"]["mode"] == "game"]
    assert len(games) == 24
    for t in games:
        board, items = make_board_legacy(random.Random(t["meta"]["python_random_seed_for_board"]))
        assert board.tolist() == t["init"]["board"], t["meta"]["seed"]
        assert sorted([r, c, v] for (r, c), v in items.items()) == t["init"]["items"]


def test_state_round_trip(traces):
    game = Game()
    for t in traces[::7]:
        for state in [t["init"]] + [s["state"] for s in t["steps"][:3]]:
            game.set_state(state)
            assert game.get_state() == state


# --------------------------------------------------------------------------------------------
# Board generation (§2)
# --------------------------------------------------------------------------------------------

FIXED_WOOD = [(1, i) for i in (4, 5, 6)] + [(i, 1) for i in (4, 5, 6)] + \
             [(9, i) for i in (4, 5, 6)] + [(i, 9) for i in (4, 5, 6)]
BREATHING_ROOM = [(1, 2), (1, 3), (2, 1), (3, 1), (9, 8), (9, 7), (8, 9), (7, 9), (1, 8), (1, 7),
                  (8, 1), (7, 1), (2, 9), (3, 9), (9, 2), (9, 3)]


def check_board_invariants(board: np.ndarray, items: dict) -> None:
    assert board.shape == (BOARD_SIZE, BOARD_SIZE) and board.dtype == np.uint8
    assert (board == R).sum() == NUM_RIGID and (board == W).sum() == NUM_WOOD
    agents = board.copy()
    for i, pos in enumerate([(1, 1), (9, 1), (9, 9), (1, 9)]):
        assert board[pos] == Item.Agent0 + i
        agents[pos] = 0
    # Symmetric about the main diagonal except that the transpose swaps agents 1 and 3.
    assert (agents == agents.T).all()
    assert all(board[i, i] in (P, Item.Agent0, Item.Agent2) for i in range(BOARD_SIZE))
    assert all(board[p] == W for p in FIXED_WOOD)
    assert all(board[p] == P for p in BREATHING_ROOM)
    assert inaccessible_passages(board) <= 4
    assert len(items) == 20 and all(board[p] == W for p in items)
    assert set(items.values()) <= {Item.ExtraBomb, Item.IncrRange, Item.Kick}


@pytest.mark.parametrize("seed", range(300))
def test_board_invariants(seed):
    rng = np.random.default_rng(seed)
    board = make_board(rng)
    check_board_invariants(board, make_items(board, rng))


def test_legacy_board_invariants():
    for seed in range(50):
        check_board_invariants(*make_board_legacy(random.Random(seed)))


def test_boards_are_seeded_and_varied():
    boards = [make_board(np.random.default_rng(s)).tobytes() for s in range(20)]
    assert len(set(boards)) == 20
    assert make_board(np.random.default_rng(3)).tobytes() == boards[3]
    assert inaccessible_passages(np.zeros((11, 11), np.uint8)) == 0


# --------------------------------------------------------------------------------------------
# Scenario helper
# --------------------------------------------------------------------------------------------

def scenario(cells=None, agents=None, bombs=(), flames=(), items=(), step_count=0) -> Game:
    """A game on an open board.

    cells: ``{(r, c): value}`` walls and power-ups; agents: ``{id: dict(pos=, alive=, ammo=,
    blast=, kick=)}`` overriding the defaults (corners, alive, 1 ammo, strength 2); bombs:
    ``(r, c, owner, life, strength, direction)``; flames: ``(r, c, life)``; items:
    ``(r, c, item)`` hidden under wood. Bombs, flames and agents are drawn as the engine would.
    """
    board = np.zeros((11, 11), dtype=int)
    for pos, v in (cells or {}).items():
        board[pos] = v
    corners = [(1, 1), (9, 1), (9, 9), (1, 9)]
    records = []
    for i in range(4):
        a = {"pos": corners[i], "alive": True, "ammo": 1, "blast": 2, "kick": False}
        a.update((agents or {}).get(i, {}))
        records.append([i, *a["pos"], a["alive"], a["ammo"], a["blast"], a["kick"]])
    for r, c, *_ in bombs:
        board[r, c] = B
    for r, c, _ in flames:
        board[r, c] = F
    for i, r, c, alive, *_ in records:
        if alive:
            board[r, c] = Item.Agent0 + i
    game = Game()
    game.set_state({"board": board.tolist(), "agents": records, "bombs": [list(b) for b in bombs],
                    "flames": [list(f) for f in flames], "items": sorted(list(i) for i in items),
                    "step_count": step_count})
    return game


def at(game: Game, pos) -> int:
    return game.board[pos[0] * 11 + pos[1]]


def agent_pos(game: Game, i: int):
    return divmod(game.agents[i].position, 11)


def bombs_of(game: Game):
    return [(*divmod(b.position, 11), b.life, b.moving_direction) for b in game.bombs]


def act(**moves) -> list[int]:
    """Actions for agents a0..a3, Stop by default: ``act(a0=RIGHT)``."""
    return [moves.get(f"a{i}", STOP) for i in range(4)]


# --------------------------------------------------------------------------------------------
# The rules of §4, one by one
# --------------------------------------------------------------------------------------------

def test_bomb_timeline_laid_ticks_explodes_and_flames_last_three_steps():
    game = scenario(agents={0: {"pos": (5, 5)}})
    game.step(act(a0=BOMB))
    assert game.agents[0].ammo == 0 and bombs_of(game) == [(5, 5, 9, 0)]
    assert at(game, (5, 5)) == Item.Agent0  # the agent covers its bomb
    assert game.observations()[0]["bomb_life"][5, 5] == 9
    game.step(act(a0=LEFT))
    game.step(act(a0=UP))  # to (4, 4), off the cross
    for _ in range(6):
        game.step(act())
    assert bombs_of(game) == [(5, 5, 1, 0)]
    game.step(act())  # the 9th step after laying: it explodes
    assert game.bombs == [] and game.agents[0].ammo == 1
    cross = {(5, 5), (4, 5), (6, 5), (5, 4), (5, 6)}  # strength 2 reaches one cell
    assert {divmod(f.position, 11) for f in game.flames} == cross
    assert game.agents[0].alive
    for expected_life in (2, 1):
        game.step(act())
        assert all(at(game, p) == F for p in cross)
        assert game.observations()[0]["flame_life"][5, 5] == expected_life
    game.step(act())
    assert game.flames == [] and all(at(game, p) == P for p in cross)


def test_second_bomb_on_the_same_cell_costs_nothing():
    game = scenario(agents={0: {"pos": (5, 5), "ammo": 2}})
    game.step(act(a0=BOMB))
    game.step(act(a0=BOMB))
    assert len(game.bombs) == 1 and game.agents[0].ammo == 1


def test_walls_block_moves_and_the_edge_too():
    game = scenario(cells={(1, 2): R, (2, 1): W}, agents={1: {"pos": (10, 0)}})
    game.step(act(a0=RIGHT, a1=DOWN))
    assert agent_pos(game, 0) == (1, 1) and agent_pos(game, 1) == (10, 0)
    game.step(act(a0=DOWN, a1=LEFT))
    assert agent_pos(game, 0) == (1, 1) and agent_pos(game, 1) == (10, 0)


def test_two_agents_into_one_cell_both_bounce():
    game = scenario(agents={0: {"pos": (5, 4)}, 1: {"pos": (5, 6)}})
    game.step(act(a0=RIGHT, a1=LEFT))
    assert agent_pos(game, 0) == (5, 4) and agent_pos(game, 1) == (5, 6)
    assert at(game, (5, 5)) == P


def test_agents_cannot_swap_cells():
    game = scenario(agents={0: {"pos": (5, 4)}, 1: {"pos": (5, 5)}})
    game.step(act(a0=RIGHT, a1=LEFT))
    assert agent_pos(game, 0) == (5, 4) and agent_pos(game, 1) == (5, 5)


def test_a_train_moves_and_a_blocked_train_stops_everyone():
    game = scenario(agents={0: {"pos": (5, 3)}, 1: {"pos": (5, 4)}})
    game.step(act(a0=RIGHT, a1=RIGHT))
    assert agent_pos(game, 0) == (5, 4) and agent_pos(game, 1) == (5, 5)
    game = scenario(cells={(5, 5): R}, agents={0: {"pos": (5, 3)}, 1: {"pos": (5, 4)}})
    game.step(act(a0=RIGHT, a1=RIGHT))
    assert agent_pos(game, 0) == (5, 3) and agent_pos(game, 1) == (5, 4)


def test_agent_without_kick_bounces_off_a_bomb():
    game = scenario(agents={0: {"pos": (5, 4)}}, bombs=[(5, 5, 1, 5, 2, 0)])
    game.step(act(a0=RIGHT))
    assert agent_pos(game, 0) == (5, 4) and bombs_of(game) == [(5, 5, 4, 0)]
    assert at(game, (5, 5)) == B


def test_kick_moves_the_bomb_in_the_same_step_and_it_rolls_until_a_wall():
    game = scenario(cells={(5, 9): R}, agents={0: {"pos": (5, 4), "kick": True}},
                    bombs=[(5, 5, 1, 9, 2, 0)])
    game.step(act(a0=RIGHT))
    assert agent_pos(game, 0) == (5, 5)
    assert bombs_of(game) == [(5, 6, 8, RIGHT)]
    game.step(act())
    game.step(act())
    assert bombs_of(game) == [(5, 8, 6, RIGHT)]
    game.step(act())  # the rigid wall at (5, 9) stops it, unexploded
    assert bombs_of(game) == [(5, 8, 5, 0)]


def test_rolling_bomb_stops_in_front_of_a_standing_agent_and_a_power_up():
    game = scenario(agents={0: {"pos": (5, 7)}}, bombs=[(5, 5, 1, 9, 2, RIGHT)])
    game.step(act())
    game.step(act())
    assert bombs_of(game) == [(5, 6, 7, 0)] and agent_pos(game, 0) == (5, 7)
    game = scenario(cells={(5, 7): Item.Kick}, bombs=[(5, 5, 1, 9, 2, RIGHT)])
    game.step(act())
    game.step(act())
    assert bombs_of(game) == [(5, 6, 7, 0)] and at(game, (5, 7)) == Item.Kick


def test_a_bomb_crossing_an_agent_bounces_and_the_agent_keeps_its_move():
    """Quirk 5: the agent then meets the bomb in kick resolution (no kick: both stay)."""
    game = scenario(agents={0: {"pos": (5, 6), "kick": True}}, bombs=[(5, 5, 1, 9, 2, RIGHT)])
    game.step(act(a0=LEFT))  # kicked back the way the agent walks
    assert agent_pos(game, 0) == (5, 5) and bombs_of(game) == [(5, 4, 8, LEFT)]


def test_diagonal_kick_jump():
    """Quirk 3: a bomb rolling into d, kicked from a perpendicular side, jumps to d + dir."""
    game = scenario(agents={0: {"pos": (4, 6), "kick": True}}, bombs=[(5, 5, 1, 9, 2, RIGHT)])
    game.step(act(a0=DOWN))  # the agent enters (5, 6) as the bomb rolls into it
    assert agent_pos(game, 0) == (5, 6)
    assert bombs_of(game) == [(6, 6, 8, DOWN)]


def test_chain_explosion_returns_ammo_to_every_owner():
    game = scenario(agents={0: {"pos": (1, 1), "ammo": 0}, 1: {"pos": (9, 1), "ammo": 0}},
                    bombs=[(5, 5, 0, 1, 2, 0), (5, 6, 1, 7, 3, 0)])
    game.step(act())
    assert game.bombs == []
    assert game.agents[0].ammo == 1 and game.agents[1].ammo == 1
    flames = {divmod(f.position, 11) for f in game.flames}
    assert {(5, 8), (3, 6), (7, 6), (5, 4)} <= flames  # the second bomb's strength-3 cross
    assert (5, 3) not in flames


def test_blasts_stop_at_rigid_and_after_wood_and_destroyed_wood_blocks_the_chain():
    """Quirk 6: wood destroyed this step still stops another bomb's blast in the same chain."""
    game = scenario(cells={(5, 6): W, (5, 3): R},
                    bombs=[(5, 5, 0, 1, 4, 0), (5, 8, 1, 1, 4, 0)])
    game.step(act())
    flames = {divmod(f.position, 11) for f in game.flames}
    assert (5, 6) in flames and (5, 7) in flames  # wood and the second bomb's reach
    assert (5, 3) not in flames and (5, 4) in flames
    assert at(game, (5, 6)) == F
    # A chained bomb's blast stops at wood that an earlier bomb destroyed in the same step.
    game = scenario(cells={(5, 7): W}, bombs=[(5, 5, 0, 1, 3, 0), (5, 6, 1, 9, 4, 0)])
    game.step(act())
    flames = {divmod(f.position, 11) for f in game.flames}
    assert game.bombs == [] and (5, 7) in flames and (5, 8) not in flames


def test_bomb_on_flame_explodes_at_once():
    game = scenario(agents={0: {"pos": (5, 3), "kick": True}}, bombs=[(5, 4, 1, 9, 2, 0)],
                    flames=[(5, 5, 1)])
    game.step(act(a0=RIGHT))  # kicked onto the flame
    assert game.bombs == [] and game.agents[1].ammo == 2
    assert not game.agents[0].alive  # the blast covers the kicker's new cell


def test_power_up_pick_up_and_caps():
    game = scenario(cells={(1, 2): Item.ExtraBomb, (2, 1): Item.IncrRange, (9, 2): Item.Kick,
                           (1, 8): Item.IncrRange},
                    agents={3: {"blast": 4}})
    game.step(act(a0=RIGHT, a1=RIGHT, a3=LEFT))
    assert game.agents[0].ammo == 2
    assert game.agents[1].can_kick
    assert game.agents[3].blast_strength == 4  # capped at 4 in this config (quirk 1)
    assert at(game, (1, 2)) == Item.Agent0
    game.step(act(a0=LEFT))  # the power-up is gone once the agent leaves
    assert at(game, (1, 2)) == P
    game = scenario(cells={(1, 2): Item.IncrRange})
    game.step(act(a0=RIGHT))
    assert game.agents[0].blast_strength == 3
    game = scenario(cells={(1, 2): Item.ExtraBomb}, agents={0: {"ammo": 10}})
    game.step(act(a0=RIGHT))
    assert game.agents[0].ammo == 10


def test_flames_expire_and_reveal_the_item_under_the_wood():
    game = scenario(cells={(5, 6): W}, items=[(5, 6, Item.Kick)], bombs=[(5, 5, 0, 1, 2, 0)])
    game.step(act())
    assert at(game, (5, 6)) == F and game.items == {5 * 11 + 6: Item.Kick}
    game.step(act())
    game.step(act())
    assert at(game, (5, 6)) == F
    game.step(act())
    assert at(game, (5, 6)) == Item.Kick and game.items == {}


def test_overlapping_flames_lose_the_power_up():
    """Quirk 2: the first expiring flame reveals the item, the second wipes it."""
    game = scenario(cells={(5, 6): F}, items=[(5, 6, Item.ExtraBomb)],
                    flames=[(5, 6, 0), (5, 6, 2)])
    game.step(act())
    assert game.items == {} and at(game, (5, 6)) == F
    for _ in range(3):
        game.step(act())
    assert at(game, (5, 6)) == P


def test_blasts_destroy_revealed_power_ups():
    game = scenario(cells={(5, 6): Item.IncrRange}, bombs=[(5, 5, 0, 1, 2, 0)])
    for _ in range(4):
        game.step(act())
    assert at(game, (5, 6)) == P


def test_walking_into_flames_kills_but_an_expiring_flame_is_safe():
    game = scenario(agents={0: {"pos": (5, 4)}, 1: {"pos": (7, 4)}},
                    flames=[(5, 5, 1), (7, 5, 0)])
    game.step(act(a0=RIGHT, a1=RIGHT))
    assert not game.agents[0].alive and game.agents[1].alive
    assert agent_pos(game, 0) == (5, 5)  # a dead agent keeps its last cell
    assert at(game, (5, 5)) == F and at(game, (7, 5)) == Item.Agent1


def test_dead_agents_are_ignored_but_ammo_returns_to_them():
    game = scenario(agents={1: {"alive": False, "ammo": 0, "pos": (3, 3)}},
                    bombs=[(6, 6, 1, 1, 2, 0)])
    game.step(act(a1=BOMB))
    assert game.agents[1].ammo == 1 and not game.agents[1].alive
    assert at(game, (3, 3)) == P


# --------------------------------------------------------------------------------------------
# Outcome (§6)
# --------------------------------------------------------------------------------------------

def test_team_win_tie_and_timeout():
    game = scenario(agents={1: {"alive": False}, 3: {"alive": False}})
    assert game.done() and game.rewards() == [1, -1, 1, -1]
    assert game.info() == {"result": Result.Win, "winners": [0, 2]}
    game = scenario(agents={0: {"alive": False}, 1: {"alive": False}, 2: {"alive": False}})
    assert game.done() and game.rewards() == [-1, 1, -1, 1]
    game = scenario(agents={i: {"alive": False} for i in range(4)})
    assert game.done() and game.rewards() == [-1] * 4 and game.info() == {"result": Result.Tie}
    game = scenario(step_count=799)
    game.step(act())
    assert game.done() and game.rewards() == [-1] * 4
    game = scenario(agents={1: {"alive": False}}, step_count=10)
    assert not game.done() and game.rewards() == [0] * 4
    assert game.info() == {"result": Result.Incomplete}


def test_engine_rejects_invalid_actions_before_changing_anything():
    game = scenario(flames=[(5, 5, 0)], agents={0: {"pos": (5, 4)}})
    before = game.get_state()
    with pytest.raises(ValueError, match="invalid action 6 for agent 0"):
        game.step([6, 0, 0, 0])
    assert game.get_state() == before
    game.step([RIGHT, 0, 0, 0])  # and it still steps afterwards
    assert agent_pos(game, 0) == (5, 5)


@pytest.mark.slow
def test_board_invariants_many_seeds():
    for seed in range(300, 3300):
        rng = np.random.default_rng(seed)
        board = make_board(rng)
        check_board_invariants(board, make_items(board, rng))
