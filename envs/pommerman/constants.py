"""Constants and enums of Pommerman ``PommeTeamCompetition-v0`` (docs/pommerman_rules.md §1).

Positions are ``(row, col)``. Inside the engine a cell is the flat index ``row * 11 + col``.
"""

from __future__ import annotations

from enum import IntEnum

BOARD_SIZE = 11
NUM_CELLS = BOARD_SIZE * BOARD_SIZE
NUM_RIGID = 36
NUM_WOOD = 36
NUM_ITEMS = 20
MAX_STEPS = 800
AGENT_VIEW_SIZE = 4
DEFAULT_BLAST_STRENGTH = 2
DEFAULT_BOMB_LIFE = 9
# A bomb is created with life 10 and ticked in the step that lays it (observers first see 9).
BOMB_LIFE_AT_CREATION = DEFAULT_BOMB_LIFE + 1
FLAME_LIFE = 2
MAX_AMMO = 10
# `Pomme.step` passes `max_blast_strength = agent_view_size or 10`: 4 in this config (quirk 1).
MAX_BLAST_STRENGTH = AGENT_VIEW_SIZE
NUM_AGENTS = 4
START_POSITIONS = ((1, 1), (9, 1), (9, 9), (1, 9))
GAME_TYPE_TEAM = 2
GAME_ENV = "pommerman.envs.v0:Pomme"


class Item(IntEnum):
    """Values of board cells."""

    Passage = 0
    Rigid = 1
    Wood = 2
    Bomb = 3
    Flames = 4
    Fog = 5
    ExtraBomb = 6
    IncrRange = 7
    Kick = 8
    AgentDummy = 9
    Agent0 = 10
    Agent1 = 11
    Agent2 = 12
    Agent3 = 13


class Action(IntEnum):
    """Agent actions. Down is 2 and Left is 3 (the README has them swapped)."""

    Stop = 0
    Up = 1
    Down = 2
    Left = 3
    Right = 4
    Bomb = 5


class GameType(IntEnum):
    FFA = 1
    Team = 2
    TeamRadio = 3
    OneVsOne = 4


class Result(IntEnum):
    Win = 0
    Loss = 1
    Tie = 2
    Incomplete = 3


NUM_ACTIONS = len(Action)
POWER_UPS = (Item.ExtraBomb, Item.IncrRange, Item.Kick)
# (drow, dcol) of the actions; Stop and Bomb do not move.
DELTAS = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1), (0, 0))


def teammate_of(agent_id: int) -> int:
    """Board value of the teammate: teams are {0, 2} and {1, 3}."""
    return int(Item.Agent0) + (agent_id + 2) % 4


def enemies_of(agent_id: int) -> list[int]:
    """Board values of the two enemies in increasing id, then AgentDummy (docs/pommerman_rules.md §1)."""
    enemies = [int(Item.Agent0) + i for i in range(NUM_AGENTS) if i % 2 != agent_id % 2]
    return enemies + [int(Item.AgentDummy)]
