"""Each DNC addressing function against an explicit Python loop, on small odd sizes.

Sizes `B=2, N=7, W=5, R=3` (and 13 slots where a second size helps) so that a transposed index
cannot pass. The loops are written from the equations (docs/dnc.md), independently of dnc/.
"""

import math

import numpy as np
import pytest
import torch

from dnc import addressing as A
from dnc import link as Lk
from dnc.fast import addressing as FA
from dnc.fast import link as FL
from dnc.fast import threads as fast_threads

B, N, W, R = 2, 7, 5, 3
EPS = A.EPSILON


@pytest.fixture(autouse=True)
def float64():
    """Every tensor of these tests is float64 (restored afterwards for the rest of the suite)."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


@pytest.fixture
def g():
    return torch.Generator().manual_seed(1234)


def rand(g, *shape):
    return torch.rand(*shape, generator=g, dtype=torch.float64)


def randn(g, *shape):
    return torch.randn(*shape, generator=g, dtype=torch.float64)


def simplex(g, *shape, total=0.9):
    """Non-negative rows summing to `total` (like write or read weightings)."""
    x = rand(g, *shape) + 0.05
    return total * x / x.sum(-1, keepdim=True)


# -- content weighting (eq. 3) ----------------------------------------------------------------
def test_content_weighting_matches_loop(g):
    M, keys, beta = randn(g, B, N, W), randn(g, B, R, W), 1 + 3 * rand(g, B, R)
    got = A.content_weighting(M, keys, beta)
    assert got.shape == (B, R, N)
    for b in range(B):
        for h in range(R):
            scores = []
            for i in range(N):
                dot = sum(keys[b, h, k] * M[b, i, k] for k in range(W))
                nk = math.sqrt(sum(keys[b, h, k] ** 2 for k in range(W)) + EPS)
                nm = math.sqrt(sum(M[b, i, k] ** 2 for k in range(W)) + EPS)
                scores.append(beta[b, h] * dot / (nk * nm + EPS))
            z = sum(math.exp(s) for s in scores)
            for i in range(N):
                assert got[b, h, i].item() == pytest.approx(math.exp(scores[i]) / z, abs=1e-12)


def test_content_weighting_zero_memory_and_keys_is_finite_and_uniform():
    M = torch.zeros(B, N, W, requires_grad=True)
    keys = torch.zeros(B, R, W, requires_grad=True)
    beta = torch.ones(B, R, requires_grad=True)
    c = A.content_weighting(M, keys, beta)
    assert torch.isfinite(c).all()
    assert torch.allclose(c, torch.full_like(c, 1.0 / N))
    (c * torch.arange(N)).sum().backward()
    for t in (M, keys, beta):
        assert torch.isfinite(t.grad).all()


# -- retention, usage (eqs. 4, 5) -------------------------------------------------------------
def test_retention_matches_loop(g):
    f, wr = rand(g, B, R), simplex(g, B, R, N)
    got = A.retention(f, wr)
    for b in range(B):
        for i in range(N):
            want = 1.0
            for r in range(R):
                want *= 1 - f[b, r].item() * wr[b, r, i].item()
            assert got[b, i].item() == pytest.approx(want, abs=1e-12)


def test_usage_matches_loop_and_stops_write_gradient(g):
    u_prev, psi = rand(g, B, N), rand(g, B, N)
    ww = simplex(g, B, N).requires_grad_()
    got = A.usage(u_prev, ww, psi)
    for b in range(B):
        for i in range(N):
            u, w = u_prev[b, i].item(), ww[b, i].item()
            assert got[b, i].item() == pytest.approx((u + w - u * w) * psi[b, i].item(), abs=1e-12)
    assert not got.requires_grad  # w^w_{t-1} is detached (DeepMind); psi carries the gradient


# -- allocation (eq. 6) -----------------------------------------------------------------------
@pytest.mark.parametrize("n", [N, 13])
def test_allocation_matches_loop(g, n):
    u = rand(g, B, n)
    got = A.allocation(u)
    for b in range(B):
        u_hat = [EPS + (1 - EPS) * u[b, i].item() for i in range(n)]
        order = sorted(range(n), key=lambda i: u_hat[i])
        prod = 1.0
        want = [0.0] * n
        for j in order:
            want[j] = (1 - u_hat[j]) * prod
            prod *= u_hat[j]
        for i in range(n):
            assert got[b, i].item() == pytest.approx(want[i], abs=1e-12)


def test_allocation_goes_to_least_used_slot(g):
    u = 0.5 + 0.5 * rand(g, B, 13)
    least = torch.tensor([4, 11])
    u[0, 4], u[1, 11] = 0.01, 0.02
    a = A.allocation(u)
    assert torch.equal(a.argmax(-1), least)
    assert (a.sum(-1) <= 1 + 1e-12).all()
    # with every slot fully used but one, nearly all weight goes to the free slot
    u = torch.ones(B, 13)
    u[0, 4], u[1, 11] = 0.0, 0.0
    a = A.allocation(u)
    assert a[0, 4].item() == pytest.approx(1 - EPS) and a[1, 11].item() == pytest.approx(1 - EPS)


def test_allocation_does_not_reorder_its_input(g):
    u = rand(g, B, N)
    before = u.clone()
    A.allocation(u)
    assert torch.equal(u, before)


# -- write weighting, erase and write, precedence (eqs. 7, 8, 10) -----------------------------
def test_write_weighting_matches_loop(g):
    a, c = simplex(g, B, N), simplex(g, B, N, total=1.0)
    ga, gw = rand(g, B, 1), rand(g, B, 1)
    got = A.write_weighting(a, c, ga, gw)
    for b in range(B):
        for i in range(N):
            want = gw[b, 0] * (ga[b, 0] * a[b, i] + (1 - ga[b, 0]) * c[b, i])
            assert got[b, i].item() == pytest.approx(want.item(), abs=1e-12)


def test_erase_and_write_matches_loop(g):
    M, ww, e, v = randn(g, B, N, W), simplex(g, B, N), rand(g, B, W), randn(g, B, W)
    got = A.erase_and_write(M, ww, e, v)
    for b in range(B):
        for i in range(N):
            for k in range(W):
                want = M[b, i, k] * (1 - ww[b, i] * e[b, k]) + ww[b, i] * v[b, k]
                assert got[b, i, k].item() == pytest.approx(want.item(), abs=1e-12)


def test_precedence_matches_loop(g):
    p, ww = simplex(g, B, N, total=0.7), simplex(g, B, N)
    got = A.precedence(p, ww)
    for b in range(B):
        total = sum(ww[b, i].item() for i in range(N))
        for i in range(N):
            assert got[b, i].item() == pytest.approx((1 - total) * p[b, i].item() + ww[b, i].item(), abs=1e-12)


# -- read weighting and read vectors (eqs. 12, 13) --------------------------------------------
def test_read_weighting_and_read_match_loop(g):
    bw, c, fw = simplex(g, B, R, N), simplex(g, B, R, N), simplex(g, B, R, N)
    pi = torch.softmax(randn(g, B, R, 3), -1)
    got = A.read_weighting(bw, c, fw, pi)
    M = randn(g, B, N, W)
    r = A.read(M, got)
    for b in range(B):
        for h in range(R):
            for i in range(N):
                want = pi[b, h, 0] * bw[b, h, i] + pi[b, h, 1] * c[b, h, i] + pi[b, h, 2] * fw[b, h, i]
                assert got[b, h, i].item() == pytest.approx(want.item(), abs=1e-12)
            for k in range(W):
                want = sum(got[b, h, i].item() * M[b, i, k].item() for i in range(N))
                assert r[b, h, k].item() == pytest.approx(want, abs=1e-12)


# -- link (eqs. 9, 11) ------------------------------------------------------------------------
def loop_link(L_prev, ww, p_prev):
    L = torch.zeros_like(L_prev)
    for b in range(L.shape[0]):
        for i in range(L.shape[1]):
            for j in range(L.shape[2]):
                if i != j:
                    L[b, i, j] = (1 - ww[b, i] - ww[b, j]) * L_prev[b, i, j] + ww[b, i] * p_prev[b, j]
    return L


def loop_directional(L, wr):
    fw, bw = torch.zeros_like(wr), torch.zeros_like(wr)
    for b in range(wr.shape[0]):
        for h in range(wr.shape[1]):
            for i in range(wr.shape[2]):
                fw[b, h, i] = sum(L[b, i, j] * wr[b, h, j] for j in range(wr.shape[2]))
                bw[b, h, i] = sum(L[b, j, i] * wr[b, h, j] for j in range(wr.shape[2]))
    return fw, bw


def random_link(g, n=N):
    L = rand(g, B, n, n) / n
    L.diagonal(dim1=1, dim2=2).zero_()
    return L


@pytest.mark.parametrize("heads", [R, 1, 4, 6])  # the kernels take four: fewer are padded, more go to torch
def test_link_update_and_directional_match_loop(g, heads):
    L_prev, ww, p, wr = random_link(g), simplex(g, B, N), simplex(g, B, N, total=0.8), simplex(g, B, heads, N)
    want_L = loop_link(L_prev, ww, p)
    want_f, want_b = loop_directional(want_L, wr)
    L = Lk.link_update(L_prev, ww, p)
    f, b = Lk.directional_weights(L, wr)
    torch.testing.assert_close(L, want_L, rtol=0, atol=1e-12)
    torch.testing.assert_close(f, want_f, rtol=0, atol=1e-12)
    torch.testing.assert_close(b, want_b, rtol=0, atol=1e-12)
    # the hand-written Function gives the same values ...
    L2, f2, b2 = FL.dense_link(L_prev, ww, p, wr)
    torch.testing.assert_close(L2, want_L, rtol=0, atol=1e-12)
    torch.testing.assert_close(f2, want_f, rtol=0, atol=1e-12)
    torch.testing.assert_close(b2, want_b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("heads", [R, 1, 4, 6])
def test_dense_link_function_gradcheck(g, heads):
    inputs = (random_link(g), simplex(g, B, N), simplex(g, B, N, total=0.8), simplex(g, B, heads, N))
    inputs = tuple(t.requires_grad_() for t in inputs)
    assert torch.autograd.gradcheck(FL.dense_link, inputs)
    # and when only some outputs are used (None gradients)
    assert torch.autograd.gradcheck(lambda *a: FL.dense_link(*a)[1], inputs)
    assert torch.autograd.gradcheck(lambda *a: FL.dense_link(*a)[0], inputs)
    # and against the plain equations under autograd, each output's gradient alone and all together
    weights = [randn(g, *t.shape) for t in FL.dense_link(*inputs)]
    for used in ([0], [1], [2], [0, 1, 2]):
        want = torch.autograd.grad(sum((o * weights[k]).sum() for k, o in enumerate(
            (Lk.link_update(*inputs[:3]), *Lk.directional_weights(Lk.link_update(*inputs[:3]), inputs[3])))
            if k in used), inputs, materialize_grads=True)
        got = torch.autograd.grad(sum((o * weights[k]).sum() for k, o in enumerate(FL.dense_link(*inputs))
                                      if k in used), inputs, materialize_grads=True)
        for a, b in zip(got, want, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("heads", [R, 1, 4, 6])
def test_dense_link_in_place_overwrites_the_link_with_the_same_values(g, heads):
    """`dense_link_` (steps without autograd) writes `L_t` into `L_{t-1}`'s own tensor and returns
    what `dense_link` returns, for fewer, exactly four and more heads than the kernels take."""
    L_prev, ww, p, wr = random_link(g), simplex(g, B, N), simplex(g, B, N, total=0.8), simplex(g, B, heads, N)
    want = FL.dense_link(L_prev, ww, p, wr)
    buffer = L_prev.clone()
    got = FL.dense_link_(buffer, ww, p, wr)
    assert got[0].data_ptr() == buffer.data_ptr()
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("mode", ["pool", "numba"])
def test_dense_link_on_two_threads_matches_the_plain_equations(g, mode, monkeypatch):
    """On two threads (the pool's from `SPLIT_MIN_ELEMENTS` on, the calling thread taking the first
    part, or Numba's): the same values and gradients as the plain equations."""
    b, n = 3, 16
    monkeypatch.setattr(fast_threads, "KERNEL_THREADS", mode)
    monkeypatch.setitem(fast_threads.SPLIT_MIN_ELEMENTS, "link_forward", b * n * n)
    monkeypatch.setitem(fast_threads.SPLIT_MIN_ELEMENTS, "link_backward", b * n * n)
    inputs = tuple(t.requires_grad_() for t in (random_link(g, n)[:1].expand(b, n, n).clone(), simplex(g, b, n),
                                                simplex(g, b, n, total=0.8), simplex(g, b, 4, n)))
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        got = FL.dense_link(*inputs)
        weights = [randn(g, *t.shape) for t in got]
        got_grads = torch.autograd.grad(sum((o * wt).sum() for o, wt in zip(got, weights, strict=True)), inputs)
    finally:
        torch.set_num_threads(threads)
    link = Lk.link_update(*inputs[:3])
    want = (link, *Lk.directional_weights(link, inputs[3]))
    want_grads = torch.autograd.grad(sum((o * wt).sum() for o, wt in zip(want, weights, strict=True)), inputs)
    for a, c in zip((*got, *got_grads), (*want, *want_grads), strict=True):
        torch.testing.assert_close(a, c, rtol=0, atol=1e-12)


def _kernel_arguments(name, rng, dtype):
    """Random arguments of kernel `name` (`dnc.fast.kernels`): inputs, then zeroed outputs (odd sizes,
    four heads as the link kernels take them, a sparse row of three)."""
    b, n, w, k = 5, 13, 7, 3
    r = lambda *shape: rng.random(shape).astype(dtype)  # noqa: E731
    out = lambda *shape: np.zeros(shape, dtype)  # noqa: E731
    heads = (b, 4, n)
    columns = np.stack([rng.permutation(n)[:k] for _ in range(b * n)]).reshape(b, n, k).astype(np.int32)
    return {
        "link_forward": [r(b, n, n), r(b, n) / n, r(b, n) / n, r(*heads), out(b, n, n), out(*heads), out(*heads)],
        "link_backward": [r(b, n, n), r(b, n) / n, r(b, n) / n, r(*heads), r(b, n, n), True, r(*heads), r(*heads),
                          out(b, n, n), out(b, n), out(b, n), out(*heads)],
        "content_similarity": [out(b, 4, n), r(b, n, w) - 0.5, r(b, 4, w) - 0.5, out(b, n), out(b, 4)],
        "erase_write_forward": [r(b, n, w), r(b, n) / n, r(b, w), r(b, w), out(b, n, w)],
        "erase_write_backward": [r(b, n, w), r(b, n) / n, r(b, w), r(b, w), r(b, n, w), out(b, n, w), out(b, n),
                                 out(b, w), out(b, w)],
        "sparse_mix_forward": [r(b, n, k), columns, r(b, 3, n), r(b, 3), r(b, 3), out(b, 3, n)],
        "sparse_mix_backward": [r(b, n, k), columns, r(b, 3, n), r(b, 3), r(b, 3), r(b, 3, n), out(b, n, k),
                                out(b, 3, n), out(b, 3), out(b, 3)],
    }[name]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("name", fast_threads.kernels.PARALLEL)
def test_parallel_builds_split_the_batch_exactly_and_agree_with_the_serial_builds(name, dtype):
    """The `parallel=True` build of each kernel in `dnc.fast.kernels.PARALLEL` writes on two of Numba's
    threads exactly what it writes on one (each sample runs the same compiled code, whichever
    thread takes it, so its results do not depend on the thread count), and what the serial build
    writes up to the last bits.

    The two builds are separate LLVM compilations of one source under `fastmath`, which lets LLVM
    vectorise and reassociate a sum (or cancel `x + y - y`) differently in each, depending on the
    CPU it compiles for: on this AVX2 machine every kernel's two builds write the same bits, but
    compiled with `NUMBA_CPU_NAME=generic` (SSE2 only) `link_backward`'s `grad_w` and `grad_p`
    differed by one ulp in a few entries (at most 0.85 eps of the array's largest entry). Another
    order of a sum changes a result by a few roundings of its partial sums, which with these
    inputs (in [0, 1), sums of a few dozen terms, little cancellation) are of the size of the
    array's entries: 8 eps of its largest entry, a few ulps of the array's scale, leaves room for
    several."""
    serial = _kernel_arguments(name, np.random.default_rng(3), dtype)
    one_thread = _kernel_arguments(name, np.random.default_rng(3), dtype)
    threaded = _kernel_arguments(name, np.random.default_rng(3), dtype)
    fast_threads.kernels.KERNELS[name](*serial)
    fast_threads.kernels.run_parallel(name, 1, *one_thread)
    fast_threads.kernels.run_parallel(name, 2, *threaded)
    outputs = [(a, b, c) for a, b, c in zip(serial, one_thread, threaded, strict=True) if isinstance(a, np.ndarray)]
    assert any(a.any() for a, _, _ in outputs)
    for a, b, c in outputs:
        assert np.array_equal(c, b)
        if a.dtype.kind == "f":
            np.testing.assert_allclose(c, a, rtol=0, atol=8 * np.finfo(dtype).eps * np.abs(a).max())
        else:
            assert np.array_equal(c, a)


def test_link_rows_and_columns_sum_to_at_most_one_with_zero_diagonal(g):
    n = 13
    L, p = torch.zeros(B, n, n), torch.zeros(B, n)
    for _ in range(20):
        ww = simplex(g, B, n, total=float(rand(g, 1)))
        L = Lk.link_update(L, ww, p)
        p = A.precedence(p, ww)
        assert (L >= -1e-12).all()
        assert (L.sum(2) <= 1 + 1e-12).all() and (L.sum(1) <= 1 + 1e-12).all()
        assert (L.diagonal(dim1=1, dim2=2) == 0).all()


def written_in_order(order, n, update):
    """Write one-hot to the slots in `order`, one per step; returns the final link (dense)."""
    link_state, p = None, torch.zeros(B, n)
    for slot in order:
        ww = torch.zeros(B, n)
        ww[:, slot] = 1.0
        link_state = update(link_state, ww, p)
        p = A.precedence(p, ww)
    return link_state


@pytest.mark.parametrize("impl", ["reference", "function", "sparse"])
def test_forward_and_backward_reads_move_along_written_order(impl):
    n, order = 13, [3, 0, 11, 5, 8, 1]

    if impl == "reference":
        def update(st, ww, p):
            return Lk.link_update(torch.zeros(B, n, n) if st is None else st, ww, p)

        def directions(st, wr):
            return Lk.directional_weights(st, wr)
    elif impl == "function":
        def update(st, ww, p):
            L, _, _ = FL.dense_link(torch.zeros(B, n, n) if st is None else st, ww, p, torch.zeros(B, R, n))
            return L

        def directions(st, wr):
            _, f, b = FL.dense_link(st, torch.zeros(B, n), torch.zeros(B, n), wr)  # w^w = 0 keeps L
            return f, b
    else:
        k = 3

        def update(st, ww, p):
            if st is None:
                st = (torch.zeros(B, n, k), torch.arange(k).expand(B, n, k).contiguous())
            return Lk.sparse_link_update(*st, ww, p, k)

        def directions(st, wr):
            return Lk.sparse_directional_weights(*st, wr)

    st = written_in_order(order, n, update)
    for pos, slot in enumerate(order):
        wr = torch.zeros(B, R, n)
        wr[:, :, slot] = 1.0
        f, b = directions(st, wr)
        if pos + 1 < len(order):
            assert torch.allclose(f[:, :, order[pos + 1]], torch.ones(B, R))
            assert torch.allclose(f.sum(-1), torch.ones(B, R))
        else:
            assert torch.allclose(f, torch.zeros_like(f))
        if pos > 0:
            assert torch.allclose(b[:, :, order[pos - 1]], torch.ones(B, R))
            assert torch.allclose(b.sum(-1), torch.ones(B, R))
        else:
            assert torch.allclose(b, torch.zeros_like(b))


# -- sparse link ------------------------------------------------------------------------------
def sparse_weights(g, n, nonzero, total):
    """`[B, n]` weights with exactly `nonzero` positive entries per row, summing to `total`."""
    w = torch.zeros(B, n)
    for b in range(B):
        slots = torch.randperm(n, generator=g)[:nonzero]
        w[b, slots] = simplex(g, nonzero, total=total)
    return w


def test_sparse_directional_weights_match_loop(g):
    k = 4
    values = rand(g, B, N, k)
    index = torch.stack([torch.randperm(N, generator=g)[:k] for _ in range(B * N)]).view(B, N, k)
    wr = simplex(g, B, R, N)
    dense = torch.zeros(B, N, N)
    for b in range(B):
        for i in range(N):
            for c in range(k):
                dense[b, i, index[b, i, c]] += values[b, i, c]
    torch.testing.assert_close(Lk.sparse_to_dense(values, index), dense)
    want_f, want_b = loop_directional(dense, wr)
    f, bw = Lk.sparse_directional_weights(values, index, wr)
    torch.testing.assert_close(f, want_f, rtol=0, atol=1e-12)
    torch.testing.assert_close(bw, want_b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("n,k,nonzero", [(13, 3, 1), (13, 5, 2), (7, 7, 7)])
def test_sparse_link_equals_dense_when_k_covers_the_nonzero_weights(g, n, k, nonzero):
    """Writes with at most `nonzero` <= K non-zero entries: the sparse link is exact.

    One-hot writes of total 1 keep `p` one-hot and every dense row at one entry; two writes of two
    entries give rows of at most two entries; K = N is exact for any weights.
    """
    steps = 2 if nonzero > 1 and k < n else 6
    total = 1.0 if nonzero == 1 else 0.9
    L, p = torch.zeros(B, n, n), torch.zeros(B, n)
    values, index = torch.zeros(B, n, k), torch.arange(k).expand(B, n, k).contiguous()
    for _ in range(steps):
        ww = sparse_weights(g, n, nonzero, total=total)
        ww_before, p_before = ww.clone(), p.clone()
        values, index = Lk.sparse_link_update(values, index, ww, p, k)
        assert torch.equal(ww, ww_before) and torch.equal(p, p_before)  # never reorders the state
        L = Lk.link_update(L, ww, p)
        p = A.precedence(p, ww)
        torch.testing.assert_close(Lk.sparse_to_dense(values, index), L, rtol=0, atol=1e-12)
    wr = simplex(g, B, R, n)
    for got, want in zip(Lk.sparse_directional_weights(values, index, wr), Lk.directional_weights(L, wr), strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12)


def test_sparse_link_rows_sum_to_at_most_one_and_diagonal_stays_zero(g):
    n, k = 13, 3
    values, index, p = torch.zeros(B, n, k), torch.arange(k).expand(B, n, k).contiguous(), torch.zeros(B, n)
    for _ in range(25):
        ww = simplex(g, B, n, total=float(rand(g, 1)))
        values, index = Lk.sparse_link_update(values, index, ww, p, k)
        p = A.precedence(p, ww)
        L = Lk.sparse_to_dense(values, index)
        assert (L >= -1e-12).all()
        assert (L.sum(2) <= 1 + 1e-12).all() and (L.sum(1) <= 1 + 1e-12).all()
        assert (L.diagonal(dim1=1, dim2=2).abs() < 1e-15).all()


def test_sparse_directional_weights_gradcheck_with_a_repeated_column(g):
    k = 4
    values = rand(g, B, N, k).requires_grad_()
    index = torch.stack([torch.randperm(N, generator=g)[:k] for _ in range(B * N)]).view(B, N, k)
    index[0, 0, 1] = index[0, 0, 0]  # a repeated column adds
    wr = simplex(g, B, R, N).requires_grad_()
    assert torch.autograd.gradcheck(lambda v, w: Lk.sparse_directional_weights(v, index, w), (values, wr))
    assert torch.autograd.gradcheck(lambda v, w: Lk.sparse_directional_weights(v, index, w)[1], (values, wr))


def test_erase_and_write_fused_matches_and_gradcheck(g):
    M, ww, e, v = randn(g, B, N, W), simplex(g, B, N), rand(g, B, W), randn(g, B, W)
    inputs = tuple(t.requires_grad_() for t in (M, ww, e, v))
    torch.testing.assert_close(FA.erase_and_write(*inputs), A.erase_and_write(*inputs), rtol=0, atol=1e-12)
    assert torch.autograd.gradcheck(FA.erase_and_write, inputs)


def test_torch_fallbacks_of_the_fused_functions(g, monkeypatch):
    """Without the Numba kernels (CUDA, or no Numba) the Functions use torch code: same values and
    correct gradients."""
    monkeypatch.setattr(fast_threads, "kernels", None)
    link_in = (random_link(g), simplex(g, B, N), simplex(g, B, N, total=0.8), simplex(g, B, R, N))
    link_in = tuple(t.requires_grad_() for t in link_in)
    L, f, b = FL.dense_link(*link_in)
    torch.testing.assert_close(L, loop_link(*link_in[:3]), rtol=0, atol=1e-12)
    assert torch.autograd.gradcheck(FL.dense_link, link_in)
    ew_in = tuple(t.requires_grad_() for t in (randn(g, B, N, W), simplex(g, B, N), rand(g, B, W), randn(g, B, W)))
    torch.testing.assert_close(FA.erase_and_write(*ew_in), A.erase_and_write(*ew_in), rtol=0, atol=1e-12)
    assert torch.autograd.gradcheck(FA.erase_and_write, ew_in)
    values = rand(g, B, N, 3).requires_grad_()
    index = torch.stack([torch.randperm(N, generator=g)[:3] for _ in range(B * N)]).view(B, N, 3)
    wr = simplex(g, B, R, N).requires_grad_()
    assert torch.autograd.gradcheck(lambda v, w: Lk.sparse_directional_weights(v, index, w), (values, wr))
    wr_in = tuple(t.requires_grad_() for t in (randn(g, B, N, W), randn(g, B, R, W), 1 + rand(g, B, R), rand(g, B, R),
                                               simplex(g, B, R, N)))
    assert torch.autograd.gradcheck(FA.WeightedRead.apply, wr_in)
    ww_in = tuple(t.requires_grad_() for t in (randn(g, B, N, W), randn(g, B, 1, W), 1 + rand(g, B, 1), rand(g, B, 1),
                                               simplex(g, B, N), rand(g, B, W), randn(g, B, W)))
    assert torch.autograd.gradcheck(FA.WeightedWrite.apply, ww_in)
    ua_in = tuple(t.requires_grad_() for t in usage_allocation_inputs(g, N))
    for a, b in zip(FA.usage_allocation(*ua_in), usage_allocation_reference(*ua_in), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert torch.autograd.gradcheck(FA.UsageAllocation.apply, ua_in)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_usage_allocation_kernel_sorts_as_a_stable_sort(g, dtype):
    """The kernel's radix sort on the floats' bits gives `torch.sort(stable=True)`'s permutation,
    ties (empty slots, equal usages) in slot order, and the torch code's allocation."""
    n = 300  # more than one radix digit's worth of slots
    u_prev = torch.rand(4, n, generator=g, dtype=torch.float64).to(dtype)
    u_prev[0] = 0.0  # an empty memory: every usage ties
    u_prev[1, ::3] = 0.5  # ties among used slots
    u_prev[2, 1::2] = torch.nextafter(u_prev[2, ::2], torch.ones((), dtype=dtype))  # one bit apart
    u_prev[3, :5] = 1.0
    zeros = torch.zeros(4, n, dtype=dtype)
    args = (u_prev, zeros, torch.zeros(4, 1, n, dtype=dtype), torch.zeros(4, 1, dtype=dtype),
            torch.ones(4, 1, dtype=dtype))
    u, alloc, phi = FA._usage_allocation_kernel(*args)
    u_t, alloc_t, phi_t = FA._usage_allocation_forward(*args)
    assert phi.dtype == torch.int32
    torch.testing.assert_close(phi.long(), phi_t, rtol=0, atol=0)
    torch.testing.assert_close(phi.long(), torch.sort(A.EPSILON + (1 - A.EPSILON) * u_prev, dim=-1, stable=True)[1],
                               rtol=0, atol=0)
    torch.testing.assert_close(u, u_t, rtol=0, atol=0)
    torch.testing.assert_close(alloc, alloc_t)
    assert torch.equal(phi[0], torch.arange(n, dtype=torch.int32))  # an empty memory: slot order
    assert alloc[0, 0] > 0.99 and alloc[0, 1:].sum() < 0.01  # the first free slot takes the write


# -- the fused Functions of the DNC step ------------------------------------------------------
def test_weighted_content_matches_and_gradcheck(g):
    M, keys = randn(g, B, N, W), randn(g, B, R, W)
    M[0, 2] = 0.0  # an empty slot
    beta, scale = 1 + 3 * rand(g, B, R), rand(g, B, R)
    inputs = tuple(t.requires_grad_() for t in (M, keys, beta, scale))
    want = scale.unsqueeze(-1) * A.content_weighting(M, keys, beta)
    torch.testing.assert_close(FA.weighted_content(*inputs), want, rtol=0, atol=1e-12)
    with torch.no_grad():  # the plain path without autograd gives the same values
        torch.testing.assert_close(FA.weighted_content(*inputs), want, rtol=0, atol=1e-12)
    weight = randn(g, B, R, N)
    for a, b in zip(torch.autograd.grad((FA.weighted_content(*inputs) * weight).sum(), inputs),
                    torch.autograd.grad((want * weight).sum(), inputs), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    assert torch.autograd.gradcheck(FA.WeightedContent.apply, inputs)
    # one key, as the write uses it
    one = (M, keys[:, :1].detach().requires_grad_(), beta[:, :1].detach().requires_grad_(),
           scale[:, :1].detach().requires_grad_())
    assert torch.autograd.gradcheck(FA.WeightedContent.apply, one)


def test_weighted_content_in_float32_matches_the_plain_weighting(g):
    """The float32 compilation of the content kernels (similarity forward, backward after the
    softmax) against the plain weighting in float32, an empty slot and a zero key included."""
    M, keys = randn(g, B, N, W).float(), randn(g, B, R, W).float()
    M[0, 2], keys[1, 0] = 0.0, 0.0
    beta, scale = (1 + 3 * rand(g, B, R)).float(), rand(g, B, R).float()
    inputs = tuple(t.requires_grad_() for t in (M, keys, beta, scale))
    got, want = FA.weighted_content(*inputs), scale.unsqueeze(-1) * A.content_weighting(M, keys, beta)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    weight = randn(g, B, R, N).float()
    grads = [torch.autograd.grad((out * weight).sum(), inputs) for out in (got, want)]
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def assert_matches_plain(fused, plain, inputs, g):
    """`fused(*inputs)` against `plain(*inputs)`, two outputs each: the values (also without
    autograd) and the gradients of a random functional of each output alone and of both (where the
    plain code leaves an input unused, the fused gradient is zero). Returns the fused outputs."""
    got, want = fused(*inputs), plain(*inputs)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    with torch.no_grad():
        for a, b in zip(fused(*inputs), want, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    weights = [randn(g, *t.shape) for t in want]
    for use in ((0,), (1,), (0, 1)):
        grads = [torch.autograd.grad(sum((out[i] * weights[i]).sum() for i in use), inputs, retain_graph=True,
                                     allow_unused=True) for out in (got, want)]
        for a, b, x in zip(*grads, inputs, strict=True):
            torch.testing.assert_close(a, torch.zeros_like(x) if b is None else b, rtol=1e-10, atol=1e-12)
    return got


def test_weighted_read_matches_and_gradcheck(g):
    """`WeightedRead` (eqs. 12 and 13 in one Function) against `directional + weighted_content` and
    `read`: values, gradients of each output alone and of both, and `gradcheck`."""
    M, keys = randn(g, B, N, W), randn(g, B, R, W)
    M[0, 2] = 0.0  # an empty slot
    beta, scale, directional = 1 + 3 * rand(g, B, R), rand(g, B, R), 0.5 * simplex(g, B, R, N)
    inputs = tuple(t.requires_grad_() for t in (M, keys, beta, scale, directional))

    def plain(M, keys, beta, scale, directional):
        w = directional + scale.unsqueeze(-1) * A.content_weighting(M, keys, beta)
        return w, A.read(M, w)

    assert_matches_plain(FA.weighted_read, plain, inputs, g)
    assert torch.autograd.gradcheck(FA.WeightedRead.apply, inputs)


def test_weighted_write_matches_and_gradcheck(g):
    """`WeightedWrite` (eqs. 7 and 8 in one Function) against `allocation + weighted_content` and
    `erase_and_write`: values, gradients of each output alone and of both, and `gradcheck`."""
    M, key = randn(g, B, N, W), randn(g, B, 1, W)
    M[0, 2] = 0.0  # an empty slot
    beta, scale = 1 + 3 * rand(g, B, 1), 0.5 * rand(g, B, 1)
    alloc, erase, vector = 0.4 * simplex(g, B, N), rand(g, B, W), randn(g, B, W)
    inputs = tuple(t.requires_grad_() for t in (M, key, beta, scale, alloc, erase, vector))

    def plain(M, key, beta, scale, alloc, erase, vector):
        w = alloc + scale * A.content_weighting(M, key, beta).squeeze(1)
        return w, A.erase_and_write(M, w, erase, vector)

    got = assert_matches_plain(FA.weighted_write, plain, inputs, g)
    # the memory a tape replays with EraseAndWrite is bit for bit the one written here
    assert torch.equal(FA.erase_and_write(M, got[0], erase, vector), got[1])
    assert torch.autograd.gradcheck(FA.WeightedWrite.apply, inputs)


def usage_allocation_inputs(g, n):
    u_prev = rand(g, B, n)
    ww_prev = simplex(g, B, n)
    wr_prev = simplex(g, B, R, n)
    f = rand(g, B, R)
    gate = rand(g, B, 1)
    return u_prev, ww_prev, wr_prev, f, gate


def usage_allocation_reference(u_prev, ww_prev, wr_prev, f, gate, stop_gradient=True):
    u = A.usage(u_prev, ww_prev, A.retention(f, wr_prev), stop_gradient)
    return u, gate * A.allocation(u)


@pytest.mark.parametrize("n", [N, 13])
def test_usage_allocation_matches_reference_and_gradcheck(g, n):
    inputs = tuple(t.requires_grad_() for t in usage_allocation_inputs(g, n))
    for stop in (True, False):
        got = FA.usage_allocation(*inputs, stop_gradient=stop)
        want = usage_allocation_reference(*inputs, stop_gradient=stop)
        for a, b in zip(got, want, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
        # gradients of a random functional of both outputs, against autograd's
        weights = (randn(g, B, n), randn(g, B, n))
        grads = [torch.autograd.grad(sum((o * w).sum() for o, w in zip(out, weights, strict=True)), inputs,
                                     allow_unused=True) for out in (got, want)]
        for a, b in zip(*grads, strict=True):
            assert (a is None) == (b is None) == (stop and a is None)
            if a is not None:
                torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    with torch.no_grad():
        for a, b in zip(FA.usage_allocation(*inputs), usage_allocation_reference(*inputs), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)

    def fn(*args):
        return FA.UsageAllocation.apply(*args)

    assert torch.autograd.gradcheck(fn, inputs)
    assert torch.autograd.gradcheck(lambda *a: fn(*a)[0], inputs)  # only u_t used
    assert torch.autograd.gradcheck(lambda *a: fn(*a)[1], inputs)  # only the allocation used
    detached = (inputs[0], inputs[1].detach(), *inputs[2:])  # the usage's stop-gradient
    assert torch.autograd.gradcheck(fn, detached)


def test_usage_allocation_gradient_where_a_free_gate_frees_a_slot_fully(g):
    """`1 - f_r w^r_r = 0` (a read head fully on a slot, its free gate at 1): the retention's
    gradient is a product over the other heads, never a division by that zero."""
    u_prev, ww_prev, wr_prev, f, gate = usage_allocation_inputs(g, N)
    wr_prev[0, 1] = 0.0
    wr_prev[0, 1, 3] = 1.0
    f[0, 1] = 1.0
    inputs = tuple(t.requires_grad_() for t in (u_prev, ww_prev, wr_prev, f, gate))
    got = FA.usage_allocation(*inputs, stop_gradient=False)
    want = usage_allocation_reference(*inputs, stop_gradient=False)
    assert got[0][0, 3].item() == 0.0
    weights = (randn(g, B, N), randn(g, B, N))
    ga, gb = (torch.autograd.grad(sum((o * w).sum() for o, w in zip(out, weights, strict=True)), inputs)
              for out in (got, want))
    for a, b in zip(ga, gb, strict=True):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    assert torch.autograd.gradcheck(FA.UsageAllocation.apply, inputs)


def sparse_link_inputs(g, n=13, k=3, index_dtype=torch.int32):
    """A sparse link after a few steps of dense-ish writes (so that rows are full, entries get
    evicted and new entries merge with stored ones), and the next step's inputs."""
    values, index = torch.zeros(B, n, k), torch.arange(k, dtype=index_dtype).expand(B, n, k).contiguous()
    p = torch.zeros(B, n)
    for _ in range(6):
        ww = simplex(g, B, n, total=0.9)
        values, index = Lk.sparse_link_update(values, index, ww, p, k)
        p = A.precedence(p, ww)
    ww = simplex(g, B, n, total=0.9)
    # make a written row hold a column that is also among the new ones (a merge)
    rows, cols = ww.topk(k, dim=1).indices, p.topk(k, dim=1).indices
    for b in range(B):
        row, col = rows[b, 0], cols[b, 1] if cols[b, 1] != rows[b, 0] else cols[b, 2]
        index[b, row, 0] = col
    wr = simplex(g, B, R, n)
    modes = torch.softmax(randn(g, B, R, 3), -1)
    return values, index, ww, p, wr, modes[..., 0].contiguous(), modes[..., 2].contiguous(), k


def sparse_link_reference(values, index, ww, p, wr, mode_b, mode_f, k):
    values, index = Lk.sparse_link_update(values, index, ww, p, k)
    fwd, bwd = Lk.sparse_directional_weights(values, index, wr)
    return values, index, mode_b.unsqueeze(-1) * bwd + mode_f.unsqueeze(-1) * fwd


@pytest.mark.parametrize("kernels", [True, False])
@pytest.mark.parametrize("index_dtype", [torch.int32, torch.int64])
def test_sparse_link_function_matches_reference_and_gradcheck(g, kernels, index_dtype, monkeypatch):
    if not kernels:  # the torch code CUDA runs: no Numba kernels, int64 indices for gather and scatter
        monkeypatch.setattr(fast_threads, "kernels", None)
        monkeypatch.setattr(Lk, "_INT32_INDEX", False)
    values, index, ww, p, wr, mode_b, mode_f, k = sparse_link_inputs(g, index_dtype=index_dtype)
    diff = (values, ww, p, wr, mode_b, mode_f)
    diff = tuple(t.requires_grad_() for t in diff)
    values, ww, p, wr, mode_b, mode_f = diff

    def fused(values, ww, p, wr, mode_b, mode_f):
        return FL.sparse_link(values, index, ww, p, wr, mode_b, mode_f, k)

    def reference(values, ww, p, wr, mode_b, mode_f):
        return sparse_link_reference(values, index, ww, p, wr, mode_b, mode_f, k)

    got, want = fused(*diff), reference(*diff)
    assert got[1].dtype == index_dtype and torch.equal(got[1], want[1])
    torch.testing.assert_close(got[0], want[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(got[2], want[2], rtol=0, atol=1e-12)
    with torch.no_grad():
        plain = fused(*diff)
    assert torch.equal(plain[1], want[1])
    torch.testing.assert_close(plain[2], want[2], rtol=0, atol=1e-12)
    # the state has full rows and a merge at this step, so every path of the backward runs
    assert (values != 0).all(-1).any()
    weights = (randn(g, *got[0].shape), randn(g, *got[2].shape))
    grads = [torch.autograd.grad(sum((o * w).sum() for o, w in zip((out[0], out[2]), weights, strict=True)), diff)
             for out in (got, want)]
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)

    def fused_diff(*args):
        v, _, out = fused(*args)
        return v, out

    assert torch.autograd.gradcheck(fused_diff, diff)
    assert torch.autograd.gradcheck(lambda *a: fused(*a)[0], diff)  # only the link used
    assert torch.autograd.gradcheck(lambda *a: fused(*a)[2], diff)  # only the read part used
