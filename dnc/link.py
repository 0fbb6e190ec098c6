"""The temporal link matrix `L` (Graves et al. 2016, eqs. 9 and 11), dense and sparse.

`L_t[i, j]` is the degree to which slot `i` was written right after slot `j`. The forward
weighting `f_t = L_t w^r_{t-1}` moves each read head one step along the written order, the
backward weighting `b_t = L_t^T w^r_{t-1}` one step against it.

Three implementations of the same mathematics:

* `link_update` and `directional_weights`: the plain equations, left to autograd (the reference
  the tests and the benchmark compare against).
* `DenseLink`: one hand-written autograd Function for the link update and both directional
  weightings. It saves only the previous and the new link (which are the neighbouring steps' own
  tensors, so a sequence keeps one `[B, N, N]` per step) and recomputes the rest in backward.
* `sparse_link_update` and `sparse_directional_weights`: the sparse link of Graves et al.
  (2016, Methods), stored as `K` (value, column) pairs per row, so the link costs `O(N K)` time
  and memory per step instead of `O(N^2)`; and `SparseLink`, one hand-written autograd Function for
  the sparse update, both directional weightings and their mix by the read modes, which saves only
  the link before and after the step (again the neighbouring steps' own tensors).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from torch.autograd.function import once_differentiable

try:  # fused CPU kernels; without Numba the dense link uses batched torch operations
    from . import _kernels
except ImportError:  # pragma: no cover
    _kernels = None


# ---------------------------------------------------------------------------------------------
# Dense reference
# ---------------------------------------------------------------------------------------------
def link_update(prev_link: torch.Tensor, write_weights: torch.Tensor, prev_precedence: torch.Tensor) -> torch.Tensor:
    """`L_t = ((1 - w_i - w_j) L_{t-1} + w_i p_{t-1, j}) * (1 - I)` (eq. 9).

    Args:
      prev_link: `[B, N, N]` link `L_{t-1}`.
      write_weights: `[B, N]` `w^w_t`.
      prev_precedence: `[B, N]` precedence `p_{t-1}` (before this step's write).

    Returns:
      `[B, N, N]` link `L_t`, zero on the diagonal, rows and columns summing to at most one.
    """
    w_i = write_weights.unsqueeze(2)  # (B, N, 1)
    w_j = write_weights.unsqueeze(1)  # (B, 1, N)
    link = (1.0 - w_i - w_j) * prev_link + w_i * prev_precedence.unsqueeze(1)
    n = link.shape[-1]
    return link * (1.0 - torch.eye(n, dtype=link.dtype, device=link.device))


def directional_weights(link: torch.Tensor, prev_read_weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward `f_t = L_t w^r_{t-1}` and backward `b_t = L_t^T w^r_{t-1}` weightings (eq. 11).

    Args:
      link: `[B, N, N]` link `L_t`.
      prev_read_weights: `[B, R, N]` `w^r_{t-1}`.

    Returns:
      `(forward, backward)`, each `[B, R, N]`.
    """
    forward = torch.bmm(prev_read_weights, link.transpose(1, 2))  # f[r, i] = sum_j L[i, j] w[r, j]
    backward = torch.bmm(prev_read_weights, link)  # b[r, j] = sum_i L[i, j] w[r, i]
    return forward, backward


# ---------------------------------------------------------------------------------------------
# Dense, hand-written backward
# ---------------------------------------------------------------------------------------------
class DenseLink(torch.autograd.Function):
    """`(L_{t-1}, w^w_t, p_{t-1}, w^r_{t-1}) -> (L_t, f_t, b_t)` with a frugal backward.

    Same values as `link_update` followed by `directional_weights`. Saves `L_{t-1}` and `L_t`
    (shared with the neighbouring steps) and the small vectors; the backward makes a handful of
    passes over `[B, N, N]` instead of autograd's dozen, and keeps no `[B, N, N]` temporaries.
    """

    @staticmethod
    def forward(ctx, prev_link, write_weights, prev_precedence, prev_read_weights):
        ctx.set_materialize_grads(False)
        if _use_kernels(prev_link):
            args = [t.detach().contiguous() for t in (prev_link, write_weights, prev_precedence, prev_read_weights)]
            link = torch.empty_like(args[0])
            forward, backward = _run_link_forward(*args, link)
            ctx.save_for_backward(args[0], link, *args[1:])
            ctx.kernels = True
            return link, forward, backward
        ctx.kernels = False
        w = write_weights
        scale = (1.0 - w).unsqueeze(2) - w.unsqueeze(1)  # (B, N, N): 1 - w_i - w_j
        link = scale.mul_(prev_link)
        link.addcmul_(w.unsqueeze(2), prev_precedence.unsqueeze(1))  # + w_i p_j
        link.diagonal(dim1=1, dim2=2).zero_()
        forward = torch.bmm(prev_read_weights, link.transpose(1, 2))  # (B, R, N)
        backward = torch.bmm(prev_read_weights, link)  # (B, R, N)
        ctx.save_for_backward(prev_link, link, w, prev_precedence, prev_read_weights)
        return link, forward, backward

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_link, grad_forward, grad_backward):
        prev_link, link, w, p, wr = ctx.saved_tensors
        if grad_forward is None:
            grad_forward = torch.zeros_like(wr)
        if grad_backward is None:
            grad_backward = torch.zeros_like(wr)
        if ctx.kernels:
            H = _kernels.HEADS
            if wr.shape[1] > H:  # the heads past the kernel's, by torch's products
                grad_link = _gradient_at_link(grad_link, grad_forward[:, H:], wr[:, H:], grad_backward[:, H:])
            has = grad_link is not None
            gl = grad_link.contiguous() if has else prev_link[:1, :1, :1]
            gf, gb, wr_k = (_kernel_heads(t) for t in (grad_forward, grad_backward, wr))
            # (The incoming gradient's buffer is never overwritten, even where it could be: a hook
            # may hold it. `dnc.perf.tune_allocator()` makes the fresh buffer cheap instead.)
            outs = [torch.empty_like(prev_link), torch.empty_like(w), torch.empty_like(p), torch.empty_like(wr_k)]
            _run("link_backward", prev_link.numpy(), w.numpy(), p.numpy(), wr_k.numpy(), gl.numpy(), has,
                 gf.numpy(), gb.numpy(), *(o.numpy() for o in outs))
            grad_wr = outs[3][:, : wr.shape[1]]
            if wr.shape[1] > H:
                more = _read_weights_gradient(link, grad_forward[:, H:], grad_backward[:, H:])
                grad_wr = torch.cat([grad_wr, more], dim=1)
            return (*outs[:3], grad_wr)
        g = _gradient_at_link(grad_link, grad_forward, wr, grad_backward)
        g.diagonal(dim1=1, dim2=2).zero_()  # through the (1 - I) mask
        grad_wr = _read_weights_gradient(link, grad_forward, grad_backward)
        # w^w: d/dw_i of (1 - w_i - w_j) L_ij + w_i p_j, and of (1 - w_k - w_i) L_ki
        g_prev = g * prev_link  # (B, N, N)
        grad_w = torch.bmm(g, p.unsqueeze(2)).squeeze(2) - g_prev.sum(2) - g_prev.sum(1)
        del g_prev
        grad_p = torch.bmm(w.unsqueeze(1), g).squeeze(1)  # sum_i g_ij w_i
        scale = (1.0 - w).unsqueeze(2) - w.unsqueeze(1)
        grad_prev_link = g.mul_(scale)
        return grad_prev_link, grad_w, grad_p, grad_wr


def _gradient_at_link(grad_link, grad_forward, wr, grad_backward):
    """`grad_link + gF^T wr + wr^T gB` `[B, N, N]` (before the diagonal mask): what `L_t` gets
    from `f_t = L_t w^r` and `b_t = L_t^T w^r`, as one batched product of inner size `2R`."""
    lhs = torch.cat([grad_forward, wr], dim=1).transpose(1, 2)  # (B, N, 2R)
    rhs = torch.cat([wr, grad_backward], dim=1)  # (B, 2R, N)
    return torch.bmm(lhs, rhs) if grad_link is None else torch.baddbmm(grad_link, lhs, rhs)


def _read_weights_gradient(link, grad_forward, grad_backward):
    """`gF L_t + gB L_t^T` `[B, R, N]`: what `w^r_{t-1}` gets from `f_t` and `b_t`."""
    return torch.bmm(grad_forward, link) + torch.bmm(grad_backward, link.transpose(1, 2))


def _kernel_heads(t: torch.Tensor) -> torch.Tensor:
    """`[B, R, N]` as the link kernels take it: `[B, HEADS, N]`, contiguous, zero heads added
    after the last (their sums are zero and dropped), heads past `HEADS` left out (torch takes them)."""
    B, R, N = t.shape
    H = _kernels.HEADS
    if R >= H:
        return t[:, :H].contiguous()
    return torch.cat([t, t.new_zeros(B, H - R, N)], dim=1)


def _run_link_forward(prev_link, write_weights, prev_precedence, prev_read_weights, link):
    """The link kernel's forward into `link` (which may be `prev_link`); returns `(f_t, b_t)`
    `[B, R, N]`, the heads past the kernel's `HEADS` by torch's products on the new link."""
    wr = _kernel_heads(prev_read_weights)
    forward, backward = torch.empty_like(wr), torch.empty_like(wr)
    _run("link_forward", prev_link.numpy(), write_weights.numpy(), prev_precedence.numpy(), wr.numpy(),
         link.numpy(), forward.numpy(), backward.numpy())
    R, H = prev_read_weights.shape[1], _kernels.HEADS
    if R <= H:
        return forward[:, :R], backward[:, :R]
    more_forward, more_backward = directional_weights(link, prev_read_weights[:, H:])
    return torch.cat([forward, more_forward], dim=1), torch.cat([backward, more_backward], dim=1)


KERNEL_THREADS = "auto"
"""How a kernel call with a batch of two or more uses `torch.get_num_threads()` threads:

* `"numba"`: the kernels of `_kernels.PARALLEL` run their `parallel=True` builds on Numba's
  threads, the batch shared among them (the other kernels, which are small, run serially);
* `"pool"`: from `SPLIT_MIN_ELEMENTS` on, the batch is split into contiguous parts, the first run
  on the calling thread and the others on a pool of Python threads (the kernels release the GIL);
* `"serial"`: one thread;
* `"auto"` (the default): `"numba"` where Numba's threading layer is OpenMP, else `"pool"`.

Each choice gives the same bits on any number of threads (tested): the pool runs the serial builds
on every part, and a parallel build runs each sample with the same machine code whichever thread
takes it. The serial and parallel builds are separate `fastmath` compilations, which LLVM may
vectorise differently for some CPUs (an ulp apart in a few entries); a training stage therefore
keeps its thread count for its resumes (`worldmodels.layout.stage_threads`). Measured in the model
at B = 32, N = 256 (docs/dnc.md, "Settings that matter on this machine"), Numba's OpenMP threads
took the dense step's time to 0.88-0.97 of the pool's and the sparse step's to 0.73-0.89 (paired,
in one process): the pool's hand-off wakes a sleeping thread at every call. Numba's `workqueue`
layer was slower than both. A child forked after Numba's OpenMP threads started uses the pool: GNU
OpenMP does not survive a fork."""

SPLIT_MIN_ELEMENTS = {
    "link_forward": 1 << 20, "link_backward": 1 << 20,
    "sparse_mix_forward": 1 << 18, "sparse_mix_backward": 1 << 18,
    "erase_write_forward": 1 << 21, "erase_write_backward": 1 << 21,
}
"""With `KERNEL_THREADS = "pool"`: the size (elements of its first array) from which a kernel
splits its batch across threads; the kernels not named here never split. Handing a part to a pool
thread costs a few tenths of a millisecond inside the model (waking the other core), so only calls
that take longer gain: timed inside the dense model at B = 32, N = 256 (ms per step, split against
serial), the link's backward 2.7 against 3.1, its forward 1.6-1.8 against 1.8-2.3, but the
erase-and-write (`[32, 256, 64]`) 0.52-0.57 against 0.24-0.29 forward and 0.61-0.63 against 0.44
backward; in the sparse model the directional mix (`[32, 256, 8]`) 0.53 against 0.38 and 0.83
against 0.54, where at N = 1024 (`[32, 1024, 8]`) splitting gains (1.37 against 1.49, 2.11 against
2.60), as it does for the erase-and-write of `[32, 1024, 64]` (0.93 against 1.04, 1.50 against
1.65); the content weighting's backward (`[32, 4, 1024]`) 0.96 against 0.73."""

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
        raise ValueError(f"dnc.link.KERNEL_THREADS must be 'auto', 'numba', 'pool' or 'serial', got {mode!r}")
    if mode in ("auto", "numba") and _NUMBA_FORKED:
        return "pool"
    if mode == "auto":
        if _NUMBA_OPENMP is None:
            _NUMBA_STARTED = True
            _NUMBA_OPENMP = _kernels.threading_layer() == "omp"
        return "numba" if _NUMBA_OPENMP else "pool"
    return mode


_INT32_INDEX = torch.__version__ >= (2, 8)
"""Whether torch's gather and scatter take int32 indices (torch >= 2.8)."""


def _as_index(index: torch.Tensor) -> torch.Tensor:
    """`index` as torch's gather and scatter take it: int32 as it is on the CPU with torch >= 2.8,
    else int64 (the state keeps its columns as int32; the Numba kernels take them as they are)."""
    if index.dtype == torch.int64 or (index.dtype == torch.int32 and _INT32_INDEX and index.device.type == "cpu"):
        return index
    return index.long()


def _use_kernels(t: torch.Tensor) -> bool:
    """Whether the fused Numba kernels can take `t` (CPU, float32 or float64, Numba importable)."""
    return _kernels is not None and t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)


def _run(name: str, *args) -> None:
    """Run kernel `name` on `args` (numpy arrays with the batch first, and scalars), on as many
    threads as `torch.get_num_threads()` and the batch allow, as `KERNEL_THREADS` says."""
    global _POOL, _POOL_SIZE, _NUMBA_STARTED
    kernel = _kernels.KERNELS[name]
    big = args[0]
    threads = min(torch.get_num_threads(), big.shape[0])
    mode = kernel_threading() if threads > 1 else "serial"
    if mode == "numba" and name in _kernels.PARALLEL_KERNELS:
        _NUMBA_STARTED = True
        _kernels.run_parallel(name, threads, *args)
        return
    split_from = SPLIT_MIN_ELEMENTS.get(name)
    if mode != "pool" or split_from is None or big.size < split_from:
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
        kernel(*parts[0])  # the calling thread takes a part: handing every part to the pool cost 0.15 ms more
    finally:
        for f in futures:
            f.result()


def dense_link(prev_link, write_weights, prev_precedence, prev_read_weights):
    """`DenseLink.apply`: returns `(L_t [B, N, N], f_t [B, R, N], b_t [B, R, N])`."""
    return DenseLink.apply(prev_link, write_weights, prev_precedence, prev_read_weights)


@torch.no_grad()
def dense_link_(link, write_weights, prev_precedence, prev_read_weights):
    """`dense_link` overwriting `link` (`L_{t-1}` becomes `L_t`), for steps without autograd.

    A fresh `[B, N, N]` each step costs more than its arithmetic when `B N^2` is large (the
    dreams' batches): the pages of a big block are mapped and zeroed anew on every allocation.
    Returns `(link, f_t, b_t)`.
    """
    if _use_kernels(link) and link.is_contiguous():
        args = [t.contiguous() for t in (write_weights, prev_precedence, prev_read_weights)]
        return link, *_run_link_forward(link, *args, link)
    w = write_weights
    link.mul_((1.0 - w).unsqueeze(2) - w.unsqueeze(1)).addcmul_(w.unsqueeze(2), prev_precedence.unsqueeze(1))
    link.diagonal(dim1=1, dim2=2).zero_()
    return link, *directional_weights(link, prev_read_weights)


# ---------------------------------------------------------------------------------------------
# Sparse
# ---------------------------------------------------------------------------------------------
def sparse_link_update(
    values: torch.Tensor,
    index: torch.Tensor,
    write_weights: torch.Tensor,
    prev_precedence: torch.Tensor,
    k: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sparse eq. 9: the link stored as `K` (value, column) entries per row.

    Row `i` of `L` is `sum_c values[i, c] * onehot(index[i, c])` (a column may repeat; repeated
    entries add). One step:

    1. every stored entry decays by `1 - w_i - w_j` (at its own row `i` and column `j`);
    2. only the `K` largest entries of `w^w_t` and `p_{t-1}` are kept (`torch.topk`, which returns
       new tensors: the state is never reordered), and `w_i p_j` is added to the `K x K` block at
       their true slot indices, off the diagonal;
    3. each of the `K` written rows keeps its `K` largest entries by magnitude.

    The result equals the dense link whenever `w^w` and `p` have at most `K` non-zero entries and
    no row of the dense link has more than `K` non-zero entries. Costs `O(B N K)` per step.

    Args:
      values: `[B, N, K]` link values.
      index: `[B, N, K]` column of each value (int32, as the state keeps it, or int64).
      write_weights: `[B, N]` `w^w_t`.
      prev_precedence: `[B, N]` `p_{t-1}`.
      k: entries kept of `w^w` and `p` (at most `N`); the row capacity is `values.shape[-1]`.

    Returns:
      `(values, index)` of `L_t`, shapes and dtypes as the inputs.
    """
    new_values, new_index, *_ = _sparse_update(values, _as_index(index), write_weights, prev_precedence, k)
    return new_values, new_index.to(index.dtype)


def sparse_directional_weights(
    values: torch.Tensor, index: torch.Tensor, prev_read_weights: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sparse eq. 11: `f_t = L_t w^r_{t-1}` by a gather, `b_t = L_t^T w^r_{t-1}` by a scatter-add,
    left to autograd (the reference; the fused step mixes them by the read modes inside `SparseLink`).

    Args:
      values: `[B, N, K]` link values.
      index: `[B, N, K]` columns (int32 or int64).
      prev_read_weights: `[B, R, N]` `w^r_{t-1}`.

    Returns:
      `(forward, backward)`, each `[B, R, N]`.
    """
    return _sparse_directional_torch(values, index, prev_read_weights)


def _sparse_update(values, index, write_weights, prev_precedence, k):
    """The operations of `sparse_link_update` (left to autograd there; `SparseLink` runs them
    without it and writes their backward by hand).

    `index` is as `_as_index` returns it. Returns `(values, index, rows, cols, keep)`: the new link,
    the top-`k` slots of `w^w_t` and `p_{t-1}` (`[B, k]`) and the entries each written row keeps out
    of its `C + k` candidates (`[B, k, C]`).
    """
    B, N, C = values.shape
    # 1. decay: (1 - w_i - w_j) at every stored (i, j)
    w_col = write_weights.gather(1, index.reshape(B, N * C)).view(B, N, C)
    decayed = values * (1.0 - write_weights.unsqueeze(2) - w_col)
    # 2. the K x K block of new links
    w_top, rows = write_weights.topk(k, dim=1)  # (B, k)
    p_top, cols = prev_precedence.topk(k, dim=1)  # (B, k)
    row_index = rows.unsqueeze(2).expand(B, k, C)
    old_v = decayed.gather(1, row_index)  # (B, k, C)
    old_i = index.gather(1, row_index)  # (B, k, C)
    new_i = cols.to(index.dtype).unsqueeze(1).expand(B, k, k)  # (B, k, k): columns of the new entries
    off_diagonal = (new_i != rows.unsqueeze(2)).to(values.dtype)
    new_v = w_top.unsqueeze(2) * p_top.unsqueeze(1) * off_diagonal  # w_i p_j, (B, k, k)
    # merge old entries that share a column with a new one into the new one
    match = old_i.unsqueeze(3) == new_i.unsqueeze(2)  # (B, k, C, k)
    new_v = new_v + (old_v.unsqueeze(3) * match.to(values.dtype)).sum(2)
    merged = match.any(3)  # (B, k, C)
    cand_v = torch.cat([old_v.masked_fill(merged, 0.0), new_v], dim=2)  # (B, k, C + k)
    cand_i = torch.cat([old_i, new_i], dim=2)
    score = torch.cat([old_v.detach().abs().masked_fill(merged, -1.0), new_v.detach().abs()], dim=2)
    # 3. keep the C largest of each written row and put the rows back at their slots
    keep = score.topk(C, dim=2).indices  # (B, k, C)
    values = decayed.scatter(1, row_index, cand_v.gather(2, keep))
    index = index.scatter(1, row_index, cand_i.gather(2, keep))
    return values, index, rows, cols, keep


def _sparse_mix(values, index, wr, mode_b, mode_f):
    """`mode_b b + mode_f f` with `f = L w^r`, `b = L^T w^r` for the sparse link, `[B, R, N]`, without
    autograd (one Numba pass on the CPU)."""
    if _use_kernels(values):
        args = [t.contiguous() for t in (values, index, wr, mode_b, mode_f)]
        out = torch.empty_like(args[2])
        _run("sparse_mix_forward", *(t.numpy() for t in args), out.numpy())
        return out
    fwd, bwd = _sparse_directional_torch(values, index, wr)
    return mode_b.unsqueeze(-1) * bwd + mode_f.unsqueeze(-1) * fwd


def _sparse_directional_torch(values, index, wr):
    """`(L w^r, L^T w^r)`, `[B, R, N]` each, by a gather and a scatter-add (differentiable by
    autograd: `sparse_directional_weights` without the kernels)."""
    B, N, C = values.shape
    R = wr.shape[1]
    wr_t = wr.transpose(1, 2)  # (B, N, R)
    flat = _as_index(index).reshape(B, N * C, 1).expand(B, N * C, R)
    at_col = wr_t.gather(1, flat).view(B, N, C, R)  # w^r at each entry's column
    fwd = torch.einsum("bnc,bncr->brn", values, at_col)
    src = (values.unsqueeze(3) * wr_t.unsqueeze(2)).reshape(B, N * C, R)  # L_ij w^r_i
    bwd = torch.zeros_like(wr_t).scatter_add(1, flat, src)  # (B, N, R), summed at column j
    return fwd, bwd.transpose(1, 2)


def _sparse_mix_backward(values, index, wr, mode_b, mode_f, grad):
    """Gradients of `_sparse_mix` with respect to `values`, `wr`, `mode_b` and `mode_f`."""
    if _use_kernels(values):
        args = [t.contiguous() for t in (values, index, wr, mode_b, mode_f, grad)]
        outs = [torch.empty_like(args[0]), torch.empty_like(args[2]), torch.empty_like(args[3]),
                torch.empty_like(args[4])]
        _run("sparse_mix_backward", *(t.numpy() for t in args), *(o.numpy() for o in outs))
        return tuple(outs)
    fwd, bwd = _sparse_directional_torch(values, index, wr)
    grad_mode_b, grad_mode_f = (grad * bwd).sum(-1), (grad * fwd).sum(-1)
    B, N, C = values.shape
    R = wr.shape[1]
    gf_t = (mode_f.unsqueeze(-1) * grad).transpose(1, 2)  # (B, N, R): gradient at f
    gb_t = (mode_b.unsqueeze(-1) * grad).transpose(1, 2)  # at b
    wr_t = wr.transpose(1, 2)
    flat = _as_index(index).reshape(B, N * C, 1).expand(B, N * C, R)
    wr_col = wr_t.gather(1, flat).view(B, N, C, R)  # w^r_j at entry (i, j)
    gb_col = gb_t.gather(1, flat).view(B, N, C, R)  # gB_j at entry (i, j)
    # f_i = sum_c v_ic w_j, b_j += v_ic w_i
    grad_values = (wr_col * gf_t.unsqueeze(2)).sum(3) + (gb_col * wr_t.unsqueeze(2)).sum(3)
    src = (values.unsqueeze(3) * gf_t.unsqueeze(2)).reshape(B, N * C, R)  # gF_i v_ic, at column j
    grad_wr = torch.zeros_like(wr_t).scatter_add_(1, flat, src)
    grad_wr = grad_wr + (gb_col * values.unsqueeze(3)).sum(2)  # sum_c gB_j v_ic at row i
    return grad_values, grad_wr.transpose(1, 2), grad_mode_b, grad_mode_f


class SparseLink(torch.autograd.Function):
    """The sparse link's step in one Function: `(V_{t-1}, I_{t-1}, w^w_t, p_{t-1}, w^r_{t-1},
    pi_b, pi_f) -> (V_t, I_t, pi_b b_t + pi_f f_t)` (sparse eqs. 9 and 11, and the directional
    part of eq. 12), with the same values as `sparse_link_update`, `sparse_directional_weights`
    and the mix.

    Saves the link's values and int32 columns before and after the step (each the neighbouring
    step's own tensors, so a sequence keeps one `[B, N, K]` float and one int32 per step), the
    state's `w^w_t`, `p_{t-1}` and `w^r_{t-1}`, the `[B, R]` read modes, and the step's choices
    as int32: the top-`k` slots of `w^w_t` and `p_{t-1}` (`[B, k]`) and the entries each written
    row keeps (`[B, k, C]`). `f_t` and `b_t` (needed only for the read modes' gradient) and the
    decay are recomputed in backward; autograd would keep four more `[B, N, K]` tensors, int64
    columns, `f_t`, `b_t` and a `[B, k, C, k]` mask.
    """

    @staticmethod
    def forward(ctx, values, index, write_weights, prev_precedence, prev_read_weights, mode_b, mode_f, k):
        ctx.set_materialize_grads(False)
        new_values, new_index, rows, cols, keep = _sparse_update(values, _as_index(index), write_weights,
                                                                 prev_precedence, k)
        new_index = new_index.to(index.dtype)
        out = _sparse_mix(new_values, new_index, prev_read_weights, mode_b, mode_f)
        ctx.mark_non_differentiable(new_index)
        ctx.k = k
        choices = torch.cat([rows, cols, keep.flatten(1)], dim=1).to(torch.int32)  # (B, 2k + k C)
        ctx.save_for_backward(values, index, new_values, new_index, write_weights, prev_precedence,
                              prev_read_weights, mode_b, mode_f, choices)
        return new_values, new_index, out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_values, _grad_index, grad_out):
        prev_values, prev_index, values, index, w, p, wr, mode_b, mode_f, choices = ctx.saved_tensors
        grad_mode_b = grad_mode_f = grad_wr = None
        if grad_out is not None:
            grad_v, grad_wr, grad_mode_b, grad_mode_f = _sparse_mix_backward(values, index, wr, mode_b, mode_f,
                                                                             grad_out)
            grad_values = grad_v if grad_values is None else grad_values + grad_v
        if grad_values is None:
            return None, None, None, None, grad_wr, grad_mode_b, grad_mode_f, None
        B, N, C = prev_values.shape
        k = ctx.k
        choices = choices.long()
        rows, cols, keep = choices[:, :k], choices[:, k : 2 * k], choices[:, 2 * k :].view(B, k, C)
        prev_index = _as_index(prev_index)
        flat = prev_index.reshape(B, N * C)
        decay = 1.0 - w.unsqueeze(2) - w.gather(1, flat).view(B, N, C)
        row_index = rows.unsqueeze(2).expand(B, k, C)
        match = (prev_index.gather(1, row_index).unsqueeze(3) == cols.view(B, 1, 1, k))  # (B, k, C, k)
        # V_t = the decayed link with the written rows replaced by the kept candidates
        grad_cand = grad_values.new_zeros(B, k, C + k).scatter_(2, keep, grad_values.gather(1, row_index))
        grad_new = grad_cand[:, :, C:]  # (B, k, k)
        grad_old = grad_cand[:, :, :C].masked_fill_(match.any(3), 0.0)
        grad_old += (grad_new.unsqueeze(2) * match.to(w.dtype)).sum(3)  # merged into a new entry
        grad_decayed = grad_values.scatter(1, row_index, grad_old)  # written rows: through old_v only
        # new entries w_i p_j, off the diagonal
        g_off = grad_new * (cols.unsqueeze(1) != rows.unsqueeze(2)).to(w.dtype)
        grad_w_top = (g_off * p.gather(1, cols).unsqueeze(1)).sum(2)  # (B, k)
        grad_p_top = (g_off * w.gather(1, rows).unsqueeze(2)).sum(1)  # (B, k)
        # decay (1 - w_i - w_j) at every stored (i, j)
        g_dv = grad_decayed * prev_values  # (B, N, C)
        grad_w = torch.zeros_like(w).scatter_add_(1, flat, g_dv.view(B, N * C)).neg_()
        grad_w.sub_(g_dv.sum(2)).scatter_add_(1, rows, grad_w_top)
        grad_p = torch.zeros_like(p).scatter_(1, cols, grad_p_top)
        return grad_decayed.mul_(decay), None, grad_w, grad_p, grad_wr, grad_mode_b, grad_mode_f, None


def sparse_link(
    values: torch.Tensor,
    index: torch.Tensor,
    write_weights: torch.Tensor,
    prev_precedence: torch.Tensor,
    prev_read_weights: torch.Tensor,
    mode_b: torch.Tensor,
    mode_f: torch.Tensor,
    k: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """`SparseLink.apply`: `(values [B, N, C], index [B, N, C], pi_b b_t + pi_f f_t [B, R, N])`.

    The same values as `values, index = sparse_link_update(values, index, write_weights,
    prev_precedence, k)`, `f, b = sparse_directional_weights(values, index, prev_read_weights)` and
    `mode_b[..., None] * b + mode_f[..., None] * f`, with `mode_b, mode_f [B, R]` the backward and
    forward read modes.
    """
    if torch.is_grad_enabled():
        return SparseLink.apply(values, index, write_weights, prev_precedence, prev_read_weights, mode_b, mode_f, k)
    values, index = sparse_link_update(values, index, write_weights, prev_precedence, k)
    return values, index, _sparse_mix(values, index, prev_read_weights, mode_b, mode_f)


def sparse_to_dense(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """`[B, N, K]` values and columns -> the `[B, N, N]` dense link (for tests and plots)."""
    B, N, _ = values.shape
    return torch.zeros(B, N, N, dtype=values.dtype, device=values.device).scatter_add(2, _as_index(index), values)
