"""The data layout: `DATA_DIR/GAME/EXPERIMENT/STAGE/`, its `settings.json` and record, and resuming.

A stage writes where later stages read it: `random_rollouts/` of `--rollouts_from` when given (the
thesis reuses one data set for several Models, 4.2.2.1), `vision/` of `--vision_from`, `model/` of
`--model_from`, otherwise the stage's folder in this experiment.

`prepare_stage` opens a stage's folder for work: it takes the folder's lock (one process per stage
folder), refuses a folder made with other settings or inputs unless `--no_resume`, and records what
the stage starts from (`worldmodels.core.records`). `stage_status` says whether the stage is
complete.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import socket
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

from worldmodels.core import records
from worldmodels.core.artefacts import read_json, remove_temporaries, write_json
from worldmodels.core.errors import UserError
from worldmodels.core.executors import resolve_cores
from worldmodels.core.records import Inputs, Status
from worldmodels.core.settings import SETTINGS, extent, identity, recorded_identity, to_dict

_FROM = {"random_rollouts": "rollouts_from", "vision": "vision_from", "model": "model_from"}


def experiment_dir(settings, name: str | None = None) -> Path:
    return Path(settings.data_dir) / settings.game / (name or settings.experiment_name)


def stage_dir(settings, stage: str) -> Path:
    """The folder of `stage`'s outputs for these settings (following `--*_from`)."""
    source = getattr(settings, _FROM[stage]) if stage in _FROM else None
    return experiment_dir(settings, source) / stage


def is_shared(settings, stage: str) -> bool:
    """Whether `stage`'s folder belongs to another experiment (`--rollouts_from`, ...)."""
    source = getattr(settings, _FROM[stage]) if stage in _FROM else None
    return source is not None and source != settings.experiment_name


def _check_writable(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".probe-", suffix=".tmp"):
            pass
    except OSError as error:
        raise UserError(f"--data_dir {folder}: cannot write there ({error.strerror or error})") from error


# ------------------------------------------------------------------------------------------ the lock

_LOCKS: dict[Path, int] = {}


def lock_path(folder: Path) -> Path:
    """The lock of a stage folder sits beside it, so that `--no_resume` can delete the folder."""
    return folder.parent / f".{folder.name}.lock"


def lock_stage(folder: Path) -> None:
    """Take the stage folder's lock for this process (again: a no-op). A second process on the same
    folder is refused, naming the holder; the kernel drops the lock of a process that died, so a
    stale lock is taken over."""
    path = lock_path(folder)
    _check_writable(path.parent)
    key = path.resolve()
    if key in _LOCKS:
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise UserError(f"{folder}: in use by another run of this stage (process {holder}); wait for it to "
                        "end, or stop it") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()} on {socket.gethostname()}\n".encode(), 0)
    _LOCKS[key] = fd


def release_locks() -> None:
    """Release every stage lock this process holds (after a stage's run)."""
    while _LOCKS:
        os.close(_LOCKS.popitem()[1])


# ------------------------------------------------------------------------------ settings and records

def read_settings(path: Path, stage: str) -> dict:
    """A stage's `settings.json`: a JSON object of its settings. A malformed one is a UserError naming
    the file; a setting it lacks was added after it was written and takes its default."""
    recorded = read_json(path)
    if not isinstance(recorded, dict) or "game" not in recorded:
        raise UserError(f"{path}: not a {stage} stage's settings (expected a JSON object with its settings); "
                        f"rerun {stage}.py with --no_resume")
    return to_dict(SETTINGS[stage]()) | recorded


def prepare_stage(settings, stage: str, inputs: Mapping[str, Inputs] | None = None,
                  record: str = records.RECORD, resumable: bool = True) -> Path:
    """Open the stage's folder for work: lock it, check it, and record `settings.json` and the start.

    An existing folder resumes if its settings agree with these on everything that changes the
    stage's results and its inputs (`inputs`: what the stage reads) are as they were; otherwise this
    refuses, naming what differs, unless `--no_resume` asks to start over (the folder's previous
    outputs are then deleted). `resumable=False` (a stage that always rewrites its outputs whole, the
    test) does not refuse other inputs or extents.
    """
    folder = stage_dir(settings, stage)
    lock_stage(folder)
    digests = records.digest_inputs(inputs or {})
    recorded = folder / "settings.json"
    if settings.no_resume and folder.exists():
        shutil.rmtree(folder)
    elif recorded.exists():
        previous = recorded_identity(settings, read_settings(recorded, stage))
        differ = records.differences(previous, identity(settings))
        if differ:
            raise UserError(f"{recorded}: this folder was made with other settings ({', '.join(differ[:4])}); "
                            "pass --no_resume to start over or --experiment_name to use another folder")
        before = records.read_record(folder, record)
        if before is not None and resumable:
            changed = records.changed_inputs(before["inputs"], digests)
            if changed or records.went_further(before.get("extent", {}), extent(settings)):
                why = (f"{' and '.join(changed)} changed since it started" if changed else
                       f"it went further ({', '.join(records.differences(before['extent'], extent(settings)))})")
                raise UserError(f"{folder}: {why}; pass --no_resume to start over or --experiment_name to use "
                                "another folder")
    _check_writable(folder)
    for sub in [folder, *[p for p in folder.rglob("*") if p.is_dir()]]:
        remove_temporaries(sub)
    write_json(recorded, to_dict(settings))
    records.start(folder, identity(settings), extent(settings), digests, record,
                  resolve_cores(getattr(settings, "cores", 0)))
    return folder


def stage_threads(folder: Path, record: str = records.RECORD) -> int:
    """The compute threads of the stage in `folder`: `--cores` when it started, kept for its resumes.
    On some CPUs a product's or a convolution's last bits depend on how many threads share it, so a
    training resumed with another `--cores` keeps the count it started with and gives the numbers of
    an unbroken run; only the worker processes follow `--cores`."""
    return records.read_record(folder, record)["threads"]


def finish_stage(folder: Path, outputs: Sequence[str], record: str = records.RECORD,
                 keep_recorded: bool = False) -> None:
    """Record the stage's outputs as complete for the settings and inputs it started from."""
    records.finish(folder, outputs, record, keep_recorded)


def stage_status(settings, stage: str, inputs: Mapping[str, Inputs], outputs: Sequence[str],
                 sidecars: Sequence[str] = (), what: str = "this stage", record: str = records.RECORD) -> Status:
    """Whether `stage` is complete for these settings and for its inputs as they are now."""
    try:
        digests = records.digest_inputs(inputs)
    except UserError as error:
        return Status(False, str(error))
    return records.status(stage_dir(settings, stage), identity(settings), extent(settings), digests, outputs,
                          sidecars, what, record)


def recorded_settings_agree(settings, stage: str, ignore: tuple[str, ...] = ()) -> bool:
    """Whether the stage's folder has a `settings.json` that agrees with `settings` on everything that
    changes its results (a setting the file lacks had its default)."""
    recorded = stage_dir(settings, stage) / "settings.json"
    if not recorded.exists():
        return False
    previous = recorded_identity(settings, read_settings(recorded, stage))
    return all(previous[k] == v for k, v in identity(settings).items() if k not in ignore)


def upstream_settings(folder: os.PathLike, stage: str) -> dict:
    """The settings an upstream stage recorded in its folder; a missing stage is a UserError."""
    path = Path(folder) / "settings.json"
    if not path.exists():
        raise UserError(f"{folder}: no {stage} outputs here; run {stage}.py first (or set --{_FROM.get(stage, stage)})")
    return read_settings(path, stage)
