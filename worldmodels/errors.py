"""The one error type a user can cause, and how a stage reports it.

Every mistake a user can make (a missing or corrupt artefact, an unknown tag, game or flag value, a
setting that disagrees with the upstream stage, a full disk) raises `UserError` with one line that
names the file or flag and what was expected; `report_errors` turns it into that line on stderr and
exit status 2 (CONTRACT.md, "Errors").
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import TypeVar

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130

F = TypeVar("F", bound=Callable[..., object])


class UserError(Exception):
    """An error the user can fix; its message is one line naming the file, flag or value."""


class EngineCrash(RuntimeError):
    """A game's engine, a process of its own (ViZDoom's), died or broke mid-episode (killed, out of
    memory): the episode can be replayed from its seed with a fresh engine."""


def report_errors(main: F) -> F:
    """Decorate a stage's command-line entry point: a `UserError` becomes one line and exit 2,
    Ctrl-C a short note and exit 130 (artefacts are written atomically, so nothing is half-written)."""

    @functools.wraps(main)
    def wrapper(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except UserError as error:
            print(f"error: {error}", file=sys.stderr)
            sys.exit(EXIT_USER_ERROR)
        except KeyboardInterrupt:
            print("\ninterrupted: completed artefacts are kept; rerun the same command to resume",
                  file=sys.stderr)
            _exit_now(EXIT_INTERRUPTED)
        except BrokenPipeError:  # the output's reader left (`| head`): stop quietly, as a shell tool does
            import os

            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
            sys.exit(1)

    return wrapper  # type: ignore[return-value]


def _exit_now(code: int) -> None:
    """Exit after Ctrl-C without the interpreter's shutdown, which joins a process pool's threads and
    queues and can hang once its workers were terminated mid-task (seen about once in eight Ctrl-Cs).
    Every `with` block has closed by now and artefacts are atomic; the in-process engines' cleanups
    and any child still alive are seen to here."""
    import multiprocessing
    import os

    from worldmodels.executors import run_cleanups

    run_cleanups()
    for child in multiprocessing.active_children():
        child.terminate()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
