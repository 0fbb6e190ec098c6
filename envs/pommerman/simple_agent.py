"""SimpleAgent, the original's rule-based opponent, written from ``docs/simple_agent.md``.

It draws from an injected ``random.Random`` at exactly the points the original draws from the
global ``random`` module (docs/simple_agent.md §4), so that with ``random.Random(rng_seed)`` it
repeats the recorded actions of the traces action for action. Quirks are kept: it is weak and often
blows itself up (docs/pommerman_rules.md §7.10). Section numbers in comments refer to
docs/simple_agent.md.
"""

from __future__ import annotations

import random
from collections import deque
from functools import cache
from typing import Any

import numpy as np

from .constants import BOARD_SIZE, Action

N = BOARD_SIZE
INF = float("inf")
PASSAGE, RIGID, WOOD, BOMB, FLAMES, FOG = 0, 1, 2, 3, 4, 5
STOP, UP, DOWN, LEFT, RIGHT, LAY_BOMB = (int(a) for a in Action)
DELTA = {STOP: (0, 0), UP: (-1, 0), DOWN: (1, 0), LEFT: (0, -1), RIGHT: (0, 1)}
POWER_UPS = (6, 7, 8)
# Values that may be walked through, before excluding enemies (§2).
WALKABLE = frozenset({PASSAGE, 6, 7, 8, 10, 11, 12, 13})
# The four neighbours of each cell in the BFS's order (up, down, left, right), off-board
# ones included: they are never in the node set.
NEIGHBOURS = {(r, c): ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1))
              for r in range(N) for c in range(N)}
RECENT_LENGTH = 6
BFS_DEPTH = 10


def _flat(board: Any) -> list[int]:
    """A board (numpy array or nested lists) as a flat row-major list of ints."""
    if isinstance(board, np.ndarray):
        return board.ravel().tolist()
    return [int(v) for row in board for v in row]


def _bombs(strength: Any) -> list[tuple[tuple[int, int], int]]:
    """``[((row, col), strength)]`` of the visible bombs, row-major (§2)."""
    if isinstance(strength, np.ndarray):
        flat = strength.ravel()
        return [(divmod(i, N), int(flat[i])) for i in np.flatnonzero(flat > 0).tolist()]
    return [((r, c), int(v)) for r, row in enumerate(strength) for c, v in enumerate(row) if v > 0]


def _next(pos: tuple[int, int], action: int) -> tuple[int, int]:
    dr, dc = DELTA[action]
    return pos[0] + dr, pos[1] + dc


def _on_board(cell: tuple[int, int]) -> bool:
    return 0 <= cell[0] < N and 0 <= cell[1] < N


def _direction(p: tuple[int, int], q: tuple[int, int]) -> int:
    """The action leading from ``p`` to the adjacent cell ``q``."""
    if p[0] == q[0]:
        return RIGHT if p[1] < q[1] else LEFT
    return DOWN if p[0] < q[0] else UP


class SimpleAgent:
    """The original SimpleAgent.

    Args:
        rng: the generator to draw from; an int seeds a new ``random.Random``. A subclass of
            ``random.Random`` that overrides ``random()`` changes ``choice()`` (§4): pass a
            plain ``random.Random``.
    """

    def __init__(self, rng: random.Random | int | None = None):
        self.rng = rng if isinstance(rng, random.Random) else random.Random(rng)
        self.recent: list[tuple[int, int]] = []
        self.prev_dir: int | None = None

    def reset(self) -> None:
        """Forget the visited cells and the last enemy direction.

        The original never does this between games (§3), and nothing here calls it for you:
        call it (or make a fresh agent, as the traces do) when reusing an agent for a new game.
        """
        self.recent = []
        self.prev_dir = None

    # ---- the algorithm (§5) -----------------------------------------------------------------

    def act(self, obs: dict) -> int:
        """The action (0..5) for one observation (numpy or plain-list form)."""
        view = _View(obs)
        view.items, view.dist, view.prev = self._bfs(view.board, view.pos, view.enemies)
        rng = self.rng
        # 1. Flee from bombs in reach.
        unsafe = _unsafe_directions(view.bombs, view.dist, view.pos)
        if unsafe:
            return rng.choice(_find_safe(view, unsafe))
        # 2. Bomb an adjacent enemy.
        if view.enemy_adjacent() and view.maybe_bomb():
            return LAY_BOMB
        # 3. Approach an enemy within 3; a repeated direction only half of the time.
        d = view.toward(view.nearest(view.enemy_order, 3))
        if d is not None and (self.prev_dir != d or rng.random() < .5):
            self.prev_dir = d
            return d
        # 4. Pick up a power-up within 2.
        d = view.toward(view.nearest(POWER_UPS, 2))
        if d is not None:
            return d
        # 5. Bomb adjacent wood.
        if view.toward(view.nearest([WOOD], 1)) is not None:
            return LAY_BOMB if view.maybe_bomb() else STOP
        # 6. Walk to wood within 2 if that is not into a bomb's line.
        d = view.toward(view.nearest([WOOD], 2))
        if d is not None and view.filter_unsafe([d]):
            return d
        # 7. Wander, avoiding bomb lines and the last few cells.
        return rng.choice(self._fallback(view))

    def _bfs(self, board, pos, enemies):
        """``_djikstra``: breadth-first distances with random tie-breaks of ``prev`` (§5.1)."""
        items: dict[int, list[tuple[int, int]]] = {}
        dist: dict[tuple[int, int], float] = {}
        prev: dict[tuple[int, int], tuple[int, int] | None] = {}
        walkable = set()  # the node cells that are passable (§2)
        for cell, index in _node_candidates(pos):
            v = board[index]
            if v == FOG or v == RIGID or v == FLAMES:
                continue
            prev[cell] = None
            items.setdefault(v, []).append(cell)
            dist[cell] = INF
            if v in WALKABLE and v not in enemies:
                walkable.add(cell)
        if pos in dist:
            dist[pos] = 0
        queue = deque([pos])
        random_draw = self.rng.random
        while queue:
            p = queue.popleft()
            if p not in walkable:  # wood, bombs and enemies get a distance, no expansion
                continue
            v = dist[p] + 1
            for n in NEIGHBOURS[p]:  # up, down, left, right
                dn = dist.get(n)
                if dn is None:
                    continue
                if v < dn:
                    dist[n] = v
                    prev[n] = p
                    queue.append(n)
                elif v == dn and random_draw() < .5:
                    prev[n] = p
        return items, dist, prev

    def _fallback(self, view: _View) -> list[int]:
        """Candidates of the random walk; records the position as recently visited (§5.7)."""
        pos = view.pos
        dirs = [dd for dd in (STOP, LEFT, RIGHT, UP, DOWN)
                if _on_board(_next(pos, dd)) and view.passable(view.board, _next(pos, dd))]
        dirs = view.filter_unsafe(dirs)
        fresh = [dd for dd in dirs if _next(pos, dd) not in self.recent]
        dirs = fresh or dirs
        if len(dirs) > 1:
            dirs = [dd for dd in dirs if dd != STOP]
        dirs = dirs or [STOP]
        self.recent.append(pos)
        self.recent = self.recent[-RECENT_LENGTH:]
        return dirs


class _View:
    """What one act knows: the observation's fields SimpleAgent reads (§2), and after the BFS
    its ``items``, ``dist`` and ``prev``; with the helpers of §5.4."""

    def __init__(self, obs: dict):
        self.board = _flat(obs["board"])
        self.pos = (int(obs["position"][0]), int(obs["position"][1]))
        self.enemy_order = [int(e) for e in obs["enemies"]]
        self.enemies = frozenset(self.enemy_order)
        self.bombs = _bombs(obs["bomb_blast_strength"])
        self.ammo = int(obs["ammo"])
        self.blast_strength = int(obs["blast_strength"])
        self.items: dict[int, list[tuple[int, int]]] = {}
        self.dist: dict[tuple[int, int], float] = {}
        self.prev: dict[tuple[int, int], tuple[int, int] | None] = {}

    def passable(self, board: list[int], cell: tuple[int, int]) -> bool:
        v = board[cell[0] * N + cell[1]]
        return v in WALKABLE and v not in self.enemies

    def enemy_adjacent(self) -> bool:
        return any(self.dist[c] == 1 for e in self.enemies for c in self.items.get(e, ()))

    def maybe_bomb(self) -> bool:
        """Whether a bomb laid here leaves a reachable cell out of its cross (§5.4)."""
        if self.ammo < 1:
            return False
        if PASSAGE not in self.items:
            raise TypeError("no Passage in view: the original SimpleAgent fails here too")
        x, y = self.pos
        for cell in self.items[PASSAGE]:
            d = self.dist[cell]
            if d == INF:
                continue
            if d > self.blast_strength or (cell[0] != x and cell[1] != y):
                return True
        return False

    def nearest(self, objs, radius: int):
        """The nearest cell holding one of ``objs`` within ``radius``; the last tie wins."""
        best, found = max(self.dist.values()), None
        for o in objs:
            for cell in self.items.get(o, ()):
                d = self.dist[cell]
                if d <= radius and d <= best:
                    found, best = cell, d
        return found

    def toward(self, cell) -> int | None:
        """The first step of the BFS path to ``cell``."""
        if cell is None:
            return None
        while self.prev[cell] != self.pos:
            cell = self.prev[cell]
        return _direction(self.pos, cell)

    def filter_unsafe(self, dirs: list[int]) -> list[int]:
        """Drop directions whose next cell is in line with a visible bomb within its strength
        (walls ignored)."""
        kept = []
        for dd in dirs:
            nx, ny = _next(self.pos, dd)
            if not any((nx == bx and abs(by - ny) <= s) or (ny == by and abs(bx - nx) <= s)
                       for (bx, by), s in self.bombs):
                kept.append(dd)
        return kept


def _unsafe_directions(bombs, dist, pos) -> dict[int, int]:
    """Directions threatened by a bomb in reach, with the largest strength (§5.2)."""
    unsafe: dict[int, int] = {}
    x, y = pos
    for (bx, by), s in bombs:
        d = dist.get((bx, by))
        if d is None or d > s:
            continue
        if (bx, by) == pos:
            dirs = (RIGHT, LEFT, UP, DOWN)
        elif bx == x:
            dirs = (RIGHT if y < by else LEFT,)
        elif by == y:
            dirs = (DOWN if x < bx else UP,)
        else:
            dirs = ()
        for dd in dirs:
            unsafe[dd] = max(unsafe.get(dd, 0), s)
    return unsafe


def _find_safe(view: _View, unsafe: dict[int, int]) -> list[int]:
    """Directions to flee to (§5.3)."""
    board, pos = view.board, view.pos
    if len(unsafe) == 4:
        marked = board[:]
        marked[pos[0] * N + pos[1]] = BOMB
        for dd, reach in unsafe.items():
            q = _next(pos, dd)
            if not _on_board(q) or not view.passable(marked, q):
                continue
            if not _is_stuck(marked, q, reach, view.passable):
                return [dd]
        return [STOP]
    safe, disallowed = [], []
    for dd in (UP, DOWN, LEFT, RIGHT):
        q = _next(pos, dd)
        if not _on_board(q):
            disallowed.append(dd)
            continue
        if dd in unsafe:
            continue
        if view.passable(board, q) or board[q[0] * N + q[1]] == FOG:
            safe.append(dd)
    if not safe:
        safe = [dd for dd in unsafe if dd not in disallowed]
    return safe or [STOP]


@cache
def _node_candidates(pos: tuple[int, int]) -> tuple[tuple[tuple[int, int], int], ...]:
    """Cells of the BFS window around ``pos`` in row-major order, with their flat index.

    Literally the original's window: rows and columns within 10 with exclusive upper bounds
    (an agent on row or column 0 never sees row or column 10), Manhattan distance at most 10.
    """
    x, y = pos
    return tuple(((r, c), r * N + c)
                 for r in range(max(0, x - BFS_DEPTH), min(N, x + BFS_DEPTH))
                 for c in range(max(0, y - BFS_DEPTH), min(N, y + BFS_DEPTH))
                 if abs(r - x) + abs(c - y) <= BFS_DEPTH)


def _is_stuck(board, q, reach, passable) -> bool:
    """True unless q's component holds a cell off q's row and column or beyond ``reach``.

    The original searches with a priority queue; its answer does not depend on the pop order,
    so a flood fill is exact (docs/simple_agent.md §5.3).
    """
    seen = {q}
    stack = [q]
    while stack:
        p = stack.pop()
        if (p[0] != q[0] and p[1] != q[1]) or abs(p[0] - q[0]) + abs(p[1] - q[1]) > reach:
            return False
        for n in ((p[0] - 1, p[1]), (p[0] + 1, p[1]), (p[0], p[1] - 1), (p[0], p[1] + 1)):
            if n not in seen and _on_board(n) and passable(board, n):
                seen.add(n)
                stack.append(n)
    return True
