"""The error a user can cause, and how a stage reports it.

Every mistake a user can make (a missing or corrupt artefact, an unknown tag or flag value, a
setting that disagrees with the upstream stage, a full disk) raises `UserError` with one line that
names the file or flag and what was expected; a bad game name or game setup raises the games' own
`envs.errors.GameError`, the same kind of line. `report_errors` turns either into that line on
stderr and exit status 2 (README, "Artefacts"). An engine that crashed mid-episode is the games'
`EngineCrash`, which the executors replay.
"""

from __future__ import annotations

import functools
import multiprocessing
import os
import sys
from collections.abc import Callable
from typing import TypeVar

from envs.errors import EngineCrash, GameError
from worldmodels.core.cleanups import run_cleanups

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130

F = TypeVar("F", bound=Callable[..., object])


class UserError(Exception):
    """An error the user can fix; its message is one line naming the file, flag or value."""


USER_ERRORS = (UserError, GameError)  # what a user can fix: each is one line and exit status 2

__all__ = ["EXIT_INTERRUPTED", "EXIT_USER_ERROR", "USER_ERRORS", "EngineCrash", "GameError", "UserError",
           "report_errors"]


def report_errors(main: F) -> F:
    """Decorate a stage's command-line entry point: a `UserError` or `GameError` becomes one line and
    exit 2, Ctrl-C a short note and exit 130 (artefacts are written atomically, so nothing is
    half-written)."""

    @functools.wraps(main)
    def wrapper(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except USER_ERRORS as error:
            print(f"error: {error}", file=sys.stderr)
            sys.exit(EXIT_USER_ERROR)
        except KeyboardInterrupt:
            print("\ninterrupted: completed artefacts are kept; rerun the same command to resume",
                  file=sys.stderr)
            _exit_now(EXIT_INTERRUPTED)
        except BrokenPipeError:  # the output's reader left (`| head`): stop quietly, as a shell tool does
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
            sys.exit(1)

    return wrapper  # type: ignore[return-value]


def _exit_now(code: int) -> None:
    """Exit after Ctrl-C without the interpreter's shutdown, which joins a process pool's threads and
    queues and can hang once its workers were terminated mid-task (seen about once in eight Ctrl-Cs).
    Every `with` block has closed by now and artefacts are atomic; the in-process engines' cleanups
    and any child still alive are seen to here."""
    run_cleanups()
    for child in multiprocessing.active_children():
        child.terminate()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
