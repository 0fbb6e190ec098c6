"""Fused CPU kernels (Numba): the dense link (one pass over `[B, N, N]` each way, four read
heads at a time), the erase-and-write, the sparse link's directional weightings (with the read
modes' mix), the content weighting's cosine similarity (one pass over the memory) and its
backward after the softmax, the usage and allocation (retention, usage, the sort and the
allocation's products in one call), the interface vector's squashing both ways, and the LSTM
cell's backward.

`DenseLink`, `SparseLink` (`dnc.fast.link`), `EraseAndWrite`, `WeightedWrite`, `WeightedRead`,
`WeightedContent` and `UsageAllocation` (`dnc.fast.addressing`), `SquashedInterface` and `LSTMGates`
(`dnc.fast.controller`) call these for contiguous CPU tensors when Numba is importable, and fall back to
batched torch operations otherwise (CUDA, or no Numba). Each link kernel works on one row
`L[b, i, :]` at a time, so the row stays in the cache while every quantity that needs it is
computed; every kernel works sample by sample, so a batch split across threads never has two
threads write the same output. The mathematics is that of the plain functions
(the reference layer: `dnc.link.link_update`, `directional_weights`, `dnc.addressing.erase_and_write`,
`cosine_similarity`, `retention`, `usage`, `allocation`, `dnc.interface.squash_interface`, the torch code
of the Functions' backwards); the tests compare them. The squashing kernels call Numba's scalar
`exp` (no vectorised one without Intel's SVML), so the kernels squash only the interface's few
values per sample, and the LSTM cell's `[B, 4H]` gates stay with torch.

Every kernel loops over the batch with `prange` and releases the GIL (`nogil`). `KERNELS` are
the serial builds (`prange` runs as `range`). The big kernels named in `PARALLEL` also have a
`parallel=True` build in `PARALLEL_KERNELS`, whose `prange` hands the samples to Numba's threads;
each sample is still computed by one thread with the serial build's arithmetic, and the tests
check that both builds give the same bits. `dnc.fast.threads.run` chooses between them, and falls back to
splitting the batch across Python threads where Numba's threads do not run on OpenMP.
"""

from __future__ import annotations

import threading
import types

import numba
import numpy as np
from numba import njit, prange  # in the serial builds prange runs as range

from ..addressing import EPSILON

HEADS = 4
"""The read heads a link kernel takes: `link.py` pads fewer with zero heads and leaves more to torch.
(Four heads written out let each row's single pass keep every head's sums in registers, where a
loop over a run-time head count makes more passes over each row.)"""


def _link_forward(prev_link, w, p, wr, link, fwd, bwd):  # pragma: no cover - compiled
    """`link[b] = ((1 - w_i - w_j) prev_link + w_i p_j) (1 - I)`, `fwd = wr L^T`, `bwd = wr L`.

    Shapes: prev_link, link `[B, N, N]`; w, p `[B, N]`; wr, fwd, bwd `[B, 4, N]` (`HEADS`;
    outputs zeroed here). One pass per row `i` computes the row and every head's sums; the
    diagonal's term is taken back after it. `link` may be `prev_link` itself: each row is built in
    a scratch row and stored last (writing straight into an aliased row would defeat the
    vectoriser's overlap check).
    """
    B, N, _ = prev_link.shape
    one, zero = link.dtype.type(1.0), link.dtype.type(0.0)  # typed: a bare 1.0 is float64 in Numba
    for b in prange(B):
        row = np.empty(N, dtype=link.dtype)
        wb, pb = w[b], p[b]
        w0, w1, w2, w3 = wr[b, 0], wr[b, 1], wr[b, 2], wr[b, 3]
        bwd[b] = zero
        b0, b1, b2, b3 = bwd[b, 0], bwd[b, 1], bwd[b, 2], bwd[b, 3]
        for i in range(N):
            wi = wb[i]
            one_minus_wi = one - wi
            r0, r1, r2, r3 = w0[i], w1[i], w2[i], w3[i]
            prow = prev_link[b, i]
            a0 = a1 = a2 = a3 = zero
            for j in range(N):
                lj = (one_minus_wi - wb[j]) * prow[j] + wi * pb[j]
                row[j] = lj
                a0 += lj * w0[j]
                a1 += lj * w1[j]
                a2 += lj * w2[j]
                a3 += lj * w3[j]
                b0[j] += lj * r0
                b1[j] += lj * r1
                b2[j] += lj * r2
                b3[j] += lj * r3
            lii = row[i]  # masked by (1 - I): take its term back out
            row[i] = zero
            b0[i] -= lii * r0
            b1[i] -= lii * r1
            b2[i] -= lii * r2
            b3[i] -= lii * r3
            fwd[b, 0, i] = a0 - lii * r0
            fwd[b, 1, i] = a1 - lii * r1
            fwd[b, 2, i] = a2 - lii * r2
            fwd[b, 3, i] = a3 - lii * r3
            out = link[b, i]
            for j in range(N):
                out[j] = row[j]


def _link_backward(prev_link, w, p, wr, grad_link, has_grad_link, grad_fwd, grad_bwd,
                   grad_prev_link, grad_w, grad_p, grad_wr):  # pragma: no cover - compiled
    """Gradients of `link_forward` with respect to `prev_link, w, p, wr`, one pass per row.

    `G_ij = (grad_link_ij + sum_r gF_ri wr_rj + wr_ri gB_rj) [i != j]` is the gradient at
    `L_ij` (before the diagonal mask); then `dprev_link = G (1 - w_i - w_j)`,
    `dw_i = sum_j G_ij (p_j - Lp_ij) - sum_k G_ki Lp_ki`, `dp_j = sum_i G_ij w_i`,
    `dwr_rj = sum_i gF_ri L_ij + sum_k gB_rk L_jk`. Four heads (`HEADS`), as `link_forward`;
    the pass includes `j = i` and takes the diagonal's terms back after it.
    """
    B, N, _ = prev_link.shape
    one, zero = prev_link.dtype.type(1.0), prev_link.dtype.type(0.0)
    no_grad_row = np.zeros(N, dtype=prev_link.dtype)
    for b in prange(B):
        wb, pb, gw, gp = w[b], p[b], grad_w[b], grad_p[b]
        w0, w1, w2, w3 = wr[b, 0], wr[b, 1], wr[b, 2], wr[b, 3]
        b0, b1, b2, b3 = grad_bwd[b, 0], grad_bwd[b, 1], grad_bwd[b, 2], grad_bwd[b, 3]
        gw[:] = zero
        gp[:] = zero
        grad_wr[b] = zero
        d0, d1, d2, d3 = grad_wr[b, 0], grad_wr[b, 1], grad_wr[b, 2], grad_wr[b, 3]
        for i in range(N):
            wi = wb[i]
            one_minus_wi = one - wi
            f0, f1, f2, f3 = grad_fwd[b, 0, i], grad_fwd[b, 1, i], grad_fwd[b, 2, i], grad_fwd[b, 3, i]
            r0, r1, r2, r3 = w0[i], w1[i], w2[i], w3[i]
            prow = prev_link[b, i]
            grow = grad_link[b, i] if has_grad_link else no_grad_row
            out = grad_prev_link[b, i]
            acc_w = a0 = a1 = a2 = a3 = zero
            for j in range(N):
                g = (grow[j] + f0 * w0[j] + r0 * b0[j] + f1 * w1[j] + r1 * b1[j]
                     + f2 * w2[j] + r2 * b2[j] + f3 * w3[j] + r3 * b3[j])
                pj, wj = prow[j], wb[j]
                lj = (one_minus_wi - wj) * pj + wi * pb[j]
                out[j] = g * (one_minus_wi - wj)
                acc_w += g * (pb[j] - pj)
                gw[j] -= g * pj
                gp[j] += g * wi
                d0[j] += f0 * lj
                d1[j] += f1 * lj
                d2[j] += f2 * lj
                d3[j] += f3 * lj
                a0 += b0[j] * lj
                a1 += b1[j] * lj
                a2 += b2[j] * lj
                a3 += b3[j] * lj
            # the diagonal: G_ii = 0 and L_ii = 0, so take back what the pass added at j = i
            pi = prow[i]
            gii = (grow[i] + f0 * r0 + r0 * b0[i] + f1 * r1 + r1 * b1[i]
                   + f2 * r2 + r2 * b2[i] + f3 * r3 + r3 * b3[i])
            lii = (one_minus_wi - wi) * pi + wi * pb[i]
            out[i] = zero
            gw[i] += acc_w - gii * (pb[i] - pi) + gii * pi
            gp[i] -= gii * wi
            d0[i] += a0 - b0[i] * lii - f0 * lii
            d1[i] += a1 - b1[i] * lii - f1 * lii
            d2[i] += a2 - b2[i] * lii - f2 * lii
            d3[i] += a3 - b3[i] * lii - f3 * lii


def _content_similarity(similarity, memory, keys, memory_norm, key_norm):  # pragma: no cover - compiled
    """The cosine similarity of eq. 3, `similarity[b, h, n] = k_h . M_n / (key_norm_h memory_norm_n
    + eps)`, with `memory_norm [B, N] = sqrt(|M_n|^2 + eps)` and `key_norm [B, H] = sqrt(|k_h|^2 +
    eps)`. One pass over the memory: each word's norm and its products with every key are taken
    while it is in the cache (torch's batched product and norm read the memory twice). Shapes:
    memory `[B, N, W]`, keys `[B, H, W]`, similarity `[B, H, N]`.
    """
    B, N, W = memory.shape
    H = keys.shape[1]
    zero, eps = memory.dtype.type(0.0), memory.dtype.type(EPSILON)
    for b in prange(B):
        for h in range(H):
            acc = zero
            for j in range(W):
                acc += keys[b, h, j] * keys[b, h, j]
            key_norm[b, h] = np.sqrt(acc + eps)
        kb = keys[b]
        for n in range(N):
            acc = zero
            row = memory[b, n]
            for j in range(W):
                acc += row[j] * row[j]
            mn = np.sqrt(acc + eps)
            memory_norm[b, n] = mn
            for h in range(H):
                a = zero
                for j in range(W):
                    a += kb[h, j] * row[j]
                similarity[b, h, n] = a / (key_norm[b, h] * mn + eps)


def _content_backward(grad, weighting, similarity, strengths, scale, memory_norm, key_norm,
                      grad_dot, scale_m, scale_k, grad_strengths, grad_scale):  # pragma: no cover - compiled
    """The content weighting's backward (eq. 3 times a scale `s`) up to its two products with memory.

    Given the gradient `grad` at `s softmax(beta D)` with `D = dot / (|k| |M_i| + eps)`, and the
    forward's `weighting = softmax(beta D)`, `similarity = D`: `grad_scale = sum_n grad w`,
    `g_z = w (s grad - s grad_scale)` (the softmax's backward), `grad_strengths = sum_n g_z D`,
    `grad_dot = beta g_z / (|k| |M_n| + eps)`, and the norms' scales `scale_k = -sum_n grad_dot D
    |M_n| / |k|`, `scale_m = -sum_h grad_dot D |k| / |M_n|`. Shapes: grad, weighting,
    similarity, grad_dot `[B, H, N]`; strengths, scale, key_norm, scale_k, grad_strengths,
    grad_scale `[B, H]`; memory_norm, scale_m `[B, N]`.
    """
    B, H, N = grad.shape
    zero, eps = grad.dtype.type(0.0), grad.dtype.type(EPSILON)
    for b in prange(B):
        mn = memory_norm[b]
        sm = scale_m[b]
        for n in range(N):
            sm[n] = zero
        for h in range(H):
            g, w, d, gd = grad[b, h], weighting[b, h], similarity[b, h], grad_dot[b, h]
            s, beta, kn = scale[b, h], strengths[b, h], key_norm[b, h]
            gs = zero
            for n in range(N):
                gs += g[n] * w[n]
            acc_beta = acc_k = zero
            for n in range(N):
                gz = w[n] * (s * g[n] - s * gs)
                acc_beta += gz * d[n]
                gdn = beta * gz / (kn * mn[n] + eps)
                gd[n] = gdn
                acc_k -= gdn * d[n] * mn[n]
                sm[n] -= gdn * d[n] * kn
            grad_scale[b, h] = gs
            grad_strengths[b, h] = acc_beta
            scale_k[b, h] = acc_k / kn
        for n in range(N):
            sm[n] /= mn[n]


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


def _sigmoid(x, one):  # pragma: no cover - compiled (called by the kernels below)
    """`1 / (1 + exp(-x))`, as torch's CPU sigmoid (`one`: 1 in `x`'s type)."""
    return one / (one + np.exp(-x))


def _oneplus(x, one):  # pragma: no cover - compiled (called by the kernels below)
    """`1 + softplus(x)`, as torch's (whose softplus returns `x` itself above 20)."""
    return one + (x if x > 20.0 else np.log1p(np.exp(x)))


def _interface_offsets(R, W):  # pragma: no cover - compiled (called by the kernels below)
    """Where `beta^r, k^w, beta^w, e, v, f, g^a` (then `g^w`) and `pi` start in `xi` (`k^r` at 0)."""
    o_bs = R * W
    o_kw = o_bs + R
    o_bw = o_kw + W
    o_e = o_bw + 1
    o_v = o_e + W
    o_f = o_v + W
    o_ga = o_f + R
    return o_bs, o_kw, o_bw, o_e, o_v, o_f, o_ga, o_ga + 2


def _softmax3(x):  # pragma: no cover - compiled (called by the kernels below)
    """The softmax of the three values `x[0:3]` (a read head's modes), after subtracting their maximum."""
    m = max(x[0], max(x[1], x[2]))
    e0, e1, e2 = np.exp(x[0] - m), np.exp(x[1] - m), np.exp(x[2] - m)
    total = e0 + e1 + e2
    return e0 / total, e1 / total, e2 / total


def _interface_forward(xi, clip, R, W, read_keys, read_strengths, write_key, write_strength, erase,
                       write_vector, free_gates, allocation_gate, write_gate, read_modes,
                       write_allocation_gate, write_content_gate):  # pragma: no cover - compiled
    """The clipped interface vector's parts (eq. 2; `dnc.squash_interface`), one sample at a time.

    `xi [B, R W + 3 W + 5 R + 3]` holds `k^r, beta^r, k^w, beta^w, e, v, f, g^a, g^w, pi` in this
    order; `clip` bounds it (`inf`: no clip). Keys and the write vector are copied, the strengths
    are `1 + softplus`, `e`, `f`, `g^a`, `g^w` sigmoids, the read modes `[B, R, 3]` a softmax over
    each head's three, and `write_allocation_gate = g^w g^a`, `write_content_gate = g^w (1 - g^a)`
    (`[B, 1]`). The other outputs have the shapes of `squash_interface`'s.
    """
    B = xi.shape[0]
    one = xi.dtype.type(1.0)
    o_bs, o_kw, o_bw, o_e, o_v, o_f, o_ga, o_pi = _interface_offsets(R, W)
    bound = xi.dtype.type(clip)
    for b in prange(B):
        x = np.minimum(np.maximum(xi[b], -bound), bound)
        for r in range(R):
            for j in range(W):
                read_keys[b, r, j] = x[r * W + j]
            read_strengths[b, r] = _oneplus(x[o_bs + r], one)
            free_gates[b, r] = _sigmoid(x[o_f + r], one)
            read_modes[b, r, 0], read_modes[b, r, 1], read_modes[b, r, 2] = _softmax3(x[o_pi + 3 * r:o_pi + 3 * r + 3])
        for j in range(W):
            write_key[b, 0, j] = x[o_kw + j]
            erase[b, j] = _sigmoid(x[o_e + j], one)
            write_vector[b, j] = x[o_v + j]
        write_strength[b, 0] = _oneplus(x[o_bw], one)
        g_a, g_w = _sigmoid(x[o_ga], one), _sigmoid(x[o_ga + 1], one)
        allocation_gate[b, 0], write_gate[b, 0] = g_a, g_w
        write_allocation_gate[b, 0], write_content_gate[b, 0] = g_w * g_a, g_w * (one - g_a)


def _interface_backward(xi, clip, has_clip, R, W, g_read_keys, g_read_strengths, g_write_key, g_write_strength,
                        g_erase, g_write_vector, g_free_gates, g_allocation_gate, g_write_gate, g_read_modes,
                        g_write_allocation_gate, g_write_content_gate, has, grad_xi):  # pragma: no cover
    """`_interface_forward`'s backward: `grad_xi [B, I]` from the gradients at its twelve outputs
    (`has[k]` false: output `k` has none, its array may be empty). The squashed values are
    recomputed from `xi`; with `has_clip`, the gradient passes where `-clip <= xi <= clip`, as
    torch's clamp."""
    B = xi.shape[0]
    one, zero = xi.dtype.type(1.0), xi.dtype.type(0.0)
    o_bs, o_kw, o_bw, o_e, o_v, o_f, o_ga, o_pi = _interface_offsets(R, W)
    bound = xi.dtype.type(clip)
    for b in prange(B):
        x = np.minimum(np.maximum(xi[b], -bound), bound)
        out = grad_xi[b]
        for j in range(out.shape[0]):
            out[j] = zero
        for r in range(R):
            if has[0]:
                for j in range(W):
                    out[r * W + j] = g_read_keys[b, r, j]
            if has[1]:  # d oneplus(x) = sigmoid(x)
                out[o_bs + r] = g_read_strengths[b, r] * _sigmoid(x[o_bs + r], one)
            if has[6]:
                s = _sigmoid(x[o_f + r], one)
                out[o_f + r] = g_free_gates[b, r] * s * (one - s)
            if has[9]:  # softmax over the three modes
                p0, p1, p2 = _softmax3(x[o_pi + 3 * r:o_pi + 3 * r + 3])
                q0, q1, q2 = g_read_modes[b, r, 0], g_read_modes[b, r, 1], g_read_modes[b, r, 2]
                dot = q0 * p0 + q1 * p1 + q2 * p2
                out[o_pi + 3 * r], out[o_pi + 3 * r + 1], out[o_pi + 3 * r + 2] = (
                    p0 * (q0 - dot), p1 * (q1 - dot), p2 * (q2 - dot))
        for j in range(W):
            if has[2]:
                out[o_kw + j] = g_write_key[b, 0, j]
            if has[4]:
                s = _sigmoid(x[o_e + j], one)
                out[o_e + j] = g_erase[b, j] * s * (one - s)
            if has[5]:
                out[o_v + j] = g_write_vector[b, j]
        if has[3]:
            out[o_bw] = g_write_strength[b, 0] * _sigmoid(x[o_bw], one)
        # the gates, directly and through g^w g^a and g^w (1 - g^a)
        g_a, g_w = _sigmoid(x[o_ga], one), _sigmoid(x[o_ga + 1], one)
        grad_a = g_allocation_gate[b, 0] if has[7] else zero
        grad_w = g_write_gate[b, 0] if has[8] else zero
        if has[10]:
            grad_a += g_write_allocation_gate[b, 0] * g_w
            grad_w += g_write_allocation_gate[b, 0] * g_a
        if has[11]:
            grad_a -= g_write_content_gate[b, 0] * g_w
            grad_w += g_write_content_gate[b, 0] * (one - g_a)
        out[o_ga] = grad_a * g_a * (one - g_a)
        out[o_ga + 1] = grad_w * g_w * (one - g_w)
        if has_clip:
            for j in range(out.shape[0]):
                if not (xi[b, j] >= -bound and xi[b, j] <= bound):
                    out[j] = zero


def _lstm_backward(squashed, c_prev, tanh_c, grad_h, has_grad_h, grad_c, has_grad_c, grad_gates,
                   grad_c_prev):  # pragma: no cover - compiled
    """The LSTM cell's backward (`dnc.LSTMGates`) from its saved squashed gates.

    `squashed [B, 4H]` holds `i, f, g, o` (sigmoids, `g` a tanh), `c_t = f c_{t-1} + i g`, `h_t =
    o tanh(c_t)`; given the gradients at `h_t` and `c_t` (`[B, H]`; absent ones may be empty
    arrays), writes `grad_gates [B, 4H]` (at the pre-activations) and `grad_c_prev [B, H]`.
    """
    B, H = c_prev.shape
    one, zero = c_prev.dtype.type(1.0), c_prev.dtype.type(0.0)
    for b in prange(B):
        sq, gg = squashed[b], grad_gates[b]
        for j in range(H):
            i, f, g, o = sq[j], sq[H + j], sq[2 * H + j], sq[3 * H + j]
            t = tanh_c[b, j]
            gc = grad_c[b, j] if has_grad_c else zero
            gh = grad_h[b, j] if has_grad_h else zero
            gc += gh * o * (one - t * t)
            gg[j] = gc * g * i * (one - i)
            gg[H + j] = gc * c_prev[b, j] * f * (one - f)
            gg[2 * H + j] = gc * i * (one - g * g)
            gg[3 * H + j] = gh * t * o * (one - o)
            grad_c_prev[b, j] = gc * f


def _compile(fn, parallel: bool = False):
    """A cached, GIL-releasing Numba compilation of `fn` under its public name (with `_parallel`
    appended for the `parallel=True` build, so that the two builds keep separate cache files)."""
    name = fn.__name__.lstrip("_") + ("_parallel" if parallel else "")
    copy = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    copy.__qualname__ = name
    copy.__doc__ = fn.__doc__
    return njit(fastmath=True, cache=True, nogil=True, parallel=parallel)(copy)


_stable_order_kernel = _compile(_stable_order)  # called by the usage kernel (a global at compile time)
_sigmoid = _compile(_sigmoid)  # called by the interface kernels
_softmax3 = _compile(_softmax3)
_oneplus = _compile(_oneplus)
_interface_offsets = _compile(_interface_offsets)

KERNELS = {
    fn.__name__.lstrip("_"): _compile(fn)
    for fn in (_link_forward, _link_backward, _content_similarity, _content_backward, _erase_write_forward,
               _erase_write_backward, _sparse_mix_forward, _sparse_mix_backward, _usage_allocation_forward,
               _usage_allocation_backward, _interface_forward, _interface_backward, _lstm_backward)
}

PARALLEL = ("link_backward", "content_similarity", "erase_write_forward", "erase_write_backward",
            "sparse_mix_forward", "sparse_mix_backward")
"""The kernels with a `parallel=True` build: those that pass over `[B, N, N]`, `[B, N, W]` or `[B, N,
K]`, except the link's forward. The others are small, and the parallel builds of some (the link's
forward, the content backward, the interface's and the LSTM cell's kernels) give other bits than
their serial builds on some CPUs (LLVM vectorises their loops differently once `prange` outlines
them), which would make a model trained on two threads differ from one trained on one."""

PARALLEL_KERNELS = {name: _compile(globals()["_" + name], parallel=True) for name in PARALLEL}


@njit(cache=True, parallel=True)
def _probe(x):  # pragma: no cover - compiled
    for i in prange(x.shape[0]):
        x[i] = i


_THREADS = threading.local()  # the thread count this thread last gave Numba (Numba keeps one per thread)


def run_parallel(name: str, threads: int, *args) -> None:
    """Run the `parallel=True` build of kernel `name` on `threads` of Numba's threads (at most its
    `NUMBA_NUM_THREADS`)."""
    threads = min(threads, numba.config.NUMBA_NUM_THREADS)
    if getattr(_THREADS, "n", None) != threads:
        numba.set_num_threads(threads)
        _THREADS.n = threads
    PARALLEL_KERNELS[name](*args)


def threading_layer() -> str:
    """The threading layer Numba's parallel builds run on (`"omp"`, `"tbb"` or `"workqueue"`),
    starting it with one tiny parallel call if none has run yet."""
    _probe(np.zeros(2))
    return numba.threading_layer()

