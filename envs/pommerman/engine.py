"""The forward model of ``PommeTeamCompetition-v0``: board generation, one step, observations.

Written from the rules in ``docs/pommerman_rules.md`` (section numbers below refer to it), not
from the original code. Quirks of the original are reproduced on purpose (§7).

The state lives in plain Python lists for speed: the board is a flat list of 121 cell values,
a cell is the flat index ``row * 11 + col``, and the step walks only the few agents, bombs and
flames there are. ``get_state``/``set_state`` speak the traces' STATE format (docs/traces.md).
"""

from __future__ import annotations

import hashlib
import json
import random
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .constants import (
    AGENT_VIEW_SIZE,
    BOARD_SIZE,
    BOMB_LIFE_AT_CREATION,
    DEFAULT_BLAST_STRENGTH,
    FLAME_LIFE,
    GAME_ENV,
    GAME_TYPE_TEAM,
    MAX_AMMO,
    MAX_BLAST_STRENGTH,
    MAX_STEPS,
    NUM_AGENTS,
    NUM_CELLS,
    NUM_ITEMS,
    NUM_RIGID,
    NUM_WOOD,
    START_POSITIONS,
    Item,
    Result,
    enemies_of,
    teammate_of,
)

N = BOARD_SIZE
PASSAGE, RIGID, WOOD, BOMB, FLAMES, FOG = 0, 1, 2, 3, 4, 5
EXTRA_BOMB, INCR_RANGE, KICK = 6, 7, 8
ACTION_BOMB = 5


def _neighbour_table() -> list[list[int]]:
    """``NEXT[action][cell]``: the cell one step away, or -1 off the board (Stop/Bomb: -1)."""
    deltas = {1: (-1, 0), 2: (1, 0), 3: (0, -1), 4: (0, 1)}
    table = [[-1] * NUM_CELLS for _ in range(6)]
    for action, (dr, dc) in deltas.items():
        for cell in range(NUM_CELLS):
            r, c = divmod(cell, N)
            if 0 <= r + dr < N and 0 <= c + dc < N:
                table[action][cell] = (r + dr) * N + c + dc
    return table


NEXT = _neighbour_table()
# Cells a rolling or kicked bomb cannot enter: walls and power-ups (§4 phase 3 and 6).
BLOCKS_BOMB = [v in (RIGID, WOOD, EXTRA_BOMB, INCR_RANGE, KICK) for v in range(14)]
# VIEW[cell]: (11, 11) bool mask of the Chebyshev-radius-4 window around the cell (§5).
_rows, _cols = np.indices((N, N))
VIEW = [
    (np.abs(_rows - r) <= AGENT_VIEW_SIZE) & (np.abs(_cols - c) <= AGENT_VIEW_SIZE)
    for r in range(N)
    for c in range(N)
]
VIEW_STACK = np.stack(VIEW)  # (121, 11, 11)
for _mask in VIEW + [VIEW_STACK]:
    _mask.flags.writeable = False
POSITION = [divmod(cell, N) for cell in range(NUM_CELLS)]
AGENT_VALUE = [int(Item.Agent0) + i for i in range(NUM_AGENTS)]
TEAMMATE = [teammate_of(i) for i in range(NUM_AGENTS)]
ENEMIES = [tuple(enemies_of(i)) for i in range(NUM_AGENTS)]


def in_view(a: int, b: int) -> bool:
    """Whether cell ``b`` is within the view window of an observer at cell ``a``."""
    ar, ac = divmod(a, N)
    br, bc = divmod(b, N)
    return abs(ar - br) <= AGENT_VIEW_SIZE and abs(ac - bc) <= AGENT_VIEW_SIZE


class Agent:
    """One bomber. ``position`` is a flat cell; a dead agent keeps its last one."""

    __slots__ = ("agent_id", "position", "alive", "ammo", "blast_strength", "can_kick")

    def __init__(self, agent_id, position, alive=True, ammo=1, blast_strength=DEFAULT_BLAST_STRENGTH,
                 can_kick=False):
        self.agent_id = agent_id
        self.position = position
        self.alive = alive
        self.ammo = ammo
        self.blast_strength = blast_strength
        self.can_kick = can_kick


class Bomb:
    """A bomb; ``moving_direction`` is 0 when still, else the action value 1..4."""

    __slots__ = ("owner", "position", "life", "blast_strength", "moving_direction")

    def __init__(self, owner, position, life, blast_strength, moving_direction=0):
        self.owner = owner
        self.position = position
        self.life = life
        self.blast_strength = blast_strength
        self.moving_direction = moving_direction


class Flame:
    """A flame; ``life`` counts down 2, 1, 0 and the flame goes in the next phase 1."""

    __slots__ = ("position", "life")

    def __init__(self, position, life=FLAME_LIFE):
        self.position = position
        self.life = life


# --------------------------------------------------------------------------------------------
# Board generation (§2)
# --------------------------------------------------------------------------------------------

def _breathing_room() -> list[tuple[int, int]]:
    cells = []
    for i in (2, 3):
        cells += [(1, i), (i, 1), (N - 2, N - 1 - i), (N - 1 - i, N - 2),
                  (1, N - 1 - i), (N - 1 - i, 1), (i, N - 2), (N - 2, i)]
    return cells


def _fixed_wood() -> list[tuple[int, int]]:
    cells = []
    for i in range(4, N - 4):
        cells += [(1, i), (N - 1 - i, 1), (N - 2, N - 1 - i), (N - 1 - i, N - 2)]
    return cells


def _make_board_once(pick: Callable[[Any], tuple[int, int]], ordered: bool) -> np.ndarray:
    """One draw of ``make``: agents, breathing room, fixed wood, then symmetric wall pairs.

    ``pick(candidates)`` chooses one candidate cell; it is where the two generators differ.
    ``ordered`` keeps the candidates in a row-major list; otherwise they are a set built as the
    original builds it (from a row-major list), whose iteration order the legacy generator
    depends on.
    """
    board = [[PASSAGE] * N for _ in range(N)]
    cells = [(x, y) for x in range(N) for y in range(N) if x != y]
    candidates = cells if ordered else set(cells)
    for agent_id, (r, c) in enumerate(START_POSITIONS):
        board[r][c] = Item.Agent0 + agent_id
        if (r, c) in candidates:
            candidates.remove((r, c))
    for pos in _breathing_room():
        candidates.remove(pos)
    num_wood = NUM_WOOD
    for r, c in _fixed_wood():
        board[r][c] = WOOD
        candidates.remove((r, c))
        num_wood -= 1
    for value, count in ((RIGID, NUM_RIGID), (WOOD, num_wood)):
        while count > 0:
            x, y = pick(candidates)
            candidates.remove((x, y))
            candidates.remove((y, x))
            board[x][y] = board[y][x] = value
            count -= 2
    return np.array(board, dtype=np.uint8)


def inaccessible_passages(board: np.ndarray) -> int:
    """Passage cells that a flood fill from agent 2's corner through non-Rigid cells misses."""
    b = np.asarray(board).ravel().tolist()
    start = (N - 2) * N + N - 2
    seen = bytearray(NUM_CELLS)
    seen[start] = 1
    stack = [start]
    while stack:
        cell = stack.pop()
        for action in (1, 2, 3, 4):
            t = NEXT[action][cell]
            if t >= 0 and not seen[t] and b[t] != RIGID:
                seen[t] = 1
                stack.append(t)
    return sum(1 for cell in range(NUM_CELLS) if b[cell] == PASSAGE and not seen[cell])


def _make_board(pick, ordered: bool) -> np.ndarray:
    board = _make_board_once(pick, ordered)
    while inaccessible_passages(board) > 4:  # the original regenerates until reachable
        board = _make_board_once(pick, ordered)
    return board


def make_board(rng: np.random.Generator) -> np.ndarray:
    """A fresh (11, 11) uint8 board drawn from a numpy Generator.

    Same procedure and invariants as the original (§2); the candidate cell is drawn uniformly
    from the candidates in row-major order instead of in CPython's set order.
    """
    return _make_board(lambda cands: cands[int(rng.integers(len(cands)))], ordered=True)


def make_items(board: np.ndarray, rng: np.random.Generator, num_items: int = NUM_ITEMS) -> dict:
    """``{(row, col): item}``: power-ups hidden under distinct wood cells, item uniform in 6..8.

    As the original, cells are drawn uniformly until ``num_items`` distinct wood cells are hit;
    the draws come in batches for speed.
    """
    rows, cols = np.nonzero(np.asarray(board) == WOOD)
    wood = set(zip(rows.tolist(), cols.tolist(), strict=True))
    if len(wood) < num_items:
        raise ValueError(f"only {len(wood)} wood cells for {num_items} items")
    items: dict[tuple[int, int], int] = {}
    while len(items) < num_items:
        for cell, kind in zip(rng.integers(NUM_CELLS, size=64).tolist(),
                              rng.integers(3, size=64).tolist(), strict=True):
            pos = divmod(cell, N)
            if pos in wood and pos not in items:
                items[pos] = EXTRA_BOMB + kind
                if len(items) == num_items:
                    break
    return items


def make_board_legacy(rng: random.Random) -> tuple[np.ndarray, dict]:
    """Board and items as the original draws them from Python's ``random`` (Python ≤ 3.10).

    ``random.sample(set, 1)`` was ``tuple(set)[randbelow(n)]``, which is what ``pick`` does, so
    ``make_board_legacy(random.Random(seed))`` gives the original's board for
    ``random.seed(seed)`` (the traces' ``python_random_seed_for_board``).
    """
    board = _make_board(lambda cands: tuple(cands)[rng._randbelow(len(cands))], ordered=False)
    items: dict[tuple[int, int], int] = {}
    while len(items) < NUM_ITEMS:
        r, c = rng.randint(0, N - 1), rng.randint(0, N - 1)
        if board[r, c] != WOOD or (r, c) in items:
            continue
        items[(r, c)] = rng.choice([EXTRA_BOMB, INCR_RANGE, KICK])
    return board, items


# --------------------------------------------------------------------------------------------
# The game
# --------------------------------------------------------------------------------------------

class Game:
    """State and forward model of one Pommerman team game.

    Attributes mirror the original: ``board`` (flat list of 121 values), ``agents`` (4, by id,
    kept after death), ``bombs`` and ``flames`` (ordered lists), ``items`` (``{cell: item}``
    hidden under wood or under the flames that destroyed it) and ``step_count``.
    """

    def __init__(self, max_steps: int = MAX_STEPS, max_blast_strength: int = MAX_BLAST_STRENGTH):
        self.max_steps = max_steps
        self.max_blast_strength = max_blast_strength
        self.board: list[int] = [PASSAGE] * NUM_CELLS
        self.agents = [Agent(i, r * N + c) for i, (r, c) in enumerate(START_POSITIONS)]
        self.bombs: list[Bomb] = []
        self.flames: list[Flame] = []
        self.items: dict[int, int] = {}
        self.step_count = 0

    # ---- reset and state ------------------------------------------------------------------

    def reset(self, board: np.ndarray, items: dict) -> None:
        """Start a game on ``board`` with hidden ``items`` (docs/pommerman_rules.md §2, reset)."""
        self.board = [int(v) for v in np.asarray(board).ravel()]
        self.items = {r * N + c: int(v) for (r, c), v in items.items()}
        self.agents = [Agent(i, r * N + c) for i, (r, c) in enumerate(START_POSITIONS)]
        self.bombs, self.flames, self.step_count = [], [], 0

    def get_state(self) -> dict:
        """The state in the traces' STATE format (plain ints and lists)."""
        return {
            "board": [self.board[r * N:(r + 1) * N] for r in range(N)],
            "agents": [[a.agent_id, *divmod(a.position, N), a.alive, a.ammo, a.blast_strength,
                        a.can_kick] for a in self.agents],
            "bombs": [[*divmod(b.position, N), b.owner, b.life, b.blast_strength,
                       b.moving_direction] for b in self.bombs],
            "flames": [[*divmod(f.position, N), f.life] for f in self.flames],
            "items": sorted([*divmod(p, N), v] for p, v in self.items.items()),
            "step_count": self.step_count,
        }

    def set_state(self, state: dict) -> None:
        """Restore a STATE dict (as recorded in the traces, or from ``get_state``)."""
        board = [int(v) for row in state["board"] for v in row]
        if len(board) != NUM_CELLS:
            raise ValueError(f"board must be {N}x{N}, got {len(board)} cells")
        self.board = board
        self.agents = [Agent(int(i), int(r) * N + int(c), bool(alive), int(ammo), int(strength),
                             bool(kick))
                       for i, r, c, alive, ammo, strength, kick in state["agents"]]
        if [a.agent_id for a in self.agents] != list(range(NUM_AGENTS)):
            raise ValueError("agents must be listed by id 0..3")
        self.bombs = [Bomb(int(o), int(r) * N + int(c), int(life), int(s), int(d or 0))
                      for r, c, o, life, s, d in state["bombs"]]
        self.flames = [Flame(int(r) * N + int(c), int(life)) for r, c, life in state["flames"]]
        self.items = {int(r) * N + int(c): int(v) for r, c, v in state["items"]}
        self.step_count = int(state["step_count"])

    # ---- the forward model (§4) ------------------------------------------------------------

    def step(self, actions: Sequence[int]) -> None:
        """Advance one step with one action per agent (dead agents' actions are ignored).

        The phases of docs/pommerman_rules.md §4, in order. ``cur``/``des`` are the living
        agents' current and desired cells, ``bcur``/``bdes`` the bombs'; ``occA``/``occB`` count
        desired cells.
        """
        alive = [a for a in self.agents if a.alive]
        acts = [int(actions[a.agent_id]) for a in alive]
        for a, act in zip(alive, acts, strict=True):  # before anything changes
            if not 0 <= act <= ACTION_BOMB:
                raise ValueError(f"invalid action {act!r} for agent {a.agent_id}: expected 0..5")
        B = self.board
        self.flames = _tick_flames(B, self.flames, self.items)  # phase 1
        cur = [a.position for a in alive]
        des = _agent_intents(B, alive, acts, self.bombs)  # phase 2 (lays bombs)
        bombs = self.bombs
        bcur = [b.position for b in bombs]
        bdes = _bomb_intents(B, bombs)  # phase 3
        _block_crossings(cur, des, bcur, bdes)  # phase 4
        occA = [0] * NUM_CELLS
        occB = [0] * NUM_CELLS
        for d in des:
            occA[d] += 1
        for d in bdes:
            occB[d] += 1
        _occupancy_fixpoint(cur, des, bcur, bdes, occA, occB)  # phase 5
        kicked, kicker, queued = _kicks(B, alive, acts, cur, des, bombs, bcur, bdes, occA, occB)
        if queued:  # phase 7
            _kick_fixpoint(cur, des, bcur, bdes, occA, occB, kicked, kicker)
        self._move(B, alive, cur, des, bombs, bcur, bdes, kicked)  # phase 8
        marked = self._explode(B)  # phase 9
        self._redraw(B, alive, marked)  # phase 10
        self.step_count += 1

    def _move(self, B, alive, cur, des, bombs, bcur, bdes, kicked) -> None:
        """Phase 8. A bomb that did not move stops rolling, unless just kicked (a boomerang
        kick leaves it in place, now moving). Only a moving agent picks up a power-up."""
        for j, b in enumerate(bombs):
            if bdes[j] == bcur[j] and j not in kicked:
                b.moving_direction = 0
            else:
                b.position = bdes[j]
        for k, a in enumerate(alive):
            d = des[k]
            if d != cur[k]:
                a.position = d
                v = B[d]
                if v == EXTRA_BOMB:
                    a.ammo = min(a.ammo + 1, MAX_AMMO)
                elif v == INCR_RANGE:
                    a.blast_strength = min(a.blast_strength + 1, self.max_blast_strength)
                elif v == KICK:
                    a.can_kick = True

    def _explode(self, B) -> bytearray | None:
        """Phase 9: bombs tick; one on a flame (B as redrawn in phase 1) goes off too; chains.

        Returns the cells the blasts reach (None if nothing exploded). The chain reads the
        stale B, so wood destroyed in this step still stops other blasts (quirk 6).
        """
        exploding = False
        for b in self.bombs:
            b.life -= 1
            if b.life == 0:
                exploding = True
            elif B[b.position] == FLAMES:
                b.life = 0
                exploding = True
        if not exploding:
            return None
        marked = bytearray(NUM_CELLS)
        bombs = self.bombs
        while exploding:
            exploding = False
            remaining = []
            for b in bombs:
                if b.life != 0:
                    remaining.append(b)
                    continue
                owner = self.agents[b.owner]  # ammo returns even to a dead owner (quirk 8)
                owner.ammo = min(owner.ammo + 1, MAX_AMMO)
                _mark_blast(B, marked, b.position, b.blast_strength)
            bombs = remaining
            for b in bombs:
                if marked[b.position]:
                    b.life = 0
                    exploding = True
        self.bombs = bombs
        return marked

    def _redraw(self, B, alive, marked) -> None:
        """Phase 10: bombs, then the new flames (row-major), then deaths and living agents."""
        for b in self.bombs:
            B[b.position] = BOMB
        flames = self.flames
        if marked is not None:
            flames.extend(Flame(cell) for cell in range(NUM_CELLS) if marked[cell])
        for f in flames:
            B[f.position] = FLAMES
        for a in alive:
            if B[a.position] == FLAMES:
                a.alive = False
            else:
                B[a.position] = AGENT_VALUE[a.agent_id]

    # ---- outcome (§6) ----------------------------------------------------------------------

    def alive_ids(self) -> list[int]:
        return [a.agent_id for a in self.agents if a.alive]

    def team_won(self) -> int | None:
        """0 if team {0, 2} has won, 1 if team {1, 3} has, else None."""
        alive = self.alive_ids()
        if alive in ([0, 2], [0], [2]):
            return 0
        if alive in ([1, 3], [1], [3]):
            return 1
        return None

    def done(self) -> bool:
        alive = self.alive_ids()
        return (self.step_count >= self.max_steps or len(alive) <= 1
                or alive == [0, 2] or alive == [1, 3])

    def rewards(self) -> list[int]:
        team = self.team_won()
        if team == 0:
            return [1, -1, 1, -1]
        if team == 1:
            return [-1, 1, -1, 1]
        if self.step_count >= self.max_steps or not self.alive_ids():
            return [-1] * NUM_AGENTS
        return [0] * NUM_AGENTS

    def info(self) -> dict:
        """``{'result': Result, 'winners': [...]}`` as the original's info."""
        if not self.done():
            return {"result": Result.Incomplete}
        team = self.team_won()
        if team is None:
            return {"result": Result.Tie}
        return {"result": Result.Win, "winners": [team, team + 2]}

    # ---- observations (§5) -----------------------------------------------------------------

    def observations(self) -> list[dict]:
        """The four agents' observations (dead agents included), as numpy arrays (§5).

        Built for all four at once: one fogged board stack and one stack of the four maps,
        each agent's arrays being views into them.
        """
        board = np.array(self.board, dtype=np.uint8).reshape(N, N)
        cells = [a.position for a in self.agents]
        views = VIEW_STACK[cells]  # (4, 11, 11) bool
        boards = np.where(views, board, np.uint8(FOG))
        if self.bombs or self.flames:
            maps = np.zeros((4, N, N))  # strength, life, moving direction, flame life
            for b in self.bombs:
                r, c = divmod(b.position, N)
                maps[0, r, c] = b.blast_strength
                maps[1, r, c] = b.life
                maps[2, r, c] = b.moving_direction
            for f in self.flames:  # the last flame in list order wins its cell
                r, c = divmod(f.position, N)
                maps[3, r, c] = f.life + 1
            seen = maps[None] * views[:, None]  # (4 observers, 4 maps, 11, 11)
        else:
            seen = np.zeros((4, 4, N, N))
        alive = tuple(AGENT_VALUE[a.agent_id] for a in self.agents if a.alive)
        step_count = self.step_count
        observations = []
        for i, a in enumerate(self.agents):
            m = seen[i]
            observations.append({
                "board": boards[i],
                "bomb_blast_strength": m[0],
                "bomb_life": m[1],
                "bomb_moving_direction": m[2],
                "flame_life": m[3],
                "position": POSITION[cells[i]],
                "ammo": a.ammo,
                "blast_strength": a.blast_strength,
                "can_kick": a.can_kick,
                "teammate": TEAMMATE[i],
                "enemies": ENEMIES[i],
                "alive": alive,
                "step_count": step_count,
                "game_type": GAME_TYPE_TEAM,
                "game_env": GAME_ENV,
            })
        return observations


# --------------------------------------------------------------------------------------------
# The phases of a step (§4), as functions of plain lists
# --------------------------------------------------------------------------------------------

def _tick_flames(B: list[int], flames: list[Flame], items: dict[int, int]) -> list[Flame]:
    """Phase 1: flames tick; an expired one reveals what it hid (quirk 2: even when another
    flame on the cell survives and is redrawn over the revealed item). Returns the survivors."""
    kept = []
    for f in flames:
        if f.life == 0:
            B[f.position] = items.pop(f.position, PASSAGE)
        else:
            f.life -= 1
            kept.append(f)
    for f in kept:
        B[f.position] = FLAMES
    return kept


def _agent_intents(B, alive, acts, bombs) -> list[int]:
    """Phase 2: desired cells of the living agents. Bomb actions lay bombs here (the layer
    stays put); moves are refused only into walls and off the board."""
    des = []
    for a, act in zip(alive, acts, strict=True):
        p = a.position
        B[p] = PASSAGE
        d = p
        if act == ACTION_BOMB:
            if a.ammo > 0 and all(b.position != p for b in bombs):
                a.ammo -= 1
                bombs.append(Bomb(a.agent_id, p, BOMB_LIFE_AT_CREATION, a.blast_strength))
        elif 0 < act < ACTION_BOMB:
            t = NEXT[act][p]
            if t >= 0 and B[t] != RIGID and B[t] != WOOD:
                d = t
        des.append(d)
    return des


def _bomb_intents(B, bombs) -> list[int]:
    """Phase 3: desired cells of the bombs (a rolling bomb may enter flames, agents and bombs
    for now; walls, power-ups and the edge stop it)."""
    bdes = []
    for b in bombs:
        p = b.position
        B[p] = PASSAGE
        d = p
        if b.moving_direction:
            t = NEXT[b.moving_direction][p]
            if t >= 0 and not BLOCKS_BOMB[B[t]]:
                d = t
        bdes.append(d)
    return bdes


def _block_crossings(cur, des, bcur, bdes) -> None:
    """Phase 4: moves along the same edge. Agent pairs bounce; a bomb crossing an agent
    bounces while the agent keeps its move (quirk 5); bomb pairs bounce."""
    crossing: dict[int, int] = {}  # edge key -> agent index k, or ~j for bomb j
    for k in range(len(cur)):
        if des[k] != cur[k]:
            key = _edge(cur[k], des[k])
            other = crossing.get(key)
            if other is None:
                crossing[key] = k
            else:
                des[k] = cur[k]
                des[other] = cur[other]
    for j in range(len(bcur)):
        if bdes[j] != bcur[j]:
            key = _edge(bcur[j], bdes[j])
            other = crossing.get(key)
            if other is None:
                crossing[key] = ~j
            else:
                bdes[j] = bcur[j]
                if other < 0:
                    bdes[~other] = bcur[~other]


def _occupancy_fixpoint(cur, des, bcur, bdes, occA, occB) -> None:
    """Phase 5: send back movers into contested cells until nothing changes. Counts only
    grow ("ghost" counts, quirk 4), so trains move but blocked trains stop entirely."""
    changed = True
    while changed:
        changed = False
        for k in range(len(cur)):
            d = des[k]
            if d != cur[k] and (occA[d] > 1 or occB[d] > 1):
                des[k] = cur[k]
                occA[cur[k]] += 1
                changed = True
        for j in range(len(bcur)):
            d = bdes[j]
            if d != bcur[j] and (occB[d] > 1 or occA[d] > 1):
                bdes[j] = bcur[j]
                occB[bcur[j]] += 1
                changed = True


def _kicks(B, alive, acts, cur, des, bombs, bcur, bdes, occA, occB):
    """Phase 6: bombs meeting agents, and kicks. Updates are queued, then applied.

    Returns ``(kicked, kicker, queued)``: bomb -> kicking agent, agent -> kicked bomb, and
    whether anything was queued (phase 7 runs only then).
    """
    kicked: dict[int, int] = {}
    kicker: dict[int, int] = {}
    queued_bombs: list[tuple[int, int]] = []
    queued_agents: list[tuple[int, int]] = []
    for j in range(len(bombs)):
        d = bdes[j]
        if occA[d] == 0:
            continue
        k = next((k for k in range(len(cur)) if des[k] == d), -1)
        if k < 0:
            continue
        if des[k] == cur[k]:  # a standing agent stops the bomb
            if d != bcur[j]:
                queued_bombs.append((j, bcur[j]))
            continue
        if not alive[k].can_kick:
            queued_bombs.append((j, bcur[j]))
            queued_agents.append((k, cur[k]))
            continue
        direction = acts[k]
        t = NEXT[direction][d]  # from d, which may be diagonal to the bomb (quirk 3)
        if t >= 0 and occA[t] == 0 and occB[t] == 0 and not BLOCKS_BOMB[B[t]]:
            occB[d] = 0
            queued_bombs.append((j, t))
            kicked[j] = k
            kicker[k] = j
            bombs[j].moving_direction = direction
        else:
            queued_bombs.append((j, bcur[j]))
            queued_agents.append((k, cur[k]))
    for j, t in queued_bombs:
        bdes[j] = t
        occB[t] += 1
    for k, t in queued_agents:
        des[k] = t
        occA[t] += 1
    return kicked, kicker, bool(queued_bombs or queued_agents)


def _kick_fixpoint(cur, des, bcur, bdes, occA, occB, kicked, kicker) -> None:
    """Phase 7: a second fixpoint; a blocked kicker undoes its kick, a blocked kicked bomb
    sends its kicker back."""
    changed = True
    while changed:
        changed = False
        for k in range(len(cur)):
            d, c = des[k], cur[k]
            if d != c and (occA[d] > 1 or occB[d] != 0):
                j = kicker.pop(k, None)
                if j is not None:
                    del kicked[j]
                    bdes[j] = bcur[j]
                    occB[bcur[j]] += 1
                des[k] = c
                occA[c] += 1
                changed = True
        for j in range(len(bcur)):
            d, c = bdes[j], bcur[j]
            if d == c and j not in kicked:
                continue
            if occB[d] > 1 or occA[d] != 0:
                bdes[j] = c
                occB[c] += 1
                k = kicked.pop(j, None)
                if k is not None:
                    del kicker[k]
                    des[k] = cur[k]
                    occA[cur[k]] += 1
                changed = True


def _edge(a: int, b: int) -> int:
    """Key of the unordered pair of cells {a, b}."""
    return a * NUM_CELLS + b if a < b else b * NUM_CELLS + a


def _mark_blast(B: list[int], marked: bytearray, cell: int, strength: int) -> None:
    """Mark the cross of a blast: stop at the edge, before Rigid, after Wood (§4 phase 9)."""
    marked[cell] = 1
    for direction in (1, 2, 3, 4):
        step = NEXT[direction]
        t = cell
        for _ in range(strength - 1):
            t = step[t]
            if t < 0 or B[t] == RIGID:
                break
            marked[t] = 1
            if B[t] == WOOD:
                break


# --------------------------------------------------------------------------------------------
# Canonical observations (the traces' OBS format) and their hash
# --------------------------------------------------------------------------------------------

def canonical_observation(obs: dict) -> dict:
    """An observation as plain ints and lists, ``game_env`` left out (docs/traces.md, OBS)."""
    out = {}
    for key in ("board", "bomb_blast_strength", "bomb_life", "bomb_moving_direction", "flame_life"):
        out[key] = np.asarray(obs[key]).astype(np.int64).tolist()
    out["position"] = [int(v) for v in obs["position"]]
    for key in ("ammo", "blast_strength", "teammate", "step_count", "game_type"):
        out[key] = int(obs[key])
    out["can_kick"] = bool(obs["can_kick"])
    out["enemies"] = [int(v) for v in obs["enemies"]]
    out["alive"] = [int(v) for v in obs["alive"]]
    return out


def observation_sha(obs: dict) -> str:
    """First 16 hex digits of the SHA-256 of the canonical observation's sorted-key JSON."""
    text = json.dumps(canonical_observation(obs), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]
