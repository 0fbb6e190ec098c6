"""Fused CPU kernels (Numba): the dense link (one pass over `[B, N, N]` each way), the
erase-and-write, the sparse link's directional weightings (with the read modes' mix), and the
usage and allocation (retention, usage, the sort and the allocation's products in one call).

`DenseLink`, `SparseLink` (dnc/link.py), `EraseAndWrite`, `WeightedWrite` and `UsageAllocation`
(dnc/addressing.py) call these for contiguous CPU tensors when Numba is importable, and fall back
to batched torch operations otherwise (CUDA, or no Numba). Each link kernel works on one row
`L[b, i, :]` at a time, so the row stays in the cache while every quantity that needs it is
computed; every kernel works sample by sample, so a batch split across threads never has two
threads write the same output. The mathematics is that of the plain functions (`link.link_update`,
`link.directional_weights`, `addressing.erase_and_write`, `retention`, `usage`, `allocation`); the
tests compare them.

The kernels are serial and release the GIL (`nogil`); `link._run` splits large batches across a
few Python threads. (Numba's own `parallel=True` was tried first: its OpenMP workers spin
against torch's, and on a busy 2-core machine a call then took 4-8x longer than serially.)
"""

from __future__ import annotations

import types

import numpy as np
from numba import njit, prange  # prange runs as range: the kernels are serial

from .addressing import EPSILON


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


def _stable_order(keys, order, scratch, count):  # pragma: no cover - compiled
    """The stable ascending order of `keys [N]` into `order [N]` (int32), by a least-significant
    digit radix sort on bytes. `keys` are the bits of non-negative floats (as unsigned integers of
    their width), which sort as the floats do; `scratch [N]` int32 and `count [256]` are work space.
    (Numba's `argsort(kind="mergesort")` took three times as long on 256 keys.)
    """
    N = keys.shape[0]
    for k in range(N):
        order[k] = k
    for d in range(keys.itemsize):
        shift = 8 * d
        for c in range(256):
            count[c] = 0
        for k in range(N):
            count[(keys[k] >> shift) & 255] += 1
        if count[(keys[0] >> shift) & 255] == N:
            continue  # every key has this byte: the order stays
        total = 0
        for c in range(256):
            n = count[c]
            count[c] = total
            total += n
        for k in range(N):
            i = order[k]
            c = (keys[i] >> shift) & 255
            scratch[count[c]] = i
            count[c] += 1
        for k in range(N):
            order[k] = scratch[k]


def _usage_allocation_forward(prev_usage, w, wr, free_gates, gate, key_type, u, alloc,
                              phi):  # pragma: no cover - compiled
    """`u = (u' + w - u' w) prod_r (1 - f_r wr_r)` (eqs. 4, 5) and `alloc = gate * a(u)` (eq. 6),
    with `phi` the stable ascending order of `u_hat = eps + (1 - eps) u` (int32).

    Shapes: prev_usage, w, u, alloc, phi `[B, N]`; wr `[B, R, N]`; free_gates `[B, R]`; gate
    `[B, 1]`; key_type an empty unsigned array of the floats' width (the sort's keys).
    """
    B, R, N = wr.shape
    one, eps = u.dtype.type(1.0), u.dtype.type(EPSILON)
    # work space made once: allocating it per sample cost as much as the arithmetic (serial loop)
    u_hat = np.empty(N, dtype=u.dtype)
    keys = u_hat.view(key_type.dtype)
    scratch = np.empty(N, dtype=np.int32)
    count = np.empty(256, dtype=np.int64)
    for b in range(B):
        ub = u[b]
        for j in range(N):
            ub[j] = prev_usage[b, j] + w[b, j] - prev_usage[b, j] * w[b, j]
        for r in range(R):  # heads outermost: each pass over j vectorises
            f = free_gates[b, r]
            for j in range(N):
                ub[j] *= one - f * wr[b, r, j]
        for j in range(N):
            u_hat[j] = eps + (one - eps) * ub[j]
        order = phi[b]
        _stable_order_kernel(keys, order, scratch, count)
        g = gate[b, 0]
        product = one  # prod of the sorted usages before this one
        for k in range(N):
            j = order[k]
            alloc[b, j] = g * ((one - u_hat[j]) * product)
            product *= u_hat[j]


def _usage_allocation_backward(prev_usage, w, wr, free_gates, gate, u, phi, grad_u, has_grad_u,
                               grad_alloc, has_grad_alloc, grad_prev_usage, grad_w, grad_wr,
                               grad_free_gates, grad_gate):  # pragma: no cover - compiled
    """Gradients of `_usage_allocation_forward` with respect to `prev_usage, w, wr, free_gates,
    gate`, given those at `u` and `alloc` (each may be absent: `has_grad_*` False).

    With `s` the sorted `u_hat` and `a_m = (1 - s_m) prod_{i<m} s_i`:
    `d/ds_m = -g_m prod_{i<m} s_i + sum_{j>m} g_j a_j / s_m` (`s >= eps`, so the division is safe);
    the retention's products over the other heads are built without dividing by `1 - f_r wr_r`.
    """
    B, R, N = wr.shape
    one, zero, eps = u.dtype.type(1.0), u.dtype.type(0.0), u.dtype.type(EPSILON)
    g = np.empty(N, dtype=u.dtype)  # total gradient at u_t
    s = np.empty(N, dtype=u.dtype)
    product = np.empty(N, dtype=u.dtype)
    g_sorted = np.empty(N, dtype=u.dtype)
    y = np.empty((R, N), dtype=u.dtype)
    before = np.empty((R, N), dtype=u.dtype)
    after = np.empty(N, dtype=u.dtype)
    g_psi = np.empty(N, dtype=u.dtype)
    for b in range(B):
        for j in range(N):
            g[j] = grad_u[b, j] if has_grad_u else zero
        grad_g = zero
        if has_grad_alloc:
            gt = gate[b, 0]
            p = one
            for k in range(N):
                j = phi[b, k]
                s[k] = eps + (one - eps) * u[b, j]
                product[k] = p
                g_sorted[k] = grad_alloc[b, j]
                grad_g += g_sorted[k] * ((one - s[k]) * p)
                p *= s[k]
            tail = zero  # sum_{j>m} g_j a_j, gate included
            for k in range(N - 1, -1, -1):
                ga = g_sorted[k] * gt
                g[phi[b, k]] += (tail / s[k] - ga * product[k]) * (one - eps)
                tail += ga * ((one - s[k]) * product[k])
        grad_gate[b, 0] = grad_g
        # u_t = q psi, q = u' + w - u' w, psi = prod_r y_r, y_r = 1 - f_r wr_r
        for r in range(R):
            f = free_gates[b, r]
            for j in range(N):
                y[r, j] = one - f * wr[b, r, j]
        for j in range(N):
            before[0, j] = one
        for r in range(1, R):
            for j in range(N):
                before[r, j] = before[r - 1, j] * y[r - 1, j]
        for j in range(N):
            q = prev_usage[b, j] + w[b, j] - prev_usage[b, j] * w[b, j]
            g_q = g[j] * (before[R - 1, j] * y[R - 1, j])
            grad_prev_usage[b, j] = g_q * (one - w[b, j])
            grad_w[b, j] = g_q * (one - prev_usage[b, j])
            g_psi[j] = g[j] * q
            after[j] = one
        for r in range(R - 1, -1, -1):
            f = free_gates[b, r]
            acc = zero
            for j in range(N):
                g_y = g_psi[j] * before[r, j] * after[j]  # d psi / d y_r = prod_{r' != r} y_r'
                grad_wr[b, r, j] = -g_y * f
                acc -= g_y * wr[b, r, j]
                after[j] *= y[r, j]
            grad_free_gates[b, r] = acc


def _compile(fn):
    """A cached, GIL-releasing Numba compilation of `fn` under its public name."""
    name = fn.__name__.lstrip("_")
    copy = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    copy.__qualname__ = name
    copy.__doc__ = fn.__doc__
    return njit(fastmath=True, cache=True, nogil=True)(copy)


_stable_order_kernel = _compile(_stable_order)  # called by the usage kernel (a global at compile time)

KERNELS = {
    fn.__name__.lstrip("_"): _compile(fn)
    for fn in (_link_forward, _link_backward, _erase_write_forward, _erase_write_backward,
               _sparse_mix_forward, _sparse_mix_backward, _usage_allocation_forward,
               _usage_allocation_backward)
}
