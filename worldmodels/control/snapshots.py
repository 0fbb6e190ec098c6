"""Snapshots of the Controller's evolution: everything needed to resume it exactly (thesis 3.1.4).

`controller/snapshot_GGGGG.npz`, after generation `GGGGG`: each CMA-ES's complete state (under
`PREFIX/`, for example `cma/` for the single controller and `cma0/`, `cma1/` for Pommerman's pair),
the curriculum, the history of the generations' rows, and whatever else the stage keeps (the pair's
frozen opponent). The last `KEEP_SNAPSHOTS` are kept; a resumed run continues bit for bit as the
unbroken run would have.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

from worldmodels.control.cmaes import CMAES
from worldmodels.control.curriculum import Curriculum
from worldmodels.core.artefacts import Field, load_npz, save_npz
from worldmodels.core.errors import UserError

SNAPSHOT = re.compile(r"snapshot_(\d{5})\.npz$")
KEEP_SNAPSHOTS = 2


class Snapshot(NamedTuple):
    optimizers: list[CMAES]  # in the order of the prefixes
    curriculum: Curriculum
    history: list[dict]
    arrays: dict  # the whole file, for the stage's own entries


def latest_snapshot(folder: Path) -> Path | None:
    """The snapshot of the latest generation in `folder`, if any."""
    snapshots = sorted(p for p in folder.glob("snapshot_*.npz") if SNAPSHOT.search(p.name))
    return snapshots[-1] if snapshots else None


def save_snapshot(folder: Path, optimizers: dict[str, CMAES], curriculum: Curriculum, history: list[dict],
                  settings, extra: dict[str, np.ndarray] | None = None) -> Path:
    """Write the snapshot of the generation the (first) optimizer has reached, and drop the older ones
    but the last `KEEP_SNAPSHOTS`. `optimizers`: prefix -> CMA-ES; `extra`: more arrays to keep."""
    generation = next(iter(optimizers.values())).generation
    path = folder / f"snapshot_{generation:05d}.npz"
    arrays = {f"{prefix}/{key}": value for prefix, es in optimizers.items() for key, value in es.state_arrays().items()}
    arrays |= extra or {}
    arrays["curriculum"] = np.asarray(json.dumps(dataclasses.asdict(curriculum)))
    arrays["history"] = np.asarray(json.dumps(history))
    save_npz(path, arrays, dataclasses.asdict(settings))
    for old in sorted(folder.glob("snapshot_*.npz"))[:-KEEP_SNAPSHOTS]:
        old.unlink()
    return path


def load_snapshot(path: Path, prefixes: tuple[str, ...], parameters: int, what: str,
                  fields: dict[str, Field] | None = None) -> Snapshot:
    """Read a snapshot of the CMA-ES under `prefixes`, each over `parameters` parameters; `what` names
    the kind of snapshot in the errors, `fields` the stage's own entries to check."""
    data = load_npz(path, fields)
    try:
        optimizers = [CMAES.from_state_arrays({k[len(prefix) + 1:]: v for k, v in data.items()
                                               if k.startswith(f"{prefix}/")}) for prefix in prefixes]
    except ValueError as error:
        raise UserError(f"{path}: not {what} ({error})") from error
    if any(es.n != parameters for es in optimizers):
        per = " per member" if len(prefixes) > 1 else ""
        raise UserError(f"{path}: a snapshot of {optimizers[0].n} parameters{per}, but these settings need "
                        f"{parameters}; pass --no_resume to start over")
    return Snapshot(optimizers, Curriculum(**json.loads(str(data["curriculum"]))), json.loads(str(data["history"])),
                    data)
