"""Speed of the Pommerman engine and env, against a plain baseline written here.

    python bench/bench_pommerman.py            # about a minute on 2 cores
    python bench/bench_pommerman.py --quick    # a few seconds

Prints, single process:
- engine steps/s with uniformly random actions (``Game.step`` alone, and also counting the
  fresh board drawn for each finished game: random games last about 20 steps);
- env steps/s with random actions (``PommeTeamCompetition.step``: forward model, the four
  observation dicts, rewards, done and infos; resets not timed);
- full games/s (and steps/s) with four SimpleAgents through the env;
- the same engine and env loops for ``Baseline``: docs/pommerman_rules.md §4 and §5
  transcribed as directly as possible (numpy board indexed per cell, tuple positions, dict
  occupancies, fog drawn cell by cell, as the original is written). It is checked to agree with
  the engine, state for state, on the benchmark's own games before it is timed.

For scale: the original playground runs about 475 steps/s with four SimpleAgents on this
machine; the target is at least 5,000 engine steps/s with random actions.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.pommerman import PommeTeamCompetition, SimpleAgent  # noqa: E402
from envs.pommerman.engine import Game, make_board, make_items  # noqa: E402

N = 11
MOVES = {1: (-1, 0), 2: (1, 0), 3: (0, -1), 4: (0, 1)}
RIGID, WOOD, BOMB, FLAMES, FOG = 1, 2, 3, 4, 5


class Baseline:
    """The rules in their most direct form (the same game, written without care for speed)."""

    def __init__(self, state: dict):
        self.board = np.array(state["board"], dtype=np.uint8)
        self.agents = [dict(id=i, pos=(r, c), alive=a, ammo=m, blast=s, kick=k)
                       for i, r, c, a, m, s, k in state["agents"]]
        self.bombs = [dict(pos=(r, c), owner=o, life=l, blast=s, dir=d)
                      for r, c, o, l, s, d in state["bombs"]]
        self.flames = [dict(pos=(r, c), life=l) for r, c, l in state["flames"]]
        self.items = {(r, c): v for r, c, v in state["items"]}
        self.step_count = state["step_count"]

    def state(self) -> dict:
        return {"board": self.board.tolist(),
                "agents": [[a["id"], *a["pos"], a["alive"], a["ammo"], a["blast"], a["kick"]]
                           for a in self.agents],
                "bombs": [[*b["pos"], b["owner"], b["life"], b["blast"], b["dir"]]
                          for b in self.bombs],
                "flames": [[*f["pos"], f["life"]] for f in self.flames],
                "items": sorted([r, c, v] for (r, c), v in self.items.items()),
                "step_count": self.step_count}

    @staticmethod
    def on_board(p):
        return 0 <= p[0] < N and 0 <= p[1] < N

    def step(self, actions):
        B = self.board
        kept = []
        for f in self.flames:
            if f["life"] == 0:
                B[f["pos"]] = self.items.pop(f["pos"], 0)
            else:
                f["life"] -= 1
                kept.append(f)
        for f in kept:
            B[f["pos"]] = FLAMES
        self.flames = kept
        alive = [a for a in self.agents if a["alive"]]
        desA = {a["id"]: a["pos"] for a in alive}
        for a in alive:
            B[a["pos"]] = 0
            act = actions[a["id"]]
            if act == 5:
                if a["ammo"] > 0 and not any(b["pos"] == a["pos"] for b in self.bombs):
                    a["ammo"] -= 1
                    self.bombs.append(dict(pos=a["pos"], owner=a["id"], life=10, blast=a["blast"],
                                           dir=0))
            elif act in MOVES:
                t = (a["pos"][0] + MOVES[act][0], a["pos"][1] + MOVES[act][1])
                if self.on_board(t) and B[t] not in (RIGID, WOOD):
                    desA[a["id"]] = t
        desB = [b["pos"] for b in self.bombs]
        for j, b in enumerate(self.bombs):
            B[b["pos"]] = 0
            if b["dir"]:
                t = (b["pos"][0] + MOVES[b["dir"]][0], b["pos"][1] + MOVES[b["dir"]][1])
                if self.on_board(t) and B[t] not in (RIGID, WOOD, 6, 7, 8):
                    desB[j] = t
        crossing = {}
        for a in alive:
            if desA[a["id"]] != a["pos"]:
                key = frozenset((a["pos"], desA[a["id"]]))
                if key in crossing:
                    other = crossing[key][1]
                    desA[a["id"]] = a["pos"]
                    desA[other["id"]] = other["pos"]
                else:
                    crossing[key] = ("agent", a)
        for j, b in enumerate(self.bombs):
            if desB[j] != b["pos"]:
                key = frozenset((b["pos"], desB[j]))
                if key in crossing:
                    desB[j] = b["pos"]
                    kind, other = crossing[key]
                    if kind == "bomb":
                        desB[other] = self.bombs[other]["pos"]
                else:
                    crossing[key] = ("bomb", j)
        occA, occB = {}, {}
        for a in alive:
            occA[desA[a["id"]]] = occA.get(desA[a["id"]], 0) + 1
        for d in desB:
            occB[d] = occB.get(d, 0) + 1
        self._fixpoint(alive, desA, desB, occA, occB)
        kicked = {}
        qb, qa = [], []
        for j, b in enumerate(self.bombs):
            d = desB[j]
            if occA.get(d, 0) == 0:
                continue
            users = [a for a in alive if desA[a["id"]] == d]
            if not users:
                continue
            a = users[0]
            if desA[a["id"]] == a["pos"]:
                if d != b["pos"]:
                    qb.append((j, b["pos"]))
                continue
            if not a["kick"]:
                qb.append((j, b["pos"]))
                qa.append((a, a["pos"]))
                continue
            act = actions[a["id"]]
            t = (d[0] + MOVES[act][0], d[1] + MOVES[act][1])
            if self.on_board(t) and occA.get(t, 0) == 0 and occB.get(t, 0) == 0 \
                    and B[t] not in (RIGID, WOOD, 6, 7, 8):
                occB[d] = 0
                qb.append((j, t))
                kicked[j] = a
                b["dir"] = act
            else:
                qb.append((j, b["pos"]))
                qa.append((a, a["pos"]))
        if qb or qa:
            for j, t in qb:
                desB[j] = t
                occB[t] = occB.get(t, 0) + 1
            for a, t in qa:
                desA[a["id"]] = t
                occA[t] = occA.get(t, 0) + 1
            self._second_fixpoint(alive, desA, desB, occA, occB, kicked)
        for j, b in enumerate(self.bombs):
            if desB[j] == b["pos"] and j not in kicked:
                b["dir"] = 0
            else:
                b["pos"] = desB[j]
        for a in alive:
            if desA[a["id"]] != a["pos"]:
                a["pos"] = desA[a["id"]]
                v = B[a["pos"]]
                if v == 6:
                    a["ammo"] = min(a["ammo"] + 1, 10)
                elif v == 7:
                    a["blast"] = min(a["blast"] + 1, 4)
                elif v == 8:
                    a["kick"] = True
        self._explode(B)
        for b in self.bombs:
            B[b["pos"]] = BOMB
        for f in self.flames:
            B[f["pos"]] = FLAMES
        for a in alive:
            if B[a["pos"]] == FLAMES:
                a["alive"] = False
            else:
                B[a["pos"]] = 10 + a["id"]
        self.step_count += 1

    def _fixpoint(self, alive, desA, desB, occA, occB):
        changed = True
        while changed:
            changed = False
            for a in alive:
                d = desA[a["id"]]
                if d != a["pos"] and (occA.get(d, 0) > 1 or occB.get(d, 0) > 1):
                    desA[a["id"]] = a["pos"]
                    occA[a["pos"]] = occA.get(a["pos"], 0) + 1
                    changed = True
            for j, b in enumerate(self.bombs):
                d = desB[j]
                if d != b["pos"] and (occB.get(d, 0) > 1 or occA.get(d, 0) > 1):
                    desB[j] = b["pos"]
                    occB[b["pos"]] = occB.get(b["pos"], 0) + 1
                    changed = True

    def _second_fixpoint(self, alive, desA, desB, occA, occB, kicked):
        changed = True
        while changed:
            changed = False
            for a in alive:
                d = desA[a["id"]]
                if d != a["pos"] and (occA.get(d, 0) > 1 or occB.get(d, 0) != 0):
                    for j, k in list(kicked.items()):
                        if k is a:
                            del kicked[j]
                            desB[j] = self.bombs[j]["pos"]
                            occB[desB[j]] = occB.get(desB[j], 0) + 1
                    desA[a["id"]] = a["pos"]
                    occA[a["pos"]] = occA.get(a["pos"], 0) + 1
                    changed = True
            for j, b in enumerate(self.bombs):
                d = desB[j]
                if d == b["pos"] and j not in kicked:
                    continue
                if occB.get(d, 0) > 1 or occA.get(d, 0) != 0:
                    desB[j] = b["pos"]
                    occB[b["pos"]] = occB.get(b["pos"], 0) + 1
                    a = kicked.pop(j, None)
                    if a is not None:
                        desA[a["id"]] = a["pos"]
                        occA[a["pos"]] = occA.get(a["pos"], 0) + 1
                    changed = True

    def _explode(self, B):
        exploded = np.zeros((N, N), dtype=bool)
        new = False
        for b in self.bombs:
            b["life"] -= 1
            if b["life"] == 0:
                new = True
            elif B[b["pos"]] == FLAMES:
                b["life"] = 0
                new = True
        while new:
            new = False
            rest = []
            for b in self.bombs:
                if b["life"] != 0:
                    rest.append(b)
                    continue
                owner = self.agents[b["owner"]]
                owner["ammo"] = min(owner["ammo"] + 1, 10)
                exploded[b["pos"]] = True
                for dr, dc in MOVES.values():
                    for k in range(1, b["blast"]):
                        p = (b["pos"][0] + dr * k, b["pos"][1] + dc * k)
                        if not self.on_board(p) or B[p] == RIGID:
                            break
                        exploded[p] = True
                        if B[p] == WOOD:
                            break
            self.bombs = rest
            for b in self.bombs:
                if exploded[b["pos"]]:
                    b["life"] = 0
                    new = True
        for r in range(N):
            for c in range(N):
                if exploded[r, c]:
                    self.flames.append(dict(pos=(r, c), life=2))

    def observations(self):
        out = []
        for a in self.agents:
            board = self.board.copy()
            maps = [np.zeros((N, N)) for _ in range(4)]
            for r in range(N):
                for c in range(N):
                    if abs(r - a["pos"][0]) > 4 or abs(c - a["pos"][1]) > 4:
                        board[r, c] = FOG
            for b in self.bombs:
                if abs(b["pos"][0] - a["pos"][0]) <= 4 and abs(b["pos"][1] - a["pos"][1]) <= 4:
                    maps[0][b["pos"]] = b["blast"]
                    maps[1][b["pos"]] = b["life"]
                    maps[2][b["pos"]] = b["dir"]
            for f in self.flames:
                if abs(f["pos"][0] - a["pos"][0]) <= 4 and abs(f["pos"][1] - a["pos"][1]) <= 4:
                    maps[3][f["pos"]] = f["life"] + 1
            out.append({"board": board, "bomb_blast_strength": maps[0], "bomb_life": maps[1],
                        "bomb_moving_direction": maps[2], "flame_life": maps[3],
                        "position": a["pos"], "ammo": a["ammo"], "blast_strength": a["blast"],
                        "can_kick": a["kick"], "teammate": 10 + (a["id"] + 2) % 4,
                        "enemies": [10 + i for i in range(4) if i % 2 != a["id"] % 2] + [9],
                        "alive": [10 + b["id"] for b in self.agents if b["alive"]]})
        return out

    def done(self):
        alive = [a["id"] for a in self.agents if a["alive"]]
        return self.step_count >= 800 or len(alive) <= 1 or alive in ([0, 2], [1, 3])


def new_state(rng: np.random.Generator) -> dict:
    game = Game()
    board = make_board(rng)
    game.reset(board, make_items(board, rng))
    return game.get_state()


def check_baseline_agrees(games: int = 30) -> int:
    """Replay random games through both; returns the number of steps compared."""
    rng, actions_rng, steps = np.random.default_rng(123), random.Random(123), 0
    for _ in range(games):
        state = new_state(rng)
        game, base = Game(), Baseline(state)
        game.set_state(state)
        while not game.done():
            actions = [actions_rng.randrange(6) for _ in range(4)]
            game.step(actions)
            base.step(actions)
            steps += 1
            assert game.get_state() == base.state(), f"baseline disagrees at step {steps}"
    return steps


def time_engine(seconds: float) -> tuple[float, float]:
    """(steps/s of ``Game.step`` alone, steps/s counting a new board for each finished game)."""
    rng, actions_rng = np.random.default_rng(0), random.Random(0)
    game, steps, in_step = Game(), 0, 0.0
    game.set_state(new_state(rng))
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        actions = [actions_rng.randrange(6) for _ in range(4)]
        t = time.perf_counter()
        game.step(actions)
        in_step += time.perf_counter() - t
        steps += 1
        if game.done():
            board = make_board(rng)
            game.reset(board, make_items(board, rng))
    return steps / in_step, steps / (time.perf_counter() - start)


def time_baseline(seconds: float, with_observations: bool) -> float:
    """Steps/s of ``Baseline.step`` (and its observations) alone; new games are not timed."""
    rng, actions_rng = np.random.default_rng(0), random.Random(0)
    base, steps, in_step = Baseline(new_state(rng)), 0, 0.0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        actions = [actions_rng.randrange(6) for _ in range(4)]
        t = time.perf_counter()
        base.step(actions)
        if with_observations:
            base.observations()
        in_step += time.perf_counter() - t
        steps += 1
        if base.done():
            base = Baseline(new_state(rng))
    return steps / in_step


def time_env(seconds: float) -> float:
    """Steps/s of ``PommeTeamCompetition.step`` alone (resets are not timed)."""
    env, actions_rng, steps, in_step = PommeTeamCompetition(), random.Random(0), 0, 0.0
    env.reset(seed=0)
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        actions = {a: actions_rng.randrange(6) for a in env.agents}
        t = time.perf_counter()
        env.step(actions)
        in_step += time.perf_counter() - t
        steps += 1
        if not env.agents:
            env.reset()
    return steps / in_step


def time_simple_games(games: int) -> tuple[float, float]:
    env, steps = PommeTeamCompetition(), 0
    start = time.perf_counter()
    for seed in range(games):
        obs, _ = env.reset(seed=seed)
        agents = [SimpleAgent(random.Random(seed * 100 + i)) for i in range(4)]
        while env.agents:
            actions = {name: agents[i].act(obs[name]) if env.game.agents[i].alive else 0
                       for i, name in enumerate(env.possible_agents)}
            obs, *_ = env.step(actions)
            steps += 1
    elapsed = time.perf_counter() - start
    return games / elapsed, steps / elapsed


def time_simple_games_baseline(games: int) -> tuple[float, float]:
    """The same games (same boards and agent seeds) on the baseline."""
    steps, start = 0, time.perf_counter()
    for seed in range(games):
        env = PommeTeamCompetition()
        env.reset(seed=seed)
        base = Baseline(env.get_state())
        agents = [SimpleAgent(random.Random(seed * 100 + i)) for i in range(4)]
        obs = base.observations()
        while not base.done():
            base.step([agents[i].act(obs[i]) if base.agents[i]["alive"] else 0 for i in range(4)])
            obs = base.observations()
            steps += 1
    elapsed = time.perf_counter() - start
    return games / elapsed, steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short runs (a few seconds)")
    args = parser.parse_args()
    seconds, games = (1.0, 4) if args.quick else (8.0, 30)
    compared = check_baseline_agrees(10 if args.quick else 60)
    print(f"baseline agrees with the engine on {compared} random steps")
    (engine, with_boards), base = time_engine(seconds), time_baseline(seconds, with_observations=False)
    print(f"engine steps/s, random actions:      {engine:9.0f}   baseline {base:7.0f}"
          f"   x{engine / base:.1f}")
    print(f"  the same, with a new board per game: {with_boards:7.0f}")
    env, base_obs = time_env(seconds), time_baseline(seconds, with_observations=True)
    print(f"env steps/s (with 4 observations):   {env:9.0f}   baseline {base_obs:7.0f}"
          f"   x{env / base_obs:.1f}")
    games_per_s, steps_per_s = time_simple_games(games)
    base_games, base_steps = time_simple_games_baseline(games)
    print(f"four SimpleAgents, games/s:          {games_per_s:9.2f}   baseline {base_games:7.2f}"
          f"   x{games_per_s / base_games:.1f}")
    print(f"four SimpleAgents, steps/s:          {steps_per_s:9.0f}   baseline {base_steps:7.0f}"
          f"   (the original: about 475)")


if __name__ == "__main__":
    main()
