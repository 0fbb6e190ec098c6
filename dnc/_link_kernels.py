"""Fused CPU kernels (Numba): the dense link (one pass over `[B, N, N]` each way), the
erase-and-write, and the sparse link's directional weightings (with the read modes' mix).

`DenseLink` (dnc/link.py) calls these for contiguous CPU tensors when Numba is importable, and
falls back to batched torch operations otherwise (CUDA, or no Numba). Each kernel works on one row
`L[b, i, :]` at a time, so the row stays in the cache while every quantity that needs it is
computed; the batch is split across threads (`prange`), so no two threads write the same output.
The mathematics is that of `link.link_update` and `link.directional_weights`; the tests compare
all three.

The kernels are serial and release the GIL (`nogil`); `link._run` splits large batches across a
few Python threads. (Numba's own `parallel=True` was tried first: its OpenMP workers spin
against torch's, and on a busy 2-core machine a call then took 4-8x longer than serially.)
"""

from __future__ import annotations

import types

import numpy as np
from numba import njit, prange  # prange runs as range: the kernels are serial


def _link_forward(prev_link, w, p, wr, link, fwd, bwd):  # pragma: no cover - compiled
    """`link[b] = ((1 - w_i - w_j) prev_link + w_i p_j) (1 - I)`, `fwd = wr L^T`, `bwd = wr L`.

    Shapes: prev_link, link `[B, N, N]`; w, p `[B, N]`; wr, fwd, bwd `[B, R, N]` (outputs zeroed
    here). `link` may be `prev_link` itself: each row is built in a scratch row and stored last
    (writing straight into an aliased row would defeat the vectoriser's overlap check).
    """
    B, N, _ = prev_link.shape
    R = wr.shape[1]
    one, zero = link.dtype.type(1.0), link.dtype.type(0.0)  # typed: a bare 1.0 is float64 in Numba
    for b in prange(B):
        row = np.empty(N, dtype=link.dtype)
        for r in range(R):
            for j in range(N):
                bwd[b, r, j] = 0.0
        for i in range(N):
            wi = w[b, i]
            one_minus_wi = one - wi
            prow = prev_link[b, i]
            for j in range(N):
                row[j] = (one_minus_wi - w[b, j]) * prow[j] + wi * p[b, j]
            row[i] = 0.0
            for r in range(R):
                acc = zero
                wri = wr[b, r, i]
                for j in range(N):
                    acc += row[j] * wr[b, r, j]
                    bwd[b, r, j] += row[j] * wri
                fwd[b, r, i] = acc
            out = link[b, i]
            for j in range(N):
                out[j] = row[j]


def _link_backward(prev_link, w, p, wr, grad_link, has_grad_link, grad_fwd, grad_bwd,
                  grad_prev_link, grad_w, grad_p, grad_wr):  # pragma: no cover - compiled
    """Gradients of `link_forward` with respect to `prev_link, w, p, wr`, in one pass over rows.

    `G_ij = (grad_link_ij + sum_r gF_ri wr_rj + wr_ri gB_rj) [i != j]` is the gradient at
    `L_ij` (before the diagonal mask); then `dprev_link = G (1 - w_i - w_j)`,
    `dw_i = sum_j G_ij (p_j - Lp_ij) - sum_k G_ki Lp_ki`, `dp_j = sum_i G_ij w_i`,
    `dwr_rj = sum_i gF_ri L_ij + sum_k gB_rk L_jk`.
    """
    B, N, _ = prev_link.shape
    R = wr.shape[1]
    one, zero = prev_link.dtype.type(1.0), prev_link.dtype.type(0.0)
    for b in prange(B):
        g = np.empty(N, dtype=prev_link.dtype)
        lrow = np.empty(N, dtype=prev_link.dtype)
        for j in range(N):
            grad_w[b, j] = 0.0
            grad_p[b, j] = 0.0
        for r in range(R):
            for j in range(N):
                grad_wr[b, r, j] = 0.0
        for i in range(N):
            wi = w[b, i]
            one_minus_wi = one - wi
            prow = prev_link[b, i]
            if has_grad_link:
                for j in range(N):
                    g[j] = grad_link[b, i, j]
            else:
                for j in range(N):
                    g[j] = 0.0
            for r in range(R):
                gfi = grad_fwd[b, r, i]
                wri = wr[b, r, i]
                for j in range(N):
                    g[j] += gfi * wr[b, r, j] + wri * grad_bwd[b, r, j]
            g[i] = 0.0
            for j in range(N):
                lrow[j] = (one_minus_wi - w[b, j]) * prow[j] + wi * p[b, j]
            lrow[i] = 0.0
            out = grad_prev_link[b, i]
            acc_w = zero
            for j in range(N):
                gj = g[j]
                out[j] = gj * (one_minus_wi - w[b, j])
                acc_w += gj * (p[b, j] - prow[j])
                grad_w[b, j] -= gj * prow[j]
                grad_p[b, j] += gj * wi
            grad_w[b, i] += acc_w
            for r in range(R):
                gfi = grad_fwd[b, r, i]
                acc = zero
                for j in range(N):
                    grad_wr[b, r, j] += gfi * lrow[j]
                    acc += grad_bwd[b, r, j] * lrow[j]
                grad_wr[b, r, i] += acc


def _erase_write_forward(memory, w, erase, vector, out):  # pragma: no cover - compiled
    """`out = memory (1 - w e^T) + w v^T`. Shapes: memory, out `[B, N, W]`; w `[B, N]`; e, v `[B, W]`.
    `out` may be `memory` itself (through a scratch row, as in `_link_forward`)."""
    B, N, W = memory.shape
    for b in prange(B):
        row = np.empty(W, dtype=out.dtype)
        e = erase[b]
        v = vector[b]
        for i in range(N):
            wi = w[b, i]
            m = memory[b, i]
            for k in range(W):
                row[k] = m[k] + wi * (v[k] - e[k] * m[k])
            o = out[b, i]
            for k in range(W):
                o[k] = row[k]


def _erase_write_backward(memory, w, erase, vector, grad, grad_memory, grad_w, grad_e, grad_v):  # pragma: no cover
    """Gradients of `erase_write_forward`: `dM = g (1 - w e^T)`, `dw_i = sum_k g_ik (v_k - e_k M_ik)`,
    `de_k = -sum_i g_ik w_i M_ik`, `dv_k = sum_i g_ik w_i`."""
    B, N, W = memory.shape
    one, zero = memory.dtype.type(1.0), memory.dtype.type(0.0)
    for b in prange(B):
        e = erase[b]
        v = vector[b]
        ge = grad_e[b]
        gv = grad_v[b]
        for k in range(W):
            ge[k] = 0.0
            gv[k] = 0.0
        for i in range(N):
            wi = w[b, i]
            m = memory[b, i]
            g = grad[b, i]
            gm = grad_memory[b, i]
            acc = zero
            for k in range(W):
                gk = g[k]
                gm[k] = gk * (one - wi * e[k])
                acc += gk * (v[k] - e[k] * m[k])
                ge[k] -= gk * wi * m[k]
                gv[k] += gk * wi
            grad_w[b, i] = acc


def _sparse_mix_forward(values, index, wr, mode_b, mode_f, out):  # pragma: no cover - compiled
    """`out = mode_b * (L^T w^r) + mode_f * (L w^r)` per head, for `L` stored as `values, index
    [B, N, K]`; `wr, out [B, R, N]`, `mode_b, mode_f [B, R]` (out overwritten)."""
    B, N, C = values.shape
    R = wr.shape[1]
    zero = values.dtype.type(0.0)
    for b in prange(B):
        v = values[b]
        idx = index[b]
        for r in range(R):
            w = wr[b, r]
            o = out[b, r]
            mb = mode_b[b, r]
            mf = mode_f[b, r]
            for j in range(N):
                o[j] = 0.0
            for i in range(N):
                acc = zero
                wi = w[i] * mb
                for c in range(C):
                    j = idx[i, c]
                    acc += v[i, c] * w[j]
                    o[j] += v[i, c] * wi
                o[i] += mf * acc


def _sparse_mix_backward(values, index, wr, mode_b, mode_f, grad, grad_values, grad_wr, grad_mode_b,
                         grad_mode_f):  # pragma: no cover - compiled
    """Gradients of `_sparse_mix_forward` with respect to `values`, `wr`, `mode_b` and `mode_f`,
    in one pass (the directional weightings the modes' gradient needs are summed on the way)."""
    B, N, C = values.shape
    R = wr.shape[1]
    zero = values.dtype.type(0.0)
    for b in prange(B):
        v = values[b]
        idx = index[b]
        gv = grad_values[b]
        for i in range(N):
            for c in range(C):
                gv[i, c] = 0.0
        for r in range(R):
            w = wr[b, r]
            g = grad[b, r]
            gw = grad_wr[b, r]
            mb = mode_b[b, r]
            mf = mode_f[b, r]
            for j in range(N):
                gw[j] = 0.0
            sum_b = zero
            sum_f = zero
            for i in range(N):
                gfi = mf * g[i]
                wi = w[i]
                acc_f = zero
                acc_b = zero
                for c in range(C):
                    j = idx[i, c]
                    vic = v[i, c]
                    gj = g[j]
                    gv[i, c] += gfi * w[j] + mb * gj * wi
                    gw[j] += gfi * vic
                    acc_b += gj * vic
                    acc_f += vic * w[j]
                gw[i] += mb * acc_b
                sum_b += wi * acc_b  # sum_j g_j b_j
                sum_f += g[i] * acc_f  # sum_i g_i f_i
            grad_mode_b[b, r] = sum_b
            grad_mode_f[b, r] = sum_f


def _compile(fn):
    """A cached, GIL-releasing Numba compilation of `fn` under its public name."""
    name = fn.__name__.lstrip("_")
    copy = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    copy.__qualname__ = name
    copy.__doc__ = fn.__doc__
    return njit(fastmath=True, cache=True, nogil=True)(copy)


KERNELS = {
    fn.__name__.lstrip("_"): _compile(fn)
    for fn in (_link_forward, _link_backward, _erase_write_forward, _erase_write_backward,
               _sparse_mix_forward,
               _sparse_mix_backward)
}
