"""The errors of the games, for the library above them to report.

`GameError` is a mistake a user can fix about a game: an unknown game name, a game built the wrong
way, a machine limit its engine cannot run under; its message is one line naming the flag or value.
`EngineCrash` is a game's engine that died mid-episode, which a replay from the episode's seed
recovers from. `envs` imports nothing above it, so it defines these itself; `worldmodels` reports a
`GameError` like its own `UserError` (one line, exit status 2).
"""


class GameError(Exception):
    """A game that cannot be built or used as asked; its message is one line naming the flag or value."""


class EngineCrash(RuntimeError):
    """A game's engine, a process of its own (ViZDoom's), died or broke mid-episode (killed, out of
    memory): the episode can be replayed from its seed with a fresh engine."""
