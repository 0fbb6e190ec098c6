"""The temporal link matrix `L` (eqs. 9 and 11 in docs/dnc.md), dense and sparse: the reference.

`L_t[i, j]` is the degree to which slot `i` was written right after slot `j`. The forward
weighting `f_t = L_t w^r_{t-1}` moves each read head one step along the written order, the
backward weighting `b_t = L_t^T w^r_{t-1}` one step against it.

* `link_update` and `directional_weights`: the dense equations, `[B, N, N]`;
* `sparse_link_update` and `sparse_directional_weights`: the sparse link of Graves et al. (2016,
  Methods), `K` (value, column) pairs per row, so the link costs `O(N K)` time and memory per step
  instead of `O(N^2)`.

Plain torch, left to autograd. The fast layer's `dnc.fast.link` computes the same values in one
Function per step each (the tests compare them).
"""

from __future__ import annotations

import torch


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


_INT32_INDEX = torch.__version__ >= (2, 8)
"""Whether torch's gather and scatter take int32 indices (torch >= 2.8)."""


def as_index(index: torch.Tensor) -> torch.Tensor:
    """`index` as torch's gather and scatter take it: int32 as it is on the CPU with torch >= 2.8,
    else int64 (the state keeps its columns as int32; the Numba kernels take them as they are)."""
    if index.dtype == torch.int64 or (index.dtype == torch.int32 and _INT32_INDEX and index.device.type == "cpu"):
        return index
    return index.long()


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
    new_values, new_index, *_ = sparse_link_step(values, as_index(index), write_weights, prev_precedence, k)
    return new_values, new_index.to(index.dtype)


def sparse_link_step(values, index, write_weights, prev_precedence, k):
    """`sparse_link_update`'s three steps, also returning the choices they made (the fast layer's
    `SparseLink` runs them without autograd and keeps the choices for its hand-written backward).

    `index` is as `as_index` returns it. Returns `(values, index, rows, cols, keep)`: the new link,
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


def sparse_directional_weights(
    values: torch.Tensor, index: torch.Tensor, prev_read_weights: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sparse eq. 11: `f_t = L_t w^r_{t-1}` by a gather, `b_t = L_t^T w^r_{t-1}` by a scatter-add,
    left to autograd.

    Args:
      values: `[B, N, K]` link values.
      index: `[B, N, K]` columns (int32 or int64).
      prev_read_weights: `[B, R, N]` `w^r_{t-1}`.

    Returns:
      `(forward, backward)`, each `[B, R, N]`.
    """
    B, N, C = values.shape
    R = prev_read_weights.shape[1]
    wr_t = prev_read_weights.transpose(1, 2)  # (B, N, R)
    flat = as_index(index).reshape(B, N * C, 1).expand(B, N * C, R)
    at_col = wr_t.gather(1, flat).view(B, N, C, R)  # w^r at each entry's column
    fwd = torch.einsum("bnc,bncr->brn", values, at_col)
    src = (values.unsqueeze(3) * wr_t.unsqueeze(2)).reshape(B, N * C, R)  # L_ij w^r_i
    bwd = torch.zeros_like(wr_t).scatter_add(1, flat, src)  # (B, N, R), summed at column j
    return fwd, bwd.transpose(1, 2)


def sparse_to_dense(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """`[B, N, K]` values and columns -> the `[B, N, N]` dense link (for tests and plots)."""
    B, N, _ = values.shape
    return torch.zeros(B, N, N, dtype=values.dtype, device=values.device).scatter_add(2, as_index(index), values)
