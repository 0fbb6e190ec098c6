"""The data layout: `DATA_DIR/GAME/EXPERIMENT/STAGE/`, its `settings.json`, and resuming.

A stage writes where later stages read it: `random_rollouts/` of `--rollouts_from` when given (the
thesis reuses one data set for several Models, 4.2.2.1), `vision/` of `--vision_from`, `model/` of
`--model_from`, otherwise the stage's folder in this experiment.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from worldmodels.artefacts import read_json, remove_temporaries, write_json
from worldmodels.errors import UserError
from worldmodels.settings import identity, recorded_identity, to_dict

_FROM = {"random_rollouts": "rollouts_from", "vision": "vision_from", "model": "model_from"}


def experiment_dir(settings, name: str | None = None) -> Path:
    return Path(settings.data_dir) / settings.game / (name or settings.experiment_name)


def stage_dir(settings, stage: str) -> Path:
    """The folder of `stage`'s outputs for these settings (following `--*_from`)."""
    source = getattr(settings, _FROM[stage]) if stage in _FROM else None
    return experiment_dir(settings, source) / stage


def _check_writable(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".probe-", suffix=".tmp"):
            pass
    except OSError as error:
        raise UserError(f"--data_dir {folder}: cannot write there ({error.strerror or error})") from error


def prepare_stage(settings, stage: str) -> Path:
    """Create (or reopen) the stage's folder and record `settings.json` there.

    An existing folder resumes if its settings agree with these on everything that changes the
    stage's results; otherwise this refuses, naming the settings that differ, unless `--no_resume`
    asks to start over (the folder's previous outputs are then deleted).
    """
    folder = stage_dir(settings, stage)
    recorded = folder / "settings.json"
    if settings.no_resume and folder.exists():
        shutil.rmtree(folder)
    elif recorded.exists():
        previous = recorded_identity(settings, read_json(recorded))
        current = identity(settings)
        differ = [key for key in current if previous[key] != current[key]]
        if differ:
            changes = ", ".join(f"--{key} {previous[key]} there, {current[key]} here" for key in differ[:4])
            raise UserError(f"{recorded}: this folder was made with other settings ({changes}); "
                            "pass --no_resume to start over or --experiment_name to use another folder")
    _check_writable(folder)
    for sub in [folder, *[p for p in folder.rglob("*") if p.is_dir()]]:
        remove_temporaries(sub)
    write_json(recorded, to_dict(settings))
    return folder


def recorded_settings_agree(settings, stage: str, ignore: tuple[str, ...] = ()) -> bool:
    """Whether the stage's folder has a `settings.json` that agrees with `settings` on everything that
    changes its results (for the stages' `is_complete`; a setting the file lacks had its default)."""
    recorded = stage_dir(settings, stage) / "settings.json"
    if not recorded.exists():
        return False
    previous = recorded_identity(settings, read_json(recorded))
    return all(previous[k] == v for k, v in identity(settings).items() if k not in ignore)


def upstream_settings(folder: os.PathLike, stage: str) -> dict:
    """The settings an upstream stage recorded in its folder; a missing stage is a UserError."""
    path = Path(folder) / "settings.json"
    if not path.exists():
        raise UserError(f"{folder}: no {stage} outputs here; run {stage}.py first (or set --{_FROM.get(stage, stage)})")
    return read_json(path)
