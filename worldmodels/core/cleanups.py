"""What must run when this process ends: the registry of cleanups (an engine's `close`).

Both the executors (a worker's SIGTERM) and `report_errors` (Ctrl-C) run them, so the registry is a
module of its own below the two.
"""

from __future__ import annotations

import atexit
import contextlib
from collections.abc import Callable

_CLEANUPS: list[Callable[[], None]] = []


def at_exit(cleanup: Callable[[], None]) -> None:
    """Run `cleanup` when this process ends, normally or (in a worker) by SIGTERM from the parent.

    Environments register their `close` here: ViZDoom's engine is a process of its own that
    outlives a worker that dies without closing it.
    """
    if not _CLEANUPS:
        atexit.register(run_cleanups)
    _CLEANUPS.append(cleanup)


def run_cleanups() -> None:
    while _CLEANUPS:
        with contextlib.suppress(Exception):
            _CLEANUPS.pop()()
