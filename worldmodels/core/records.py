"""The stage record: what a stage's outputs were made from, and when they are complete.

Each stage folder holds, beside its `settings.json`, a `record.json` (`test/` one per agent):

    {"identity": {...},                       the settings that make the outputs what they are
     "extent":   {...},                       how far it went (epochs, episodes)
     "threads":  N,                           its compute threads, chosen when it started
     "inputs":   {LABEL: {"where": PATH, "files": N, "sha256": H}},   what the stage read
     "complete": true,                        false from the start until the outputs are written
     "outputs":  {NAME: {"sha256": H, "size": S, "mtime_ns": M}}}     the artefacts, relative names

`identity` holds the stage's identity settings, `extent` how far it went
(`worldmodels.core.settings.setting`: the epochs a Vision or Model trained, the episodes a test
played). An input is a group of upstream files (the rollouts, the latents, `vision.npz`, ...); its
digest is the sha256 of the names and sha256s of its files, read from the upstream's own record
when the file's size and mtime are as recorded there (so checking 10,000 rollouts costs 10,000
`stat` calls), else from the file's bytes.

A stage is complete when its record says complete, its identity and every input digest equal what
the settings and the upstream files give now, and every output is present with its recorded digest.
Its sidecars (plots, GIFs) are then regenerated from the artefacts when missing, without training.
`Status.stale` says that outputs exist but were made from other settings or inputs: the stage must
start over (`--no_resume`); `python -m worldmodels.run` does that and prints the reason.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from worldmodels.core.artefacts import read_json, write_json
from worldmodels.core.errors import UserError

RECORD = "record.json"
_CHUNK = 1 << 20


@dataclass(frozen=True)
class Inputs:
    """One group of files a stage reads: `names` relative to the upstream stage folder `where`."""

    where: Path
    names: tuple[str, ...]


@dataclass
class Status:
    """Whether a stage is complete for its settings and inputs, and if not, why.

    `stale`: outputs exist but were made from other settings or inputs (or are corrupt), so the stage
    must start over rather than resume. `missing`: sidecars to regenerate (when complete)."""

    complete: bool
    reason: str = ""
    stale: bool = False
    missing: list[str] = field(default_factory=list)


def record_path(folder: os.PathLike, name: str = RECORD) -> Path:
    return Path(folder) / name


def sha256_file(path: os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        while chunk := file.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def read_record(folder: os.PathLike, name: str = RECORD) -> dict | None:
    """The record in `folder`, or None where there is none; a malformed one is a UserError naming it."""
    path = record_path(folder, name)
    if not path.exists():
        return None
    record = read_json(path)
    if not (isinstance(record, dict) and isinstance(record.get("identity"), dict)
            and isinstance(record.get("inputs"), dict) and isinstance(record.get("outputs"), dict)):
        raise UserError(f"{path}: not a stage record (expected identity, inputs and outputs); "
                        "pass --no_resume to start the stage over")
    return record


def _recorded_entries(folder: Path) -> dict:
    """Every output entry recorded in `folder` (all its records: test/ has one per agent)."""
    entries: dict = {}
    for path in sorted(folder.glob("record*.json")):
        try:
            record = read_record(folder, path.name)
        except UserError:
            continue  # unreadable: its files are hashed from their bytes
        entries |= record["outputs"] if record else {}
    return entries


def file_entry(path: Path, known: Mapping | None = None) -> dict:
    """The record entry of a file: its sha256, reused from `known` while size and mtime agree."""
    stat = path.stat()
    if known and known.get("size") == stat.st_size and known.get("mtime_ns") == stat.st_mtime_ns:
        return dict(known)
    return {"sha256": sha256_file(path), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def digest_inputs(groups: Mapping[str, Inputs]) -> dict[str, dict]:
    """The digest of each input group as it is on disk now (a missing file is a UserError naming it)."""
    digests = {}
    for label, group in groups.items():
        recorded = _recorded_entries(group.where)
        digest = hashlib.sha256()
        for name in sorted(group.names):
            path = group.where / name
            if not path.is_file():
                raise UserError(f"{path}: not found; run the stage that writes it first")
            digest.update(f"{name}\0{file_entry(path, recorded.get(name))['sha256']}\n".encode())
        digests[label] = {"where": str(group.where), "files": len(group.names), "sha256": digest.hexdigest()}
    return digests


def start(folder: Path, identity: Mapping, extent: Mapping, inputs: Mapping[str, dict], name: str = RECORD,
          threads: int = 1) -> None:
    """Record that the stage starts (or resumes) on these settings and inputs: not complete yet. A
    resume keeps the compute threads the stage started with; a new record takes `threads`. The
    outputs recorded so far stay as a cache of their digests (an entry counts only while the file's
    size and mtime are as recorded)."""
    previous = read_record(folder, name)
    if previous is not None and isinstance(previous.get("threads"), int):
        threads = previous["threads"]
    write_json(record_path(folder, name), {"identity": dict(identity), "extent": dict(extent),
                                           "inputs": dict(inputs), "threads": threads, "complete": False,
                                           "outputs": previous["outputs"] if previous else {}})


def finish(folder: Path, outputs: Iterable[str], name: str = RECORD, keep_recorded: bool = False) -> None:
    """Record the stage's outputs (names relative to `folder`) as complete for the settings and inputs
    that `start` recorded. `keep_recorded`: also keep the recorded outputs of earlier runs that are
    still on disk unchanged (the rollouts of other `--offset`s)."""
    record = read_record(folder, name)
    if record is None:
        raise RuntimeError(f"{record_path(folder, name)}: finish() without start()")
    previous = _recorded_entries(folder)
    names = set(outputs)
    if keep_recorded:
        names |= {out for out, entry in record["outputs"].items()
                  if (folder / out).is_file() and file_entry(folder / out, entry) == entry}
    entries = {out: file_entry(folder / out, previous.get(out)) for out in sorted(names)}
    write_json(record_path(folder, name), record | {"complete": True, "outputs": entries})


def differences(recorded: Mapping, current: Mapping) -> list[str]:
    """`--key THERE there, HERE here` for each value that differs."""
    return [f"--{key} {recorded.get(key)} there, {value} here" for key, value in current.items()
            if recorded.get(key) != value]


def changed_inputs(recorded: Mapping, current: Mapping[str, dict]) -> list[str]:
    """The labels of the input groups whose files differ from the recorded ones (by content: a data
    folder moved elsewhere, or identical files in another folder, are the same inputs)."""
    return [label for label, digest in current.items()
            if {k: v for k, v in recorded.get(label, {}).items() if k != "where"}
            != {k: v for k, v in digest.items() if k != "where"}]


def went_further(recorded: Mapping, extent: Mapping) -> bool:
    """Whether the recorded extent passed the requested one somewhere (more epochs than asked for)."""
    return any(recorded.get(key, value) > value for key, value in extent.items())


def status(folder: Path, identity: Mapping, extent: Mapping, inputs: Mapping[str, dict], outputs: Sequence[str],
           sidecars: Sequence[str] = (), what: str = "this stage", name: str = RECORD) -> Status:
    """Whether the stage in `folder` is complete for `identity`, `extent` and `inputs` with these outputs.

    An extent larger than the recorded one continues the work (not stale); a smaller one, other
    identity settings or other inputs make the outputs stale. A missing or corrupt output is not
    stale: the stage's rerun rewrites it (from its snapshot where it has one). `what` names the
    stage's artefact in the reasons ("this Vision")."""
    record = read_record(folder, name)
    if record is None:
        return Status(False, "not started")
    differ = differences(record["identity"], identity)
    if differ:
        return Status(False, f"{what} was made with other settings ({', '.join(differ[:4])})", stale=True)
    changed = changed_inputs(record["inputs"], inputs)
    if changed:
        return Status(False, f"{' and '.join(changed)} changed since {what} was made", stale=True)
    recorded_extent = record.get("extent", {})
    if went_further(recorded_extent, extent):
        return Status(False, f"{what} went further ({', '.join(differences(recorded_extent, extent))})",
                      stale=True)
    if differences(recorded_extent, extent):
        return Status(False, f"{what} continues ({', '.join(differences(recorded_extent, extent))})")
    if not record["complete"]:
        return Status(False, "interrupted; it resumes")
    for out in outputs:
        entry, path = record["outputs"].get(out), folder / out
        if entry is None or not path.is_file():
            return Status(False, f"{path} is missing; it is written again")
        if file_entry(path, entry)["sha256"] != entry["sha256"]:
            return Status(False, f"{path} is not the file this stage wrote (changed or corrupt); it is written again")
    return Status(True, missing=[s for s in sidecars if not (folder / s).exists()])
