"""The local executor: same results whatever the workers, and recovery from a killed worker."""

from __future__ import annotations

import os
import signal
from pathlib import Path

from worldmodels.core.executors import InlineExecutor, ProcessExecutor, make_executor, resolve_cores


def square(x: int) -> int:
    return x * x


def die_once(args: tuple[int, str]) -> int:
    """Kill this worker process the first time task 3 runs (a marker file remembers)."""
    x, marker = args
    if x == 3 and not Path(marker).exists():
        Path(marker).write_text("killed")
        os.kill(os.getpid(), signal.SIGKILL)
    return x * x


def test_results_do_not_depend_on_the_executor():
    tasks = list(range(20))
    inline = dict(InlineExecutor().map_unordered(square, tasks))
    with ProcessExecutor(2) as pool:
        pooled = dict(pool.map_unordered(square, tasks))
    assert inline == pooled == {i: i * i for i in tasks}


def test_a_killed_worker_has_its_task_recomputed(tmp_path):
    marker = str(tmp_path / "marker")
    with ProcessExecutor(2) as pool:
        results = dict(pool.map_unordered(die_once, [(i, marker) for i in range(8)]))
    assert Path(marker).exists()  # the worker really died
    assert results == {i: i * i for i in range(8)}


def test_cores_zero_means_all_and_one_task_needs_no_pool():
    assert resolve_cores(0) >= 1 and resolve_cores(3) == 3
    assert isinstance(make_executor(2, tasks=1), InlineExecutor)
    assert isinstance(make_executor(1), InlineExecutor)


def test_an_unreachable_cluster_fails_within_seconds_naming_the_address():
    import time

    import pytest

    from worldmodels.core.errors import UserError
    from worldmodels.core.executors import DaskExecutor

    pytest.importorskip("dask.distributed")
    start = time.monotonic()
    with pytest.raises(UserError, match=r"--cluster tcp://127.0.0.1:1: cannot reach the scheduler"):
        DaskExecutor("tcp://127.0.0.1:1", connect_timeout=2)
    assert time.monotonic() - start < 15


def test_a_local_dask_cluster_gives_the_same_results(tmp_path):
    import pytest

    pytest.importorskip("dask.distributed")
    from worldmodels.core.executors import DaskExecutor

    with DaskExecutor("local:2") as cluster:
        results = dict(cluster.map_unordered(square, list(range(12))))
        assert results == {i: i * i for i in range(12)}
        marker = str(tmp_path / "marker")
        recovered = dict(cluster.map_unordered(die_once, [(i, marker) for i in range(8)]))
    assert Path(marker).exists() and recovered == {i: i * i for i in range(8)}


def hang_once(args: tuple[int, str]) -> int:
    """Task 0 hangs (for a minute) the first time it runs (a marker file remembers)."""
    import time

    x, marker = args
    if x == 0 and not Path(marker).exists():
        Path(marker).write_text("hung")
        time.sleep(60)
    return x * x


def test_stragglers_limit_is_a_timeout_or_a_multiple_of_the_median():
    from worldmodels.core.executors import Stragglers

    assert Stragglers(timeout=2.5).limit([]) == 2.5
    assert Stragglers().limit([]) is None  # nothing measured yet: wait
    assert Stragglers(factor=3, minimum=1).limit([1.0, 2.0, 9.0]) == 6.0
    assert Stragglers(factor=3, minimum=10).limit([1.0]) == 10.0


def test_a_straggler_is_resubmitted_and_the_first_copy_wins(tmp_path):
    import time

    from worldmodels.core.executors import Stragglers

    marker = str(tmp_path / "marker")
    start = time.monotonic()
    with ProcessExecutor(2, stragglers=Stragglers(timeout=1.0)) as pool:
        results = dict(pool.map_unordered(hang_once, [(i, marker) for i in range(4)]))
        again = dict(pool.map_unordered(square, range(3)))  # the hung worker was replaced
    assert Path(marker).exists()  # the first copy really hung
    assert results == {i: i * i for i in range(4)} and again == {0: 0, 1: 1, 2: 4}
    assert time.monotonic() - start < 45  # not the 60 s of the hung copy


def test_a_dask_straggler_is_resubmitted(tmp_path):
    import time

    import pytest

    pytest.importorskip("dask.distributed")
    from worldmodels.core.executors import DaskExecutor, Stragglers

    marker = str(tmp_path / "marker")
    with DaskExecutor("local:2", stragglers=Stragglers(timeout=1.0)) as cluster:
        start = time.monotonic()
        results = dict(cluster.map_unordered(hang_once, [(i, marker) for i in range(4)]))
        assert time.monotonic() - start < 45
    assert Path(marker).exists() and results == {i: i * i for i in range(4)}


def test_a_sigterm_while_an_environment_is_built_waits_for_its_cleanup():
    """A worker terminated between starting an engine and registering its `close` would leave the
    engine running (holding the parent's pipes); `closed_at_exit` holds the signal until both are done."""
    import subprocess
    import sys

    script = """
import os, signal, time
from worldmodels.core import executors
signal.signal(signal.SIGTERM, executors._on_terminate)
class Engine:
    def close(self):
        print("closed", flush=True)
def build():
    os.kill(os.getpid(), signal.SIGTERM)  # the parent's terminate() arrives while the engine starts
    time.sleep(0.2)  # the Python handler has run by now
    print("built", flush=True)
    return Engine()
executors.closed_at_exit(build)
print("not reached", flush=True)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.stdout.split() == ["built", "closed"], done.stderr
    assert done.returncode == 128 + signal.SIGTERM
