"""The games of the thesis (section 2.5), behind one factory.

`make_env(game)` builds the environment a stage steps: Gymnasium's `CarRacing-v3` (the successor of
the thesis's `CarRacing-v0`, with its frames drawn faster by `envs.car_racing`, pixel for pixel the
same), ViZDoom's `take_cover` scenario (`envs.take_cover`), and the Pommerman
team competition (`envs.pommerman`). Pixel games give `frame_resize` x `frame_resize` x 3 uint8
frames through the validating `ResizeFrame` wrapper. Heavy simulators are imported only when a game
is built, so `import envs` stays cheap.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from envs.errors import GameError


@dataclass(frozen=True)
class GameSpec:
    """What the stages need to know about a game, before building it."""

    name: str
    gym_id: str  # the id it is registered under
    pixels: bool  # frames are pixels (False: Pommerman's vector state)
    action_low: tuple[float, ...]  # Algorithm 1 draws integers in [low, high] per action
    action_high: tuple[float, ...]
    max_episode_steps: int  # the episode cap make_env applies by default
    force_actions: bool  # Algorithm 1 defaults (thesis 4.1.1.1, 4.2.1.1)
    balance_no_actions: bool

    @property
    def action_dim(self) -> int:
        return len(self.action_low)


GAMES: dict[str, GameSpec] = {
    # CarRacing-v3 stops itself after 1,000 steps, as CarRacing-v0 did (thesis 2.5.1).
    "CarRacing": GameSpec("CarRacing", "WorldModels/CarRacing-v3", True, (-1.0, 0.0, 0.0), (1.0, 1.0, 1.0),
                          1000, force_actions=True, balance_no_actions=False),
    # 2,100 steps is World Models' cap on Take Cover episodes (and the thesis's dream cap, Table 4.6).
    "DoomTakeCover": GameSpec("DoomTakeCover", "WorldModels/DoomTakeCover-v0", True, (0.0, 0.0),
                              (1.0, 1.0), 2100, force_actions=False, balance_no_actions=True),
    "PommeTeamCompetition": GameSpec("PommeTeamCompetition", "WorldModels/PommeTeamCompetition-v0",
                                     False, (0.0,), (5.0,), 800, force_actions=False,
                                     balance_no_actions=False),
}

ALIASES = {
    "CarRacing-v0": "CarRacing", "CarRacing-v3": "CarRacing",
    "DoomTakeCover-v0": "DoomTakeCover", "TakeCover": "DoomTakeCover",
    "PommeTeamCompetition-v0": "PommeTeamCompetition", "Pommerman": "PommeTeamCompetition",
}


def canonical_game(name: str) -> str:
    """The canonical name of a game, accepting the thesis's spellings; unknown names are a GameError."""
    if name in GAMES:
        return name
    if name in ALIASES:
        return ALIASES[name]
    known = ", ".join(list(GAMES) + list(ALIASES))
    raise GameError(f"--game {name}: unknown game (expected one of {known})")


def game_spec(name: str) -> GameSpec:
    return GAMES[canonical_game(name)]


def make_env(game: str, frame_resize: int = 64, max_episode_steps: int | None = None,
             render_mode: str | None = None):
    """Build `game` as a Gymnasium env giving (frame_resize, frame_resize, 3) uint8 frames.

    `max_episode_steps` caps an episode (truncation); None keeps the game's default cap.
    """
    import gymnasium as gym  # lazy: the simulators load only when a game is built, so `import envs` stays cheap

    from envs.wrappers import ResizeFrame  # lazy: it imports cv2 and gymnasium

    spec = game_spec(game)
    if not spec.pixels:
        raise GameError(f"--game {spec.name}: make_env builds pixel games; Pommerman is a PettingZoo "
                        "env (envs.pommerman)")
    _register()
    steps = spec.max_episode_steps if max_episode_steps is None else max_episode_steps
    env = gym.make(spec.gym_id, max_episode_steps=steps, render_mode=render_mode)
    return ResizeFrame(env, frame_resize)


def _register() -> None:
    import gymnasium as gym  # lazy: as in make_env

    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    if "WorldModels/CarRacing-v3" not in gym.registry:  # Gymnasium's CarRacing-v3, drawn faster
        gym.register("WorldModels/CarRacing-v3", entry_point="envs.car_racing:CarRacing",
                     max_episode_steps=GAMES["CarRacing"].max_episode_steps, reward_threshold=900)
    if "WorldModels/DoomTakeCover-v0" not in gym.registry:
        gym.register("WorldModels/DoomTakeCover-v0", entry_point="envs.take_cover:DoomTakeCover",
                     max_episode_steps=GAMES["DoomTakeCover"].max_episode_steps)
