"""TensorBoard event files beside the CSV logs and the media, when `tensorboard` is installed.

Every stage folder that has a `log.csv` gets event files of its own (`events.out.tfevents.*`), so
`tensorboard --logdir data` shows every experiment, seed and stage side by side, each stage folder a
run. What goes in:

* each row of a `log.csv` as scalars, one per numeric column, at the step of its first column (the
  rollout, iteration, epoch or generation; `worldmodels.core.logs.CSVLog`);
* each PNG and GIF a stage writes under its `samples/` (the Vision's reconstructions, the Model's
  predictions and dreams, the controller's episodes) as an image, a GIF as a strip of up to
  `STRIP_FRAMES` of its frames, tagged by its name without the trailing number, at that number
  (`samples/dream_00002.gif` is `samples/dream` at step 2; `worldmodels.core.media`).

Optional (`pip install -e ".[tensorboard]"`): without `tensorboard`, or with `WORLDMODELS_TENSORBOARD=0`,
nothing is written and nothing is imported; the CSV logs and the PNGs stay the record. A run resumed
from a snapshot at step `S` purges its earlier events after `S` (`purge_step`), as its CSV log drops
those rows.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from worldmodels.core.cleanups import at_exit

STRIP_FRAMES = 16
_NUMBERED = re.compile(r"^(.*?)_(\d+)$")
_WRITERS: dict[Path, object] = {}


def enabled() -> bool:
    """Whether event files are written: `tensorboard` importable and not switched off."""
    return os.environ.get("WORLDMODELS_TENSORBOARD", "1") != "0" and _installed()


@functools.cache
def _installed() -> bool:
    """Whether `tensorboard` is importable (looked for once: every log row asks)."""
    return importlib.util.find_spec("tensorboard") is not None


def writer(folder: Path, purge_step: int | None = None):
    """This process's event writer for `folder` (a stage folder), or None when not `enabled()`."""
    if not enabled():
        return None
    folder = Path(folder).resolve()
    if folder not in _WRITERS or purge_step is not None:
        from torch.utils.tensorboard import SummaryWriter  # lazy: tensorboard is optional

        if folder in _WRITERS:
            _WRITERS.pop(folder).close()
        elif not _WRITERS:
            at_exit(close_all)
        _WRITERS[folder] = SummaryWriter(str(folder), purge_step=purge_step, flush_secs=10)
    return _WRITERS[folder]


def close_all() -> None:
    while _WRITERS:
        _WRITERS.popitem()[1].close()


def log_row(folder: Path, row: Mapping, step_column: str) -> None:
    """Row `row` of `folder`'s log.csv as scalars at the step of `step_column` (non-numbers skipped)."""
    board = writer(folder)
    if board is None:
        return
    step = _number(row.get(step_column))
    if step is None:
        return
    for key, value in row.items():
        number = _number(value)
        if key != step_column and number is not None:
            board.add_scalar(key, number, int(step))
    board.flush()


def log_media(path: Path, frames: np.ndarray) -> None:
    """The image `(H, W, 3)` or the frames `(T, H, W, 3)` just written to `path`, if it is under a stage
    folder's `samples/` (see the module's docstring)."""
    path = Path(path)
    if path.parent.name != "samples" or not enabled():
        return
    frames = np.asarray(frames)
    if frames.ndim == 4:
        picks = np.linspace(0, len(frames) - 1, min(STRIP_FRAMES, len(frames))).round().astype(int)
        frames = np.concatenate(list(frames[picks]), axis=1)  # one row of frames
    match = _NUMBERED.match(path.stem)
    tag, step = (match.group(1), int(match.group(2))) if match else (path.stem, 0)
    board = writer(path.parent.parent)
    board.add_image(f"samples/{tag}", frames, step, dataformats="HWC")
    board.flush()


def _number(value) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None
