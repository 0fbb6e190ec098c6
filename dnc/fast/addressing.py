"""The fast layer's addressing: autograd Functions that fuse several equations of a step.

Each gives the same values as the reference functions of `dnc.addressing` (the tests compare
values and gradients) but saves less for backward and makes fewer passes over the memory:

* `WeightedContent`: a content weighting times its gate (eq. 3 with the scale of eq. 7 or 12);
* `WeightedWrite`: the write weighting (eq. 7) and the erase and write (eq. 8);
* `WeightedRead`: the read weightings (eq. 12) and the read vectors (eq. 13);
* `UsageAllocation`: retention, usage and allocation (eqs. 4-6) with the allocation's gate;
* `EraseAndWrite`: the erase and write alone (what a memory checkpoint replays), and
  `erase_and_write_`, the same overwriting the memory, for steps without autograd.

On contiguous CPU float tensors each direction of each Function is one call of a Numba kernel
(`dnc.fast.kernels`, run by `dnc.fast.threads.run`); elsewhere (CUDA, no Numba) batched torch
operations with the same arithmetic. Without autograd the same forward code runs, with nothing
saved.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.autograd.function import once_differentiable

from ..addressing import EPSILON
from .threads import run, use_kernels


def _content_forward(memory, keys, strengths, scale):
    """`scale * C(M, k, beta)` and what `WeightedContent.backward` needs (`[B, H, N]` similarity,
    `[B, N]` and `[B, H]` norms)."""
    if use_kernels(memory):  # the products, the norms and the division in one pass over M
        memory, keys = memory.detach().contiguous(), keys.detach().contiguous()
        similarity = memory.new_empty(keys.shape[0], keys.shape[1], memory.shape[1])  # (B, H, N)
        memory_norm, key_norm = memory.new_empty(memory.shape[:2]), memory.new_empty(keys.shape[:2])
        run("content_similarity", *(t.numpy() for t in (similarity, memory, keys, memory_norm, key_norm)))
    else:
        dot = torch.bmm(keys, memory.transpose(1, 2))  # (B, H, N)
        memory_norm = torch.sqrt(torch.linalg.vector_norm(memory, dim=-1).square() + EPSILON)  # (B, N)
        key_norm = torch.sqrt(keys.pow(2).sum(-1) + EPSILON)  # (B, H)
        similarity = dot.div_(key_norm.unsqueeze(2) * memory_norm.unsqueeze(1) + EPSILON)
    weighting = torch.softmax(similarity * strengths.unsqueeze(-1), dim=-1)
    return weighting.mul_(scale.unsqueeze(-1)), similarity, memory_norm, key_norm


def _content_backward(grad, memory, keys, strengths, scale, similarity, memory_norm, key_norm):
    """The backward of `_content_forward` up to the memory: given the gradient `[B, H, N]` at
    `scale * C(M, k, beta)`, returns `(grad_dot [B, H, N], scale_m [B, N], grad_keys [B, H, W],
    grad_strengths [B, H], grad_scale [B, H])`, where the memory's gradient is
    `grad_dot^T k + M * scale_m` (left to the caller, which may add more to the same product)."""
    weighting = torch.softmax(similarity * strengths.unsqueeze(-1), dim=-1)  # (B, H, N)
    if use_kernels(grad):  # the rest, on [B, H, N], [B, H] and [B, N], as one kernel call
        args = [t.contiguous() for t in (grad, weighting, similarity, strengths, scale, memory_norm, key_norm)]
        grad_dot = torch.empty_like(args[0])
        scale_m, scale_k, grad_strengths, grad_scale = (torch.empty_like(t) for t in (memory_norm, key_norm,
                                                                                       key_norm, key_norm))
        run("content_backward", *(t.numpy() for t in (*args, grad_dot, scale_m, scale_k, grad_strengths,
                                                       grad_scale)))
    else:
        grad_scale = (grad * weighting).sum(-1)
        grad_w = grad * scale.unsqueeze(-1)
        grad_z = weighting * (grad_w - (grad_w * weighting).sum(-1, keepdim=True))  # softmax backward
        grad_strengths = (grad_z * similarity).sum(-1)
        grad_sim = grad_z.mul_(strengths.unsqueeze(-1))
        # cosine similarity: dot / denominator
        grad_dot = grad_sim.div_(key_norm.unsqueeze(2) * memory_norm.unsqueeze(1) + EPSILON)  # (B, H, N)
        grad_den = -grad_dot * similarity
        scale_k = (grad_den * memory_norm.unsqueeze(1)).sum(-1) / key_norm  # (B, H)
        scale_m = (grad_den * key_norm.unsqueeze(2)).sum(1) / memory_norm  # (B, N)
    grad_keys = torch.bmm(grad_dot, memory).addcmul_(keys, scale_k.unsqueeze(-1))
    return grad_dot, scale_m, grad_keys, grad_strengths, grad_scale


class WeightedContent(torch.autograd.Function):
    """`(M, k, beta, s) -> s * C(M, k, beta)`, `[B, H, N]`: the content weighting (eq. 3) times a
    per-key scale (`pi_c` for the reads, `g^w (1 - g^a)` for the write, eqs. 7 and 12).

    Saves `M` (the state's own tensor), the keys (views of the interface vector), the `[B, H]`
    strengths and scales, one `[B, H, N]` tensor (the cosine similarity) and the `[B, N]` memory
    norms; the softmax and the denominators are recomputed in backward. Because the scale is
    inside, the weighting itself need not be kept for its gradient.
    """

    @staticmethod
    def forward(ctx, memory, keys, strengths, scale):
        out, similarity, memory_norm, key_norm = _content_forward(memory, keys, strengths, scale)
        ctx.save_for_backward(memory, keys, strengths, scale, similarity, memory_norm, key_norm)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        memory, keys, *rest = ctx.saved_tensors
        grad_dot, scale_m, grad_keys, grad_strengths, grad_scale = _content_backward(grad, memory, keys, *rest)
        grad_memory = torch.bmm(grad_dot.transpose(1, 2), keys)  # (B, N, W)
        grad_memory.addcmul_(memory, scale_m.unsqueeze(-1))
        return grad_memory, grad_keys, grad_strengths, grad_scale


def weighted_content(
    memory: torch.Tensor, keys: torch.Tensor, strengths: torch.Tensor, scale: torch.Tensor
) -> torch.Tensor:
    """`scale * content_weighting(memory, keys, strengths)` by `WeightedContent` (same values).

    Args:
      memory: `[B, N, W]`; keys: `[B, H, W]`; strengths: `[B, H]`; scale: `[B, H]`.

    Returns:
      `[B, H, N]`.
    """
    if torch.is_grad_enabled():
        return WeightedContent.apply(memory, keys, strengths, scale)
    return _content_forward(memory, keys, strengths, scale)[0]


class WeightedRead(torch.autograd.Function):
    """`(M_t, k^r, beta^r, pi_c, d) -> (w^r_t, r_t)`: the read weightings `w^r_t = d + pi_c
    C(M_t, k^r, beta^r)` (eq. 12, `d = pi_b b_t + pi_f f_t` its directional part, eq. 11) and the
    read vectors `r_t = w^r_t M_t` (eq. 13) in one Function.

    The same values as `d + weighted_content(...)` and `read`. Together, the memory's gradient from
    the content weighting and from the read comes out of one product (`[B, N, 2R] x [B, 2R, W]`)
    where autograd would make two `[B, N, W]` tensors and add them. Saves what `WeightedContent`
    saves plus `w^r_t` (the state's own tensor, which the read saves anyway).
    """

    @staticmethod
    def forward(ctx, memory, keys, strengths, scale, directional):
        ctx.set_materialize_grads(False)
        out, similarity, memory_norm, key_norm = _content_forward(memory, keys, strengths, scale)
        read_weights = out.add_(directional)
        ctx.save_for_backward(memory, keys, strengths, scale, similarity, memory_norm, key_norm, read_weights)
        return read_weights, torch.bmm(read_weights, memory)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_read_weights, grad_read):
        memory, keys, strengths, scale, similarity, memory_norm, key_norm, read_weights = ctx.saved_tensors
        if grad_read is None:
            grad_read = torch.zeros_like(keys)
        grad = torch.bmm(grad_read, memory.transpose(1, 2))  # (B, R, N): the read's part, then the rest
        if grad_read_weights is not None:
            grad.add_(grad_read_weights)
        grad_dot, scale_m, grad_keys, grad_strengths, grad_scale = _content_backward(
            grad, memory, keys, strengths, scale, similarity, memory_norm, key_norm)
        # grad_M = grad_dot^T k + (w^r)^T grad_r + M * scale_m, the first two as one product
        grad_memory = torch.bmm(torch.cat([grad_dot, read_weights], 1).transpose(1, 2), torch.cat([keys, grad_read], 1))
        grad_memory.addcmul_(memory, scale_m.unsqueeze(-1))
        return grad_memory, grad_keys, grad_strengths, grad_scale, grad


def weighted_read(
    memory: torch.Tensor, keys: torch.Tensor, strengths: torch.Tensor, scale: torch.Tensor, directional: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """`WeightedRead`: `(w^r_t [B, R, N], r_t [B, R, W])`, the same values as `w = directional +
    weighted_content(memory, keys, strengths, scale)` and `read(memory, w)`.

    Args:
      memory: `[B, N, W]` `M_t`; keys: `[B, R, W]`; strengths, scale (`pi_c`): `[B, R]`;
      directional: `[B, R, N]` `pi_b b_t + pi_f f_t`.
    """
    if torch.is_grad_enabled():
        return WeightedRead.apply(memory, keys, strengths, scale, directional)
    read_weights = _content_forward(memory, keys, strengths, scale)[0].add_(directional)
    return read_weights, torch.bmm(read_weights, memory)


def _exclusive_cumprod(s: torch.Tensor, dim: int) -> torch.Tensor:
    """`[1, s_0, s_0 s_1, ...]` along `dim` (as `allocation` computes it)."""
    ones = torch.ones_like(s.narrow(dim, 0, 1))
    return torch.cumprod(torch.cat([ones, s.narrow(dim, 0, s.shape[dim] - 1)], dim=dim), dim=dim)


def _usage_allocation_forward(prev_usage, prev_write_weights, prev_read_weights, free_gates, gate):
    """`u_t` (eqs. 4, 5) and `gate * a_t` (eq. 6), plus the permutation `phi` (`[B, N]` int64)."""
    psi = torch.prod(1.0 - free_gates.unsqueeze(-1) * prev_read_weights, dim=1)
    w = prev_write_weights
    u = (prev_usage + w - prev_usage * w) * psi
    s, phi = torch.sort(EPSILON + (1.0 - EPSILON) * u, dim=-1, stable=True)
    a_sorted = (1.0 - s) * _exclusive_cumprod(s, -1)
    alloc = torch.zeros_like(a_sorted).scatter_(-1, phi, a_sorted.mul_(gate))
    return u, alloc, phi


def _usage_allocation_kernel(prev_usage, prev_write_weights, prev_read_weights, free_gates, gate):
    """`_usage_allocation_forward` by the fused Numba kernel (contiguous CPU tensors): `(u_t, gate
    a_t, phi)`, with `phi` int32."""
    u, alloc = torch.empty_like(prev_usage), torch.empty_like(prev_usage)
    phi = torch.empty(prev_usage.shape, dtype=torch.int32)
    key_type = np.empty(0, dtype=np.uint32 if prev_usage.element_size() == 4 else np.uint64)
    run("usage_allocation_forward", *(t.numpy() for t in (prev_usage, prev_write_weights, prev_read_weights,
                                                           free_gates, gate)),
         key_type, u.numpy(), alloc.numpy(), phi.numpy())
    return u, alloc, phi


class UsageAllocation(torch.autograd.Function):
    """`(u_{t-1}, w^w_{t-1}, w^r_{t-1}, f, g) -> (u_t, g a_t)`: retention, usage and allocation
    (eqs. 4-6) in one Function, with the gate `g = g^w g^a` of eq. 7 applied to the allocation.

    Same values as `retention`, `usage`, `allocation` and the product. Saves the state's own
    tensors (`u_{t-1}`, `w^w_{t-1}`, `w^r_{t-1}`, and `u_t`, which the next step saves as its
    `u_{t-1}`), the `[B, R]` free gates, the gate, and the sort's permutation as int32: one `[B, N]`
    float and one `[B, N]` int32 per step where autograd keeps about nine `[B, N]` and one
    `[B, R, N]`. The backward recomputes the retention, the sorted usage and its products.
    The gradient flows through the sorted values, not the permutation (as `allocation`).
    `w^w_{t-1}` gets a gradient only when it requires one (`stop_usage_gradient=False`).
    On contiguous CPU float tensors (with Numba) each direction is one kernel call, whose sort is a
    stable radix sort on the usages' bits (cheaper than torch's stable sort at the DNC's sizes);
    elsewhere torch operations.
    """

    @staticmethod
    def forward(ctx, prev_usage, prev_write_weights, prev_read_weights, free_gates, gate):
        ctx.set_materialize_grads(False)
        ctx.kernels = use_kernels(prev_usage)
        if ctx.kernels:
            args = [t.detach().contiguous() for t in (prev_usage, prev_write_weights, prev_read_weights,
                                                      free_gates, gate)]
            u, alloc, phi = _usage_allocation_kernel(*args)
        else:
            args = (prev_usage, prev_write_weights, prev_read_weights, free_gates, gate)
            u, alloc, phi = _usage_allocation_forward(*args)
            phi = phi.to(torch.int32)
        ctx.save_for_backward(*args, u, phi)
        return u, alloc

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_u, grad_alloc):
        u_prev, w, wr, f, gate, u, phi = ctx.saved_tensors
        if ctx.kernels:
            outs = [torch.empty_like(t) for t in (u_prev, w, wr, f, gate)]
            given = [(g.contiguous(), True) if g is not None else (u, False) for g in (grad_u, grad_alloc)]
            run("usage_allocation_backward", *(t.numpy() for t in (u_prev, w, wr, f, gate, u, phi)),
                 given[0][0].numpy(), given[0][1], given[1][0].numpy(), given[1][1], *(o.numpy() for o in outs))
            return tuple(o if need else None for o, need in zip(outs, ctx.needs_input_grad, strict=True))
        phi = phi.long()
        grad_gate = None
        g = torch.zeros_like(u) if grad_u is None else grad_u.clone()  # total gradient at u_t
        if grad_alloc is not None:
            s = (EPSILON + (1.0 - EPSILON) * u).gather(-1, phi)  # (B, N) sorted
            exclusive = _exclusive_cumprod(s, -1)
            a_sorted = (1.0 - s) * exclusive
            g_sorted = grad_alloc.gather(-1, phi)
            grad_gate = (g_sorted * a_sorted).sum(-1, keepdim=True)
            g_a = g_sorted.mul_(gate)  # at a_sorted
            # a_j = (1 - s_j) prod_{i<j} s_i: d/ds_m = -g_m prod_{i<m} s_i + sum_{j>m} g_j a_j / s_m
            tail = (g_a * a_sorted).flip(-1).cumsum(-1).flip(-1)  # sum_{j>=m}
            later = torch.cat([tail[:, 1:], torch.zeros_like(tail[:, :1])], dim=-1)  # sum_{j>m}
            grad_s = later.div_(s).sub_(g_a * exclusive)
            g.scatter_add_(-1, phi, grad_s.mul_(1.0 - EPSILON))
        # u_t = q psi with q = u_{t-1} + w - u_{t-1} w, psi = prod_r y_r, y_r = 1 - f_r w^r_r
        y = 1.0 - f.unsqueeze(-1) * wr  # (B, R, N)
        psi = torch.prod(y, dim=1)
        g_q = g * psi
        grad_u_prev = g_q * (1.0 - w) if ctx.needs_input_grad[0] else None
        grad_w = g_q * (1.0 - u_prev) if ctx.needs_input_grad[1] else None
        grad_wr = grad_f = None
        if ctx.needs_input_grad[2] or ctx.needs_input_grad[3]:
            grad_psi = g * (u_prev + w - u_prev * w)
            # prod over r' != r, without dividing by y_r (which may be zero)
            before = _exclusive_cumprod(y, 1)
            after = _exclusive_cumprod(y.flip(1), 1).flip(1)
            grad_y = (before * after).mul_(grad_psi.unsqueeze(1))  # (B, R, N)
            if ctx.needs_input_grad[2]:
                grad_wr = -grad_y * f.unsqueeze(-1)
            if ctx.needs_input_grad[3]:
                grad_f = -(grad_y * wr).sum(-1)
        return grad_u_prev, grad_w, grad_wr, grad_f, grad_gate


def usage_allocation(
    prev_usage: torch.Tensor,
    prev_write_weights: torch.Tensor,
    prev_read_weights: torch.Tensor,
    free_gates: torch.Tensor,
    gate: torch.Tensor,
    stop_gradient: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """`UsageAllocation.apply`: `(u_t, gate * a_t)`, each `[B, N]`.

    The same values as `u = usage(prev_usage, prev_write_weights, retention(free_gates,
    prev_read_weights), stop_gradient)` and `gate * allocation(u)`.

    Args:
      prev_usage: `[B, N]` `u_{t-1}`.
      prev_write_weights: `[B, N]` `w^w_{t-1}` (detached here when `stop_gradient`).
      prev_read_weights: `[B, R, N]` `w^r_{t-1}`.
      free_gates: `[B, R]`.
      gate: `[B, 1]`, `g^w g^a` (eq. 7).
    """
    w = prev_write_weights.detach() if stop_gradient else prev_write_weights
    if torch.is_grad_enabled():
        return UsageAllocation.apply(prev_usage, w, prev_read_weights, free_gates, gate)
    if use_kernels(prev_usage):
        args = [t.contiguous() for t in (prev_usage, w, prev_read_weights, free_gates, gate)]
        return _usage_allocation_kernel(*args)[:2]
    return _usage_allocation_forward(prev_usage, w, prev_read_weights, free_gates, gate)[:2]


def _erase_and_write_forward(m, w, e, v):
    """`erase_and_write` on detached, contiguous tensors: one Numba pass on the CPU, else torch."""
    if use_kernels(m):
        out = torch.empty_like(m)
        run("erase_write_forward", m.numpy(), w.numpy(), e.numpy(), v.numpy(), out.numpy())
        return out
    return torch.addcmul(m, w.unsqueeze(-1), v.unsqueeze(1) - e.unsqueeze(1) * m)


def _erase_and_write_backward(m, w, e, v, grad):
    """The gradients of `erase_and_write` at `(M_{t-1}, w, e, v)` given `grad [B, N, W]` at `M_t`."""
    grad = grad.contiguous()
    if use_kernels(m):
        outs = [torch.empty_like(m), torch.empty_like(w), torch.empty_like(e), torch.empty_like(v)]
        run("erase_write_backward", m.numpy(), w.numpy(), e.numpy(), v.numpy(), grad.numpy(),
             *(o.numpy() for o in outs))
        return tuple(outs)
    gw = grad * w.unsqueeze(-1)  # (B, N, W)
    grad_m = grad - gw * e.unsqueeze(1)
    grad_w = (grad * (v.unsqueeze(1) - e.unsqueeze(1) * m)).sum(-1)
    grad_e = -(gw * m).sum(1)
    grad_v = gw.sum(1)
    return grad_m, grad_w, grad_e, grad_v


class EraseAndWrite(torch.autograd.Function):
    """`erase_and_write` with a fused backward that saves only `M_{t-1}` and the small vectors.

    On contiguous CPU float tensors (with Numba) both directions are one pass over `[B, N, W]`;
    elsewhere batched torch operations.
    """

    @staticmethod
    def forward(ctx, memory, write_weights, erase, write_vector):
        args = [t.detach().contiguous() for t in (memory, write_weights, erase, write_vector)]
        ctx.save_for_backward(*args)
        return _erase_and_write_forward(*args)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        return _erase_and_write_backward(*ctx.saved_tensors, grad)


def erase_and_write(memory, write_weights, erase, write_vector):
    """`EraseAndWrite.apply`: the same values as `dnc.addressing.erase_and_write`, `[B, N, W]`."""
    return EraseAndWrite.apply(memory, write_weights, erase, write_vector)


@torch.no_grad()
def erase_and_write_(memory, write_weights, erase, write_vector):
    """`erase_and_write` overwriting `memory` (`M_{t-1}` becomes `M_t`), for steps without autograd."""
    if use_kernels(memory) and memory.is_contiguous():
        args = [t.contiguous() for t in (write_weights, erase, write_vector)]
        run("erase_write_forward", memory.numpy(), *(t.numpy() for t in args), memory.numpy())
        return memory
    w, e, v = write_weights.unsqueeze(-1), erase.unsqueeze(1), write_vector.unsqueeze(1)
    return memory.addcmul_(w, v - e * memory)


class WeightedWrite(torch.autograd.Function):
    """`(M_{t-1}, k^w, beta^w, s, a, e, v) -> (w^w_t, M_t)`: the write weighting `w^w_t = a + s
    C(M_{t-1}, k^w, beta^w)` (eq. 7, with `a = g^w g^a a_t` and `s = g^w (1 - g^a)`) and the
    erase-and-write (eq. 8) in one Function.

    The same values as `a + weighted_content(...)` and `EraseAndWrite` (the same kernel, so a
    memory replayed by `EraseAndWrite` is bit for bit this one's). Together, the content weighting's
    part of the gradient at `M_{t-1}` is added into the erase-and-write's, where autograd would make
    a second `[B, N, W]` tensor and add them. Saves what the two save.
    """

    @staticmethod
    def forward(ctx, memory, keys, strengths, scale, allocation, erase, write_vector):
        ctx.set_materialize_grads(False)
        out, similarity, memory_norm, key_norm = _content_forward(memory, keys, strengths, scale)
        write_weights = out.squeeze(1).add_(allocation)  # (B, N)
        m, e, v = (t.detach().contiguous() for t in (memory, erase, write_vector))
        ctx.save_for_backward(m, keys, strengths, scale, similarity, memory_norm, key_norm, write_weights, e, v)
        return write_weights, _erase_and_write_forward(m, write_weights, e, v)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_write_weights, grad_memory):
        memory, keys, strengths, scale, similarity, memory_norm, key_norm, w, e, v = ctx.saved_tensors
        if grad_memory is None:
            grad_memory = torch.zeros_like(memory)
        grad_m, grad_w, grad_e, grad_v = _erase_and_write_backward(memory, w, e, v, grad_memory)
        if grad_write_weights is not None:
            grad_w.add_(grad_write_weights)
        grad_dot, scale_m, grad_keys, grad_strengths, grad_scale = _content_backward(
            grad_w.unsqueeze(1), memory, keys, strengths, scale, similarity, memory_norm, key_norm)
        # grad_M = (erase-and-write's) + grad_dot^T k + M * scale_m
        grad_m.addcmul_(grad_dot.transpose(1, 2), keys).addcmul_(memory, scale_m.unsqueeze(-1))
        return grad_m, grad_keys, grad_strengths, grad_scale, grad_w, grad_e, grad_v


def weighted_write(memory, keys, strengths, scale, allocation, erase, write_vector):
    """`WeightedWrite`: `(w^w_t [B, N], M_t [B, N, W])`, the same values as `w = allocation +
    weighted_content(memory, keys, strengths, scale).squeeze(1)` and `erase_and_write(memory,
    w, erase, write_vector)`.

    Args:
      memory: `[B, N, W]` `M_{t-1}`; keys: `[B, 1, W]`; strengths, scale: `[B, 1]`; allocation:
      `[B, N]` (gated); erase, write_vector: `[B, W]`.
    """
    if torch.is_grad_enabled():
        return WeightedWrite.apply(memory, keys, strengths, scale, allocation, erase, write_vector)
    write_weights = _content_forward(memory, keys, strengths, scale)[0].squeeze(1).add_(allocation)
    args = [t.contiguous() for t in (memory, write_weights, erase, write_vector)]
    return write_weights, _erase_and_write_forward(*args)
