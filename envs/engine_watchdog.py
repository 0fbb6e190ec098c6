"""A watchdog that kills a process's game engines once it is gone, however it died.

ViZDoom's engine is a process of its own, forked by a native thread of the `vizdoom` binding, so
`prctl(PR_SET_PDEATHSIG)` cannot be set in it, and it outlives a stage killed with -9 for minutes,
holding the stage's output pipes (a `| tee` hangs). `watch(marker)` tells a tiny helper process
(started once per process, in a session of its own so that a Ctrl-C at the terminal does not reach
it) about a string that only one engine's command line holds (its private config folder). The
helper reads a pipe from this process: its end of file means this process has exited, and the
helper then kills every process whose command line holds a marker still watched, removes their
shared memory and the marker folders, and exits. Linux only (it reads /proc); elsewhere a no-op.

    python -I -S envs/engine_watchdog.py   # the helper itself, reading markers from stdin
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time

_HELPER: subprocess.Popen | None = None
_HELPER_OF = 0  # the pid that started it (a forked child needs its own)


def watch(marker: str) -> None:
    """Kill the processes whose command line holds `marker` when this process exits."""
    _send(f"+{marker}\n")


def forget(marker: str) -> None:
    """`marker`'s engine was closed normally: nothing to do for it any more."""
    _send(f"-{marker}\n")


def _send(line: str) -> None:
    global _HELPER, _HELPER_OF
    if not os.path.isdir("/proc"):
        return
    if _HELPER is None or _HELPER_OF != os.getpid():
        _HELPER = subprocess.Popen([sys.executable, "-I", "-S", os.path.abspath(__file__)], stdin=subprocess.PIPE,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd="/",
                                   start_new_session=True, text=True)
        _HELPER_OF = os.getpid()
    with contextlib.suppress(OSError):  # a helper killed by hand: the engines lose their guard only
        _HELPER.stdin.write(line)
        _HELPER.stdin.flush()


def _command_lines() -> dict[int, list[str]]:
    found = {}
    for name in os.listdir("/proc"):
        with contextlib.suppress(OSError, ValueError):
            with open(f"/proc/{name}/cmdline", "rb") as file:
                found[int(name)] = file.read().decode(errors="replace").split("\0")
    return found


def _kill_engines(markers: set[str]) -> None:
    import glob
    import shutil

    for pid, args in _command_lines().items():
        if pid != os.getpid() and any(marker in arg for marker in markers for arg in args):
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)  # the engine ignores SIGTERM while it waits for its controller
            # ViZDoom's shared memory and message queues (about 10 MB in /dev/shm) are named after
            # the instance id on the engine's command line; only its controller would remove them.
            for i, arg in enumerate(args[:-1]):
                if arg == "+viz_instance_id" and args[i + 1].isalnum():
                    for path in glob.glob(f"/dev/shm/ViZDoom*{args[i + 1]}"):
                        with contextlib.suppress(OSError):
                            os.unlink(path)
    for marker in markers:
        if os.path.isabs(marker) and os.path.isdir(marker):
            shutil.rmtree(marker, ignore_errors=True)


def _serve() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    markers: set[str] = set()
    for line in sys.stdin:  # until the watched process has exited (its end of the pipe closed)
        marker = line.rstrip("\n")
        if marker.startswith("+"):
            markers.add(marker[1:])
        elif marker.startswith("-"):
            markers.discard(marker[1:])
    if markers:
        _kill_engines(markers)
        time.sleep(0.3)
        _kill_engines(markers)  # an engine that was still being forked (not yet exec'd) a moment ago


if __name__ == "__main__":
    _serve()
