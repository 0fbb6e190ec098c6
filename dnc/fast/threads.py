"""How the fast layer's Numba kernels share the CPU's threads, and survive a fork.

`run(name, *arrays)` calls kernel `name` of `dnc.fast.kernels` on as many threads as
`torch.get_num_threads()` and the batch allow, as `KERNEL_THREADS` says: the samples of a batch
are independent, so a batch can be shared among threads, each sample computed whole by one thread
with the same machine code (the same bits on any thread count). `use_kernels(t)` says whether a
tensor can go to the kernels at all (CPU, float32 or float64, Numba importable); where it cannot,
the Functions of `dnc.fast` use batched torch operations.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

try:  # the fused CPU kernels; without Numba the fast layer runs batched torch operations
    from . import kernels
except ImportError:  # pragma: no cover
    kernels = None

KERNEL_THREADS = "auto"
"""How a kernel call with a batch of two or more uses `torch.get_num_threads()` threads:

* `"numba"`: the kernels of `kernels.PARALLEL` run their `parallel=True` builds on Numba's
  threads, the batch shared among them; the kernels without a parallel build split on the pool
  as in `"pool"` (the link's forward and the usage and allocation at large batches: the dream's
  and the Model's biggest serial calls), and the others, which are small, run serially;
* `"pool"`: from `SPLIT_MIN_ELEMENTS` on, the batch is split into contiguous parts, the first run
  on the calling thread and the others on a pool of Python threads (the kernels release the GIL);
* `"serial"`: one thread;
* `"auto"` (the default): `"numba"` where Numba's threading layer is OpenMP, else `"pool"`.

Each choice gives the same bits on any number of threads (tested): the pool runs the serial builds
on every part, and a parallel build runs each sample with the same machine code whichever thread
takes it. The serial and parallel builds are separate `fastmath` compilations, which LLVM may
vectorise differently for some CPUs (an ulp apart in a few entries); a training stage therefore
keeps its thread count for its resumes. Numba's OpenMP threads are the default because the pool's
hand-off wakes a sleeping thread at every call (docs/dnc.md, "Threads", has the paired figures and
the command). A child forked after Numba's OpenMP threads started uses the pool: GNU OpenMP does
not survive a fork."""

SPLIT_MIN_ELEMENTS = {
    "link_forward": 1 << 20, "link_backward": 1 << 20, "usage_allocation_forward": 1 << 16,
    "sparse_mix_forward": 1 << 18, "sparse_mix_backward": 1 << 18,
    "erase_write_forward": 1 << 21, "erase_write_backward": 1 << 21,
}
"""With `KERNEL_THREADS = "pool"`, or `"numba"` for a kernel without a parallel build: the size
(elements of its first array) from which a kernel splits its batch across threads; the kernels
not named here never split. Handing a part to a pool
thread costs a few tenths of a millisecond (waking the other core), so only calls that take longer
than that gain: the dense link at N = 256 and up, the usage and allocation from a batch of 256 at
N = 256 (the dream's), the erase-and-write and the sparse directional mix from N = 1024
(`python bench/bench_dnc.py --kernel_threads pool`)."""

_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0
_NUMBA_OPENMP: bool | None = None  # whether Numba's threading layer is OpenMP (None: not started yet)
_NUMBA_STARTED = False  # whether Numba's threads have run in this process
_NUMBA_FORKED = False  # whether this process was forked from one whose Numba threads had run


def _after_fork_in_child() -> None:
    """A forked child has none of its parent's threads: a fresh pool, and no Numba threads if the
    parent's had started (GNU OpenMP would hang or abort)."""
    global _POOL, _POOL_SIZE, _NUMBA_FORKED
    _POOL, _POOL_SIZE = None, 0
    _NUMBA_FORKED = _NUMBA_FORKED or _NUMBA_STARTED


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def kernel_threading() -> str:
    """`KERNEL_THREADS` resolved: `"numba"`, `"pool"` or `"serial"`."""
    global _NUMBA_OPENMP, _NUMBA_STARTED
    mode = KERNEL_THREADS
    if mode not in ("auto", "numba", "pool", "serial"):
        raise ValueError(f"dnc.fast.threads.KERNEL_THREADS must be 'auto', 'numba', 'pool' or 'serial', got {mode!r}")
    if mode in ("auto", "numba") and _NUMBA_FORKED:
        return "pool"
    if mode == "auto":
        if _NUMBA_OPENMP is None:
            _NUMBA_STARTED = True
            _NUMBA_OPENMP = kernels.threading_layer() == "omp"
        return "numba" if _NUMBA_OPENMP else "pool"
    return mode


def use_kernels(t: torch.Tensor) -> bool:
    """Whether the fused Numba kernels can take `t` (CPU, float32 or float64, Numba importable)."""
    return kernels is not None and t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)


def run(name: str, *args) -> None:
    """Run kernel `name` on `args` (numpy arrays with the batch first, and scalars), on as many
    threads as `torch.get_num_threads()` and the batch allow, as `KERNEL_THREADS` says."""
    global _POOL, _POOL_SIZE, _NUMBA_STARTED
    kernel = kernels.KERNELS[name]
    big = args[0]
    threads = min(torch.get_num_threads(), big.shape[0])
    mode = kernel_threading() if threads > 1 else "serial"
    if mode == "numba" and name in kernels.PARALLEL_KERNELS:
        _NUMBA_STARTED = True
        kernels.run_parallel(name, threads, *args)
        return
    split_from = SPLIT_MIN_ELEMENTS.get(name)
    if mode == "serial" or split_from is None or big.size < split_from:
        kernel(*args)
        return
    if _POOL is None or _POOL_SIZE != threads - 1:
        if _POOL is not None:
            _POOL.shutdown(wait=True)
        _POOL, _POOL_SIZE = ThreadPoolExecutor(threads - 1, thread_name_prefix="dnc-kernel"), threads - 1
    bounds = np.linspace(0, big.shape[0], threads + 1).astype(int)
    parts = [[a[lo:hi] if isinstance(a, np.ndarray) and a.shape[0] == big.shape[0] else a for a in args]
             for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]
    futures = [_POOL.submit(kernel, *part) for part in parts[1:]]
    try:
        kernel(*parts[0])  # the calling thread takes a part: one hand-off fewer
    finally:
        for f in futures:
            f.result()
