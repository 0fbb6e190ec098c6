"""The fast layer's temporal link: one autograd Function per step for the dense and the sparse link.

* `DenseLink`: the link update (eq. 9) and both directional weightings (eq. 11). It saves only the
  previous and the new link (the neighbouring steps' own tensors, so a sequence keeps one
  `[B, N, N]` per step) and recomputes the rest in backward; `dense_link_` overwrites the link in
  place, for steps without autograd.
* `SparseLink`: the sparse update, both directional weightings and their mix by the read modes
  (the directional part of eq. 12), saving only the link before and after the step.

The same values as `dnc.link`'s reference functions (the tests compare values and gradients). On
the CPU the dense link and the sparse mix are Numba kernels (`dnc.fast.kernels`).
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from ..link import as_index, directional_weights, sparse_directional_weights, sparse_link_step, sparse_link_update
from .threads import kernels, run, use_kernels


class DenseLink(torch.autograd.Function):
    """`(L_{t-1}, w^w_t, p_{t-1}, w^r_{t-1}) -> (L_t, f_t, b_t)` with a frugal backward.

    Same values as `link_update` followed by `directional_weights`. Saves `L_{t-1}` and `L_t`
    (shared with the neighbouring steps) and the small vectors; the backward makes a handful of
    passes over `[B, N, N]` instead of autograd's dozen, and keeps no `[B, N, N]` temporaries.
    """

    @staticmethod
    def forward(ctx, prev_link, write_weights, prev_precedence, prev_read_weights):
        ctx.set_materialize_grads(False)
        if use_kernels(prev_link):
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
            H = kernels.HEADS
            if wr.shape[1] > H:  # the heads past the kernel's, by torch's products
                grad_link = _gradient_at_link(grad_link, grad_forward[:, H:], wr[:, H:], grad_backward[:, H:])
            has = grad_link is not None
            gl = grad_link.contiguous() if has else prev_link[:1, :1, :1]
            gf, gb, wr_k = (_kernel_heads(t) for t in (grad_forward, grad_backward, wr))
            # (The incoming gradient's buffer is never overwritten, even where it could be: a hook
            # may hold it. `dnc.fast.perf.tune_allocator()` makes the fresh buffer cheap instead.)
            outs = [torch.empty_like(prev_link), torch.empty_like(w), torch.empty_like(p), torch.empty_like(wr_k)]
            run("link_backward", prev_link.numpy(), w.numpy(), p.numpy(), wr_k.numpy(), gl.numpy(), has,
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
    H = kernels.HEADS
    if R >= H:
        return t[:, :H].contiguous()
    return torch.cat([t, t.new_zeros(B, H - R, N)], dim=1)


def _run_link_forward(prev_link, write_weights, prev_precedence, prev_read_weights, link):
    """The link kernel's forward into `link` (which may be `prev_link`); returns `(f_t, b_t)`
    `[B, R, N]`, the heads past the kernel's `HEADS` by torch's products on the new link."""
    wr = _kernel_heads(prev_read_weights)
    forward, backward = torch.empty_like(wr), torch.empty_like(wr)
    run("link_forward", prev_link.numpy(), write_weights.numpy(), prev_precedence.numpy(), wr.numpy(),
         link.numpy(), forward.numpy(), backward.numpy())
    R, H = prev_read_weights.shape[1], kernels.HEADS
    if R <= H:
        return forward[:, :R], backward[:, :R]
    more_forward, more_backward = directional_weights(link, prev_read_weights[:, H:])
    return torch.cat([forward, more_forward], dim=1), torch.cat([backward, more_backward], dim=1)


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
    if use_kernels(link) and link.is_contiguous():
        args = [t.contiguous() for t in (write_weights, prev_precedence, prev_read_weights)]
        return link, *_run_link_forward(link, *args, link)
    w = write_weights
    link.mul_((1.0 - w).unsqueeze(2) - w.unsqueeze(1)).addcmul_(w.unsqueeze(2), prev_precedence.unsqueeze(1))
    link.diagonal(dim1=1, dim2=2).zero_()
    return link, *directional_weights(link, prev_read_weights)


def _sparse_mix(values, index, wr, mode_b, mode_f):
    """`mode_b b + mode_f f` with `f = L w^r`, `b = L^T w^r` for the sparse link, `[B, R, N]`, without
    autograd (one Numba pass on the CPU)."""
    if use_kernels(values):
        args = [t.contiguous() for t in (values, index, wr, mode_b, mode_f)]
        out = torch.empty_like(args[2])
        run("sparse_mix_forward", *(t.numpy() for t in args), out.numpy())
        return out
    fwd, bwd = sparse_directional_weights(values, index, wr)
    return mode_b.unsqueeze(-1) * bwd + mode_f.unsqueeze(-1) * fwd


def _sparse_mix_backward(values, index, wr, mode_b, mode_f, grad):
    """Gradients of `_sparse_mix` with respect to `values`, `wr`, `mode_b` and `mode_f`."""
    if use_kernels(values):
        args = [t.contiguous() for t in (values, index, wr, mode_b, mode_f, grad)]
        outs = [torch.empty_like(args[0]), torch.empty_like(args[2]), torch.empty_like(args[3]),
                torch.empty_like(args[4])]
        run("sparse_mix_backward", *(t.numpy() for t in args), *(o.numpy() for o in outs))
        return tuple(outs)
    fwd, bwd = sparse_directional_weights(values, index, wr)
    grad_mode_b, grad_mode_f = (grad * bwd).sum(-1), (grad * fwd).sum(-1)
    B, N, C = values.shape
    R = wr.shape[1]
    gf_t = (mode_f.unsqueeze(-1) * grad).transpose(1, 2)  # (B, N, R): gradient at f
    gb_t = (mode_b.unsqueeze(-1) * grad).transpose(1, 2)  # at b
    wr_t = wr.transpose(1, 2)
    flat = as_index(index).reshape(B, N * C, 1).expand(B, N * C, R)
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
        new_values, new_index, rows, cols, keep = sparse_link_step(values, as_index(index), write_weights,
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
        prev_index = as_index(prev_index)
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
