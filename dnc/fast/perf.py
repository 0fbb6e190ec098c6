"""Optional, process-wide settings that make the DNC faster on the CPU, and a count of what
autograd keeps for backward.

The DNC allocates a few large tensors per step (the `[B, N, N]` link and its gradient). glibc
returns such blocks to the kernel on `free` and maps fresh, zero-filled pages on the next
allocation, so every step pays page faults that cost several times the arithmetic
(`python bench/bench_dnc.py --no_tune_allocator` shows the difference). `tune_allocator()` asks glibc to
keep freed blocks of up to 32 MiB for reuse. It changes the whole process's `malloc`, so it is
opt-in: the benchmark and `python -m dnc.tasks` call it; library users may.

`GOMP_SPINCOUNT`: torch's CPU builds run their parallel regions on GNU OpenMP, whose idle workers
spin about 300,000 times before they sleep. The DNC's big Numba kernels run on threads of their
own (Numba's OpenMP layer, a second GNU OpenMP runtime, or a pool of Python threads; see
`dnc.fast.threads.KERNEL_THREADS`), which the spinning workers then crowd off the cores; with
`GOMP_SPINCOUNT=10000` the workers of both runtimes sleep sooner. libgomp reads it
once, when torch is imported, so it must be in the environment before: the benchmark sets it,
`python -m dnc.tasks` restarts itself with it (`with_openmp_spincount`), and a user may export it
(an explicit value, libgomp's default included, is always kept). It helps the big dense DNC and
can slow an LSTM by as much (`GOMP_SPINCOUNT=300000 python bench/bench_dnc.py` against the
default), so the stages leave it to the user (docs/dnc.md).

`count_saved()` counts the bytes of the tensors autograd saves for backward while a graph is built
(the benchmark's activation memory, and the tests of `memory_checkpoint`). A `MemoryTape` installs
its own saved-tensor hooks, which hide what it lets through from any outer hooks, so it reports
those tensors here itself (`note_saved`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import threading
from contextlib import contextmanager

import torch

OPENMP_SPINCOUNT = "10000"
"""The `GOMP_SPINCOUNT` the DNC's entry points ask for (see the module docstring)."""

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD_MAX = 32 * 1024 * 1024  # glibc's upper limit on 64-bit systems


def tune_allocator() -> bool:
    """Keep freed blocks below 32 MiB in the heap for reuse (glibc only). Returns whether it applied."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX)
        ok &= libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30)
        return bool(ok)
    except (OSError, AttributeError):
        return False


def with_openmp_spincount() -> None:
    """Restart this process, with the command line it was started with (`sys.orig_argv`, the
    interpreter's own options included), with `GOMP_SPINCOUNT` set, unless it is set already or
    this is not Linux. Call it first thing in a `__main__` block; it returns only if nothing was to
    be done (then the process runs on as it is)."""
    if "GOMP_SPINCOUNT" in os.environ or not sys.platform.startswith("linux"):
        return
    env = dict(os.environ, GOMP_SPINCOUNT=OPENMP_SPINCOUNT)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, sys.orig_argv, env)


_COUNT = threading.local()


def note_saved(tensor: torch.Tensor) -> None:
    """Add `tensor`'s storage to the innermost running `count_saved()` on this thread, if any."""
    seen = getattr(_COUNT, "seen", None)
    if seen is None:
        return
    try:
        storage = tensor.untyped_storage()
    except (RuntimeError, NotImplementedError):  # e.g. sparse or meta tensors: nothing to count
        return
    seen.setdefault(storage.data_ptr(), storage.nbytes())


class SavedBytes:
    """The result of `count_saved`: `nbytes`, the distinct storages saved, excluded ones left out."""

    def __init__(self, exclude):
        self.seen: dict[int, int] = {}
        self._exclude = {t.untyped_storage().data_ptr() for t in exclude}

    @property
    def nbytes(self) -> int:
        return sum(n for ptr, n in self.seen.items() if ptr not in self._exclude)


@contextmanager
def count_saved(exclude=()):
    """Count the bytes autograd keeps for backward of the graph built in the `with` body.

    Counts each distinct storage once (views and the same tensor saved by several operations share
    one), and leaves out the storages of the tensors in `exclude` (a model's parameters, which
    backward also holds but which are not activations). Yields a `SavedBytes`; read its `nbytes`
    after the body.
    """
    result = SavedBytes(exclude)
    outer = getattr(_COUNT, "seen", None), getattr(_COUNT, "pack", None)
    _COUNT.seen = result.seen

    def pack(tensor):
        note_saved(tensor)
        return tensor

    _COUNT.pack = pack
    try:
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
            yield result
    finally:
        _COUNT.seen, _COUNT.pack = outer


def counting_pack_hook():
    """The pack hook of the innermost running `count_saved()` on this thread, or None."""
    return getattr(_COUNT, "pack", None)
