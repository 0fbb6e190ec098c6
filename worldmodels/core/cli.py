"""From a stage's command line to its settings: defaults < the `--tag` preset < explicit flags.

It reads both `settings` (the fields, their flags and checks) and `tags` (the preset files, checked
against those fields); `tags` reads `settings`, and `settings` neither, so the three import one way.
"""

from __future__ import annotations

from typing import Any

from envs import canonical_game
from worldmodels.core import tags
from worldmodels.core.settings import SETTINGS, build_parser, validate


def resolve(stage: str, argv: list[str] | None = None, description: str = ""):
    """Parse `argv` for `stage`: defaults < the `--tag` preset < explicit flags.

    Returns the stage's settings dataclass with the game canonicalised and the experiment name
    filled in. Bad values raise `UserError` (a bad game name `envs.errors.GameError`) naming the flag
    or the tag file's key (argparse itself exits 2 for unknown flags).
    """
    cls = SETTINGS[stage]
    explicit = vars(build_parser(cls, description).parse_args(argv))
    values: dict[str, Any] = {}
    sources: dict[str, str] = {}
    tag = explicit.get("tag")
    if tag is not None:
        preset, sources = tags.preset_with_sources(tag, stage)
        values.update(preset)
    values.update(explicit)
    sources = {key: where for key, where in sources.items() if key not in explicit}
    settings = cls(**values)
    settings.game = canonical_game(settings.game)
    if settings.experiment_name is None:
        settings.experiment_name = tags.folder_name(settings.tag) if settings.tag else "default"
    validate(settings, sources)
    return settings
