"""Watch a game, or check the engine against recorded traces.

    python -m envs.pommerman play --agents simple,random,simple,random --gif out.gif
    python -m envs.pommerman check tests/data/pommerman/dev_traces.jsonl.gz

``play`` prints the result (and writes a GIF when ``--gif`` is given); ``check`` prints the
first difference of every trace that does not replay exactly.
"""

from __future__ import annotations

import argparse
import random
import sys

from .agents import make_agent
from .constants import Result
from .env import AGENTS, PommeTeamCompetition
from .render import render_rgb, save_gif
from .replay import first_difference, load_traces


def play(agent_names: list[str], seed: int = 0, gif: str | None = None, fog_agent: int | None = None,
         cell_size: int = 32, fps: int = 8, max_steps: int = 800, board_generator: str = "numpy") -> dict:
    """Play one game; returns ``{'result', 'winners', 'steps', 'rewards'}``."""
    if len(agent_names) != len(AGENTS):
        raise ValueError(f"need {len(AGENTS)} agents, got {len(agent_names)}: {agent_names}")
    # One generator per agent, seeded as in the traces (game_seed * 100 + i).
    agents = [make_agent(name, random.Random(seed * 100 + i)) for i, name in enumerate(agent_names)]
    env = PommeTeamCompetition(max_steps=max_steps, board_generator=board_generator)
    obs, _ = env.reset(seed=seed)
    if gif:
        draw = lambda: render_rgb(env.game, cell_size, fog_agent)  # noqa: E731
    frames = [draw()] if gif else []
    rewards, infos = {}, {}
    while env.agents:
        actions = {a: (agents[i].act(obs[a]) if env.game.agents[i].alive else 0)
                   for i, a in enumerate(AGENTS)}
        obs, rewards, _, _, infos = env.step(actions)
        if gif:
            frames.append(draw())
    if gif:
        frames += [frames[-1]] * fps  # hold the last frame for a second
        save_gif(frames, gif, fps=fps)
    info = infos[AGENTS[0]]
    return {"result": info["result"], "winners": info.get("winners", []),
            "steps": env.game.step_count, "rewards": [rewards[a] for a in AGENTS]}


def check(path: str) -> int:
    total = failed = 0
    for trace in load_traces(path):
        total += 1
        difference = first_difference(trace)
        if difference:
            failed += 1
            print(difference)
    print(f"{total - failed}/{total} traces replay exactly")
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m envs.pommerman", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("play", help="play one game and print the result")
    p.add_argument("--agents", default="simple,random,simple,random",
                   help="four comma-separated agents: simple, random, biased or stop")
    p.add_argument("--seed", type=int, default=0, help="board seed; agent i uses seed*100+i")
    p.add_argument("--gif", default=None, help="write the game to this GIF")
    p.add_argument("--fog-agent", type=int, default=None, help="dim what this agent cannot see")
    p.add_argument("--cell-size", type=int, default=32, help="pixels per board cell")
    p.add_argument("--fps", type=int, default=8)
    p.add_argument("--max-steps", type=int, default=800)
    p.add_argument("--legacy-board", action="store_true",
                   help="draw the board as the original does from Python's random.seed(seed)")
    c = sub.add_parser("check", help="replay recorded traces and report differences")
    c.add_argument("path", help="a .jsonl.gz file of traces (docs/traces.md)")
    args = parser.parse_args(argv)
    if args.command == "check":
        return check(args.path)
    names = [s.strip() for s in args.agents.split(",")]
    out = play(names, seed=args.seed, gif=args.gif, fog_agent=args.fog_agent,
               cell_size=args.cell_size, fps=args.fps, max_steps=args.max_steps,
               board_generator="legacy" if args.legacy_board else "numpy")
    teams = {0: "agents 0 and 2", 1: "agents 1 and 3"}
    if out["result"] == Result.Win:
        print(f"Win: team {teams[out['winners'][0]]} ({', '.join(names[i] for i in out['winners'])})"
              f" after {out['steps']} steps; rewards {out['rewards']}")
    else:
        print(f"{out['result'].name} after {out['steps']} steps; rewards {out['rewards']}")
    if args.gif:
        print(f"wrote {args.gif}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
