"""PettingZoo ``ParallelEnv`` of Pommerman ``PommeTeamCompetition-v0``."""

from __future__ import annotations

import random
import string
from numbers import Integral
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from .constants import (
    BOARD_SIZE,
    GAME_ENV,
    MAX_AMMO,
    MAX_BLAST_STRENGTH,
    MAX_STEPS,
    NUM_ACTIONS,
    NUM_AGENTS,
    GameType,
    Item,
)
from .engine import Game, make_board, make_board_legacy, make_items
from .render import render_ansi, render_rgb

AGENTS = [f"agent_{i}" for i in range(NUM_AGENTS)]
# Bounds of the spaces: blast strength is capped at 4 here but at 10 in other configs, and a
# restored state may hold any value up to the original's caps.
STRENGTH_BOUND = 10


def observation_space(max_steps: int = MAX_STEPS) -> spaces.Dict:
    """The space of one agent's observation dict (see the env's docstring for dtypes)."""
    agent_value = spaces.Discrete(NUM_AGENTS, start=int(Item.Agent0))
    grid = (BOARD_SIZE, BOARD_SIZE)
    return spaces.Dict({
        "board": spaces.Box(0, int(Item.Agent3), grid, np.uint8),
        "bomb_blast_strength": spaces.Box(0.0, float(STRENGTH_BOUND), grid, np.float64),
        "bomb_life": spaces.Box(0.0, 10.0, grid, np.float64),
        "bomb_moving_direction": spaces.Box(0.0, 4.0, grid, np.float64),
        "flame_life": spaces.Box(0.0, 3.0, grid, np.float64),
        "position": spaces.Tuple((spaces.Discrete(BOARD_SIZE), spaces.Discrete(BOARD_SIZE))),
        "ammo": spaces.Discrete(MAX_AMMO + 1),
        "blast_strength": spaces.Discrete(STRENGTH_BOUND + 1),
        "can_kick": spaces.Discrete(2),
        "teammate": agent_value,
        "enemies": spaces.Tuple((agent_value, agent_value,
                                 spaces.Discrete(1, start=int(Item.AgentDummy)))),
        "alive": spaces.Sequence(agent_value),
        "step_count": spaces.Discrete(max_steps + 1),
        "game_type": spaces.Discrete(len(GameType), start=1),
        "game_env": spaces.Text(max_length=len(GAME_ENV), min_length=1,
                                charset=string.ascii_letters + string.digits + ".:_"),
    })


class PommeTeamCompetition(ParallelEnv):
    """Pommerman team competition (``PommeTeamCompetition-v0``), a faithful reimplementation.

    ## Description
    Four bombers on an 11x11 board of rigid walls, wood (hiding 20 power-ups) and passages,
    two teams in opposite corners: agents 0 and 2 against agents 1 and 3. Bombs explode after
    10 steps in a cross of ``blast_strength - 1`` cells, chain other bombs, destroy wood and
    kill the agents in their flames. The last team standing wins. Each agent sees a 9x9
    window around itself. The rules, quirks included, are those of the original
    MultiAgentLearning/playground (2022): every recorded trace of the original replays exactly.

    ## Action Space
    ``Discrete(6)`` per agent: 0 Stop, 1 Up, 2 Down, 3 Left, 4 Right, 5 Bomb. Actions of dead
    agents are ignored and may be left out; a living agent's action is required. An action
    that is not an int in 0..5 raises ``ValueError`` naming the agent and the value.

    ## Observation Space
    One dict per agent, as the original's (docs/pommerman_rules.md §5):

    | key | type | dtype / space |
    |---|---|---|
    | board | ndarray (11, 11) | uint8, 5 (Fog) outside the view |
    | bomb_blast_strength, bomb_life | ndarray (11, 11) | float64, 0 outside the view |
    | bomb_moving_direction, flame_life | ndarray (11, 11) | float64, 0 outside the view |
    | position | tuple (row, col) | int, ``Tuple(Discrete(11), Discrete(11))`` |
    | ammo, blast_strength | int | ``Discrete(11)`` |
    | can_kick | bool | ``Discrete(2)`` |
    | teammate | int (10..13) | ``Discrete(4, start=10)`` |
    | enemies | tuple of 3 ints | ``(enemy_lo, enemy_hi, 9)``, 9 = AgentDummy |
    | alive | tuple of ints | board values of the living agents, ``Sequence(Discrete(4, start=10))`` |
    | step_count | int | ``Discrete(max_steps + 1)`` |
    | game_type | int | 2 (Team) |
    | game_env | str | ``'pommerman.envs.v0:Pomme'`` |

    The original gives lists for ``enemies`` and ``alive`` and ``Item`` enums for the agent
    values; here they are tuples of plain ints so that the observation lies in its space.
    Dead agents keep receiving observations, centred on their last cell.

    ## Rewards
    0 while the game runs. At the end +1 for the winning team and -1 for the losing team
    (both members, dead or alive); -1 for everyone in a tie (time-out, or both teams wiped out
    in the same step). A team win on the last step beats the time-out.

    ## Episode Termination
    The episode ends when at most one team has living agents, or at ``max_steps``. A decided
    game (a team won, or everyone died at once) is a *termination* for all four agents; the
    time-out tie with both teams alive is a *truncation*. All four agents stay in
    ``env.agents`` until the game ends (dead ones included, as in the original), and then all
    leave together.

    ## Arguments
    - ``render_mode``: ``None``, ``"rgb_array"`` (an (H, W, 3) uint8 image) or ``"ansi"``.
    - ``max_steps``: the time-out (800 in the original config).
    - ``fog_agent``: ``None`` or an agent index whose view is drawn unfogged in renders.
    - ``board_generator``: ``"numpy"`` draws boards from ``self.np_random``; ``"legacy"`` uses
      ``random.Random(seed)`` as the original uses Python's ``random``, so that
      ``reset(seed=s)`` gives the original's board for ``random.seed(s)``.

    ``reset(options={"state": STATE})`` starts from a state in the traces' STATE format;
    ``get_state()`` and ``set_state()`` read and write it at any time.

    ## Version History
    - v0: first version, reproducing the game logic of the original playground (2022).
    """

    metadata = {
        "name": "PommeTeamCompetition-v0",
        "render_modes": ["rgb_array", "ansi"],
        "render_fps": 8,
        "is_parallelizable": True,
    }

    def __init__(self, render_mode: str | None = None, max_steps: int = MAX_STEPS,
                 fog_agent: int | None = None, board_generator: str = "numpy"):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None,"
                             f" got {render_mode!r}")
        if board_generator not in ("numpy", "legacy"):
            raise ValueError(f"board_generator must be 'numpy' or 'legacy', got {board_generator!r}")
        if fog_agent is not None and fog_agent not in range(NUM_AGENTS):
            raise ValueError(f"fog_agent must be None or 0..3, got {fog_agent!r}")
        self.render_mode = render_mode
        self.max_steps = max_steps
        self.fog_agent = fog_agent
        self.board_generator = board_generator
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self.game = Game(max_steps=max_steps, max_blast_strength=MAX_BLAST_STRENGTH)
        obs_space = observation_space(max_steps)
        self.observation_spaces = {a: obs_space for a in AGENTS}
        self.action_spaces = {a: spaces.Discrete(NUM_ACTIONS) for a in AGENTS}
        self.np_random, self.np_random_seed = seeding.np_random(None)

    def observation_space(self, agent: str) -> spaces.Dict:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    # ---- episode -------------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self.np_random, self.np_random_seed = seeding.np_random(seed)
        options = options or {}
        if "state" in options:
            self.game.set_state(options["state"])
        elif self.board_generator == "legacy":
            legacy_seed = seed if seed is not None else int(self.np_random.integers(2**31))
            self.game.reset(*make_board_legacy(random.Random(legacy_seed)))
        else:
            board = make_board(self.np_random)
            self.game.reset(board, make_items(board, self.np_random))
        self.agents = [] if self.game.done() else list(AGENTS)
        observations = self._observations()
        return observations, {a: {} for a in AGENTS}

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("the game is over (or not started): call reset() first")
        self.game.step(self._validated(actions))
        observations = self._observations()
        rewards = dict(zip(AGENTS, self.game.rewards(), strict=True))
        done = self.game.done()
        info = self.game.info()
        truncated = done and self.game.team_won() is None and bool(self.game.alive_ids())
        terminations = {a: done and not truncated for a in AGENTS}
        truncations = {a: truncated for a in AGENTS}
        infos = {a: dict(info) for a in AGENTS}
        if done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def _validated(self, actions: dict[str, Any]) -> list[int]:
        """Actions by agent index; missing dead agents stand still."""
        unknown = set(actions) - set(AGENTS)
        if unknown:
            raise ValueError(f"unknown agents in actions: {sorted(unknown)}; expected {AGENTS}")
        result = []
        for i, agent in enumerate(AGENTS):
            if agent not in actions:
                if self.game.agents[i].alive:
                    raise ValueError(f"no action given for living agent {agent}")
                result.append(0)
                continue
            value = actions[agent]
            if isinstance(value, np.ndarray) and value.shape == ():
                value = value.item()
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, Integral) \
                    or not 0 <= int(value) < NUM_ACTIONS:
                raise ValueError(f"invalid action {value!r} for {agent}: expected an int in "
                                 f"0..{NUM_ACTIONS - 1} (0 Stop, 1 Up, 2 Down, 3 Left, 4 Right, "
                                 f"5 Bomb)")
            result.append(int(value))
        return result

    def _observations(self) -> dict[str, dict]:
        return dict(zip(AGENTS, self.game.observations(), strict=True))

    # ---- state and rendering -----------------------------------------------------------------

    def get_state(self) -> dict:
        """The full game state in the traces' STATE format."""
        return self.game.get_state()

    def set_state(self, state: dict) -> None:
        """Continue from a STATE (the agents stay listed unless the state is final)."""
        self.game.set_state(state)
        self.agents = [] if self.game.done() else list(AGENTS)

    def render(self):
        if self.render_mode is None:
            return None
        if self.render_mode == "ansi":
            return render_ansi(self.game)
        return render_rgb(self.game, fog_agent=self.fog_agent)

    def close(self) -> None:
        pass


def parallel_env(**kwargs) -> PommeTeamCompetition:
    """PettingZoo-style constructor."""
    return PommeTeamCompetition(**kwargs)
