"""One interface for running independent tasks: in this process, in local worker processes, or
(with `--cluster`, stage 4) on a Dask cluster.

A task is a picklable function and argument that carries its own seeds, so a result never depends
on which worker ran it. `map_unordered` yields `(index, result)` as tasks complete. A worker process
that dies (killed, out of memory) takes only its current task with it: the pool is rebuilt and the
unfinished tasks are resubmitted.

With a `Stragglers` policy (stage 4's `--straggler_timeout`), a task that is still running at the
tail of a batch, when workers are idle, for longer than the policy allows gets a second copy on an
idle worker, and whichever copy finishes first is used: the copies compute the same result, since a
task carries its own seeds. One slow or hung machine then no longer holds up a generation.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import signal
import statistics
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from worldmodels.core.cleanups import at_exit, run_cleanups
from worldmodels.core.errors import EngineCrash, UserError

# One BLAS/OpenMP thread per worker: the parallelism is across workers (thesis 3.1.1).
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def resolve_cores(cores: int) -> int:
    """`--cores N`: N workers, 0 meaning all available cores."""
    return available_cores() if cores == 0 else cores


_HOLDING = 0
_HELD_SIGNAL: int | None = None


@contextlib.contextmanager
def holding_termination() -> Iterator[None]:
    """Hold off a worker's SIGTERM until the block ends: a block that builds something with a
    cleanup (`make_env` starting ViZDoom's engine, then `at_exit(env.close)`) is not cut between
    the two, which would leave the engine running, holding the parent's output pipes."""
    global _HOLDING
    _HOLDING += 1
    try:
        yield
    finally:
        _HOLDING -= 1
        if not _HOLDING and _HELD_SIGNAL is not None:
            _on_terminate(_HELD_SIGNAL, None)


def closed_at_exit(build: Callable[[], Any]) -> Any:
    """`build()`, whose result's `close()` runs when this process ends (`at_exit`); a worker's SIGTERM
    is held off between the two (`holding_termination`). For a worker's environments."""
    with holding_termination():
        built = build()
        at_exit(built.close)
    return built


def replayed_after_a_crash(play: Callable[[], Any], drop: Callable[[], None], what: str, warn: list | None = None):
    """`play()`, once more with a fresh engine if its engine crashed (`EngineCrash`: killed, out of
    memory): `drop()` closes and forgets the environment so that the replay builds a new one. A task
    carries its seeds, so the replay gives the same result; a second crash is a UserError naming
    `what`. The first crash's message is appended to `warn` when given."""
    try:
        return play()
    except EngineCrash as error:
        drop()
        try:
            result = play()
        except EngineCrash as again:
            drop()
            raise UserError(f"{what}: {again}, again after a retry with a fresh engine; completed work is kept, "
                            "rerun to resume") from again
        if warn is not None:
            warn.append(f"{what}: {error}; replayed it with a fresh engine")
        return result


def _on_terminate(signum, frame) -> None:
    global _HELD_SIGNAL
    if _HOLDING:
        _HELD_SIGNAL = signum  # acted on when the holding block ends
        return
    run_cleanups()
    os._exit(128 + signum)


def _exit_with(parent: int) -> None:
    """Terminate this worker once `parent` is gone: a worker whose parent was killed with -9 would
    finish its task and then wait for the next one forever, holding the parent's output pipes (a
    `| tee` hangs) and its engines. SIGTERM, so that its handler closes them on the main thread."""
    while os.getppid() == parent:
        time.sleep(POLL_SECONDS)
    os.kill(os.getpid(), signal.SIGTERM)


def _init_worker(parent: int) -> None:
    # Ctrl-C is the parent's to handle; a worker interrupted mid-task would only print a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_terminate)
    threading.Thread(target=_exit_with, args=(parent,), name="exit-with-parent", daemon=True).start()
    try:
        import torch  # lazy: the executors need no torch themselves; a worker's tasks may

        torch.set_num_threads(1)
    except ImportError:
        pass


@dataclass(frozen=True)
class Stragglers:
    """When a running task counts as a straggler: `timeout` seconds in the tail of a batch, or, when
    `timeout` is None, `factor` times the median task so far but at least `minimum` seconds."""

    timeout: float | None = None
    factor: float = 3.0
    minimum: float = 10.0

    def limit(self, durations: list[float]) -> float | None:
        if self.timeout is not None:
            return self.timeout
        return max(self.minimum, self.factor * statistics.median(durations)) if durations else None


class _Timed:
    """`fn` that also returns how long it ran (picklable, for the worker processes)."""

    def __init__(self, fn: Callable):
        self.fn = fn

    def __call__(self, task):
        start = time.perf_counter()
        result = self.fn(task)
        return time.perf_counter() - start, result


POLL_SECONDS = 0.5


def _speculative(pending: dict[int, Any], fn: Callable, submit: Callable, wait_first: Callable,
                 workers: int, stragglers: Stragglers, copies: dict) -> Iterator[tuple[int, Any]]:
    """Run `pending` (index -> task, emptied as results come) through `submit(fn, task) -> future`,
    yielding `(index, result)` once per index; a task in the tail (no more pending tasks than
    workers) for longer than `stragglers` allows gets one more copy. `copies` (future -> index)
    is left holding every submitted future, so the caller can cancel the losers."""
    timed = _Timed(fn)
    copies.update({submit(timed, task): index for index, task in pending.items()})
    count = dict.fromkeys(pending, 1)
    durations: list[float] = []
    tail_since: dict[int, float] = {}
    waiting = set(copies)
    while pending:
        done, waiting = wait_first(waiting, POLL_SECONDS)
        for future in done:
            index = copies[future]
            if index in pending:  # the first copy to finish; a later one is ignored
                seconds, result = future.result()
                durations.append(seconds)
                del pending[index]
                yield index, result
        if len(pending) > workers:
            continue
        now, limit = time.monotonic(), stragglers.limit(durations)
        for index in pending:
            since = tail_since.setdefault(index, now)
            if limit is not None and count[index] < 2 and now - since > limit:
                future = submit(timed, pending[index])
                copies[future], count[index] = index, 2
                waiting.add(future)


class InlineExecutor:
    """Runs tasks one after another in this process (`--cores 1`)."""

    workers = 1

    def map_unordered(self, fn: Callable, tasks: Iterable) -> Iterator[tuple[int, Any]]:
        for index, task in enumerate(tasks):
            yield index, fn(task)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ProcessExecutor:
    """A pool of `workers` spawned processes with one BLAS thread each."""

    def __init__(self, workers: int, max_restarts: int = 3, stragglers: Stragglers | None = None):
        self.workers = workers
        self.max_restarts = max_restarts
        self.stragglers = stragglers
        self._pool: cf.ProcessPoolExecutor | None = None

    def _start(self) -> cf.ProcessPoolExecutor:
        saved = {name: os.environ.get(name) for name in _THREAD_VARIABLES}
        os.environ.update({name: "1" for name in _THREAD_VARIABLES})
        try:
            # Spawned workers inherit the environment as it is now, not this process's threads.
            pool = cf.ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                          initializer=_init_worker, initargs=(os.getpid(),))
            # Start the workers while the variables are set (the pool spawns them lazily).
            list(pool.map(int, range(self.workers)))
        finally:
            for name, value in saved.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value
        return pool

    def map_unordered(self, fn: Callable, tasks: Iterable) -> Iterator[tuple[int, Any]]:
        pending = dict(enumerate(tasks))
        restarts = 0
        while pending:
            if self._pool is None:
                self._pool = self._start()
            try:
                if self.stragglers is None:
                    futures = {self._pool.submit(fn, task): index for index, task in pending.items()}
                    for future in cf.as_completed(futures):
                        index = futures[future]
                        result = future.result()
                        del pending[index]
                        yield index, result
                else:
                    copies: dict = {}
                    yield from _speculative(pending, fn, self._pool.submit, _wait_first, self.workers,
                                            self.stragglers, copies)
                    if not all(future.done() for future in copies):
                        self._terminate()  # a losing copy still runs (perhaps hung): free its worker
            except BrokenProcessPool:
                # A worker died; results already yielded stand, the rest are recomputed.
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None
                restarts += 1
                if restarts > self.max_restarts:
                    raise RuntimeError(f"worker processes died {restarts} times; giving up") from None
            except BaseException:
                self._terminate()
                raise

    def _terminate(self) -> None:
        if self._pool is None:
            return
        processes = list(getattr(self._pool, "_processes", {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(timeout=5)
        self._pool = None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is not None:
            self._terminate()
        self.close()


def _wait_first(futures, timeout: float):
    return cf.wait(futures, timeout=timeout, return_when=cf.FIRST_COMPLETED)


class DaskExecutor:
    """Tasks on a Dask cluster (`--cluster tcp://HOST:PORT`), or on one it starts (`--cluster local:N`).

    The thesis spread the evaluations of a generation over 12 machines with a home-made TCP
    dispatcher (3.1.4.1); Dask does that job here. A worker that dies has its tasks recomputed by
    the scheduler, and results are yielded only once complete, so a generation is never scored from
    a partial set of episodes.
    """

    def __init__(self, address: str, connect_timeout: float = 10.0, stragglers: Stragglers | None = None):
        self.stragglers = stragglers
        try:
            from dask.distributed import Client, LocalCluster  # lazy: dask is optional (the cluster extra)
        except ImportError as error:
            raise UserError(f"--cluster {address}: needs Dask; pip install -e \".[cluster]\"") from error
        self.cluster = None
        if address.startswith("local:"):
            try:
                workers = int(address.split(":", 1)[1])
            except ValueError:
                raise UserError(f"--cluster {address}: expected local:N with N workers") from None
            self.cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                        dashboard_address=None)
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(address, timeout=f"{connect_timeout}s")
            except (OSError, TimeoutError) as error:
                raise UserError(f"--cluster {address}: cannot reach the scheduler ({error})") from None
        self.workers = max(1, len(self.client.scheduler_info()["workers"]))

    def map_unordered(self, fn: Callable, tasks: Iterable) -> Iterator[tuple[int, Any]]:
        from dask.distributed import as_completed, wait  # lazy: dask is optional (the cluster extra)

        if self.stragglers is None:
            futures = {self.client.submit(fn, task, pure=False): index for index, task in enumerate(tasks)}
            try:
                for future in as_completed(futures):
                    yield futures[future], future.result()
            finally:
                self.client.cancel(list(futures))
            return

        def submit(timed, task):
            return self.client.submit(timed, task, pure=False)

        def wait_first(futures, timeout):
            try:
                done = wait(list(futures), timeout=timeout, return_when="FIRST_COMPLETED")
            except TimeoutError:
                return set(), futures
            return set(done.done), set(done.not_done)

        copies: dict = {}
        workers = max(1, len(self.client.scheduler_info()["workers"]))
        try:
            yield from _speculative(dict(enumerate(tasks)), fn, submit, wait_first, workers, self.stragglers, copies)
        finally:
            self.client.cancel(list(copies))

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def make_executor(cores: int, tasks: int | None = None, cluster: str | None = None,
                  stragglers: Stragglers | None = None):
    """The executor for `--cores` (never more workers than tasks), or for `--cluster`; `stragglers`
    resubmits slow tasks (only for tasks that may safely run twice: they write no files)."""
    if cluster:
        return DaskExecutor(cluster, stragglers=stragglers)
    workers = resolve_cores(cores)
    if tasks is not None:
        workers = max(1, min(workers, tasks))
    return InlineExecutor() if workers == 1 else ProcessExecutor(workers, stragglers=stragglers)
