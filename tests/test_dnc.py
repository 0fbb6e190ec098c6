"""The DNC module: interface, state helpers, gradients, batching, truncation, sparse vs dense, and
the fast layer against the reference step on every path.

Small odd sizes (X=3, Y=2, H=11, N=7, W=5, R=3) so that a transposed index cannot pass; float64
where values are compared exactly or numerically differentiated.
"""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from dnc import DNC, DNCState
from dnc import link as Lk
from dnc.fast import threads as fast_threads

ROOT = Path(__file__).resolve().parents[1]

X, Y, H, N, W, R = 3, 2, 11, 7, 5, 3


def make(seed=0, dtype=torch.float64, **kw):
    torch.manual_seed(seed)
    args = dict(hidden_size=H, memory_slots=N, memory_width=W, read_heads=R)
    args.update(kw)
    return DNC(X, Y, **args).to(dtype)


def inputs(T, B, seed=1, dtype=torch.float64):
    return torch.randn(T, B, X, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def interface_offsets():
    """Start of each interface part: read keys, read strengths, write key, write strength, erase,
    write vector, free gates, allocation gate, write gate, read modes (and the end)."""
    return np.cumsum([0, R * W, R, W, 1, W, W, R, 1, 1, 3 * R])


def all_variants():
    return [dict(), dict(fused=False), dict(sparse_k=N), dict(sparse_k=3)]


# -- shapes, interface ------------------------------------------------------------------------
def test_interface_size_is_471_for_the_thesis_memory():
    assert DNC(4, 4, hidden_size=8, memory_slots=16, memory_width=64, read_heads=4).interface_size == 471
    assert make().interface_size == R * W + 3 * W + 5 * R + 3


@pytest.mark.parametrize("kernels", [True, False])
def test_lstm_gates_equal_lstm_cell_and_gradcheck(kernels, monkeypatch):
    """The fused step's controller (`nn.LSTMCell`'s two products, then `LSTMGates`) gives
    `nn.LSTMCell`'s `h` and `c` and the same gradients at its parameters and inputs; with autograd
    off, the same values; and `LSTMGates` passes `gradcheck`. With the CPU kernel for its backward
    and with the torch code that CUDA runs."""
    from dnc.fast.controller import LSTMGates, lstm_gates

    if not kernels:
        monkeypatch.setattr(fast_threads, "kernels", None)

    cell = make().controller
    g = torch.Generator().manual_seed(4)
    x = torch.randn(3, X + R * W, generator=g, dtype=torch.float64).requires_grad_()
    h0, c0 = (torch.randn(3, H, generator=g, dtype=torch.float64).requires_grad_() for _ in range(2))

    def fused(x, h0, c0):
        gates = torch.addmm(cell.bias_ih, x, cell.weight_ih.t()) + torch.addmm(cell.bias_hh, h0, cell.weight_hh.t())
        return lstm_gates(gates, c0)

    got, want = fused(x, h0, c0), cell(x, (h0, c0))
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    with torch.no_grad():
        for a, b in zip(fused(x, h0, c0), want, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    wrt = [*cell.parameters(), x, h0, c0]
    weights = [torch.randn(t.shape, generator=g, dtype=torch.float64) for t in got]
    for use in ((0, 1), (0,), (1,)):  # h and c, h alone, c alone
        grads = [torch.autograd.grad(sum((out[k] * weights[k]).sum() for k in use), wrt, retain_graph=True)
                 for out in (got, want)]
        for a, b in zip(*grads, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    gates = torch.randn(3, 4 * H, generator=g, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(LSTMGates.apply, (gates, c0))


@pytest.mark.parametrize("kernels", [True, False])
def test_squashed_interface_matches_the_plain_split_and_gradcheck(kernels, monkeypatch):
    """`SquashedInterface` (one Function: on the CPU two kernels, else the torch code that CUDA
    runs) against `squash_interface` (autograd): values, the gradient of a random functional of
    every part and of a few parts alone, and `gradcheck`."""
    from dnc.fast.controller import SquashedInterface
    from dnc.interface import INTERFACE_PARTS, squash_interface

    if not kernels:
        monkeypatch.setattr(fast_threads, "kernels", None)

    g = torch.Generator().manual_seed(3)
    xi = (3 * torch.randn(4, DNC(1, 1, memory_width=W, read_heads=R).interface_size, generator=g,
                          dtype=torch.float64)).requires_grad_()
    clip = 2.5  # some entries beyond it: their gradient is zero in both
    got = SquashedInterface.apply(xi, R, W, clip)
    want = squash_interface(xi.clamp(-clip, clip), R, W)
    assert [p.shape for p in got] == [want[name].shape for name in INTERFACE_PARTS]
    for a, name in zip(got, INTERFACE_PARTS, strict=True):
        torch.testing.assert_close(a, want[name], rtol=0, atol=1e-15)
    weights = [torch.randn(p.shape, generator=g, dtype=torch.float64) for p in got]
    for use in (range(len(INTERFACE_PARTS)), (0,), (7, 8), (10, 11), (9,)):
        grads = [torch.autograd.grad(sum((parts[i] * weights[i]).sum() for i in use), xi, retain_graph=True)[0]
                 for parts in (got, [want[name] for name in INTERFACE_PARTS])]
        torch.testing.assert_close(grads[0], grads[1], rtol=1e-12, atol=1e-14)
    assert (xi.abs() > clip).any()
    assert torch.autograd.gradcheck(lambda x: SquashedInterface.apply(x, R, W, clip), (xi,))
    assert torch.autograd.gradcheck(lambda x: SquashedInterface.apply(x, R, W, None), (xi,))


def test_interface_and_lstm_kernels_in_float32_and_without_autograd():
    """The float32 compilations of the interface and LSTM kernels against torch's float32
    functions, with and without the clip, and the fused interface without autograd gives the
    values it gives with autograd, bit for bit."""
    from dnc.fast.controller import LSTMGates, squashed_parts
    from dnc.interface import INTERFACE_PARTS, squash_interface

    g = torch.Generator().manual_seed(5)
    size = DNC(1, 1, memory_width=W, read_heads=R).interface_size
    xi = (12 * torch.randn(6, size, generator=g)).requires_grad_()
    for clip in (20.0, None):
        got = _squash(xi, clip)
        want = squash_interface(xi if clip is None else xi.clamp(-clip, clip), R, W)
        for a, name in zip(got, INTERFACE_PARTS, strict=True):
            torch.testing.assert_close(a, want[name], rtol=2e-7, atol=1e-7)
        weights = [torch.randn(p.shape, generator=g) for p in got]
        grads = [torch.autograd.grad(sum((p * w).sum() for p, w in zip(parts, weights, strict=True)), xi)[0]
                 for parts in (_squash(xi, clip), [want[name] for name in INTERFACE_PARTS])]
        torch.testing.assert_close(grads[0], grads[1], rtol=1e-6, atol=1e-6)
        with torch.no_grad():
            for a, b in zip(squashed_parts(xi, R, W, clip), got, strict=True):
                assert torch.equal(a, b)
    gates = (3 * torch.randn(5, 4 * H, generator=g)).requires_grad_()
    c0 = torch.randn(5, H, generator=g).requires_grad_()
    h, c = LSTMGates.apply(gates, c0)
    i, f, gg, o = gates.chunk(4, 1)
    c_want = torch.sigmoid(f) * c0 + torch.sigmoid(i) * torch.tanh(gg)
    h_want = torch.sigmoid(o) * torch.tanh(c_want)
    torch.testing.assert_close(h, h_want, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(c, c_want, rtol=1e-6, atol=1e-6)
    wh, wc = torch.randn(5, H, generator=g), torch.randn(5, H, generator=g)
    got = torch.autograd.grad((h * wh + c * wc).sum(), (gates, c0))
    want = torch.autograd.grad((h_want * wh + c_want * wc).sum(), (gates, c0))
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def _squash(xi, clip):
    """`SquashedInterface` with the test's sizes."""
    from dnc.fast.controller import SquashedInterface

    return SquashedInterface.apply(xi, R, W, clip)


@pytest.mark.parametrize("kw", [dict(), dict(sparse_k=3)])
def test_shapes_and_float32_default(kw):
    torch.manual_seed(0)
    model = DNC(X, Y, hidden_size=H, memory_slots=N, memory_width=W, read_heads=R, **kw)
    T, B = 4, 2
    y, s = model(torch.randn(T, B, X))
    assert y.shape == (T, B, Y) and y.dtype == torch.float32
    K = kw.get("sparse_k", 0)
    want = dict(h=(B, H), c=(B, H), r=(B, R, W), memory=(B, N, W), usage=(B, N), precedence=(B, N),
                write_weights=(B, N), read_weights=(B, R, N),
                link=(B, N, K) if K else (B, N, N), link_index=(B, N, K) if K else (B, N, 0))
    assert {f: tuple(t.shape) for f, t in zip(s._fields, s, strict=True)} == want
    assert s.link_index.dtype == torch.int32
    y1, s1 = model.step(torch.randn(B, X), s)
    assert y1.shape == (B, Y) and isinstance(s1, DNCState)


def test_memory_can_be_larger_at_test_time():
    model = make()
    s = model.initial_state(2, memory_slots=4 * N)
    y, s = model(inputs(5, 2), s)
    assert s.memory.shape == (2, 4 * N, W) and s.link.shape == (2, 4 * N, 4 * N)
    sparse = make(sparse_k=3)
    _, s = sparse(inputs(5, 2), sparse.initial_state(2, memory_slots=29))
    assert s.link.shape == (2, 29, 3)


def test_wrong_input_shape_is_an_error():
    with pytest.raises(ValueError, match=r"\[T, B, 3\]"):
        make()(torch.zeros(2, 3))


# -- state helpers ----------------------------------------------------------------------------
@pytest.mark.parametrize("kw", [dict(), dict(sparse_k=3)])
def test_reset_mask_zeroes_only_masked_rows_and_equals_a_fresh_start(kw):
    model = make(**kw)
    _, s = model(inputs(6, 3))
    mask = torch.tensor([False, True, False])
    r = s.reset(mask)
    fresh = model.initial_state(3)
    for name, a, b, f in zip(s._fields, s, r, fresh, strict=True):
        assert torch.equal(b[1], f[1]), name
        assert torch.equal(b[0], a[0]) and torch.equal(b[2], a[2]), name
    x = inputs(4, 3, seed=2)
    y_reset, _ = model(x, r)
    y_fresh, _ = model(x[:, 1:2])
    torch.testing.assert_close(y_reset[:, 1:2], y_fresh, rtol=0, atol=1e-12)


def test_detach_to_and_numpy_round_trip(tmp_path):
    model = make(sparse_k=3)
    y, s = model(inputs(3, 2))
    d = s.detach()
    assert all(not t.requires_grad for t in d)
    s32 = s.to(torch.float32)
    assert s32.memory.dtype == torch.float32 and s32.link_index.dtype == torch.int32
    assert s.to("cpu").memory.device.type == "cpu"
    path = tmp_path / "state.npz"
    np.savez_compressed(path, **s.to_numpy())
    with np.load(path, allow_pickle=False) as f:
        back = DNCState.from_numpy(dict(f))
    for a, b in zip(s, back, strict=True):
        assert torch.equal(a.detach(), b)
    with pytest.raises(KeyError, match="memory"):
        DNCState.from_numpy({k: v for k, v in s.to_numpy().items() if k != "memory"})
    # a state saved when the columns were int64 loads with int32 columns and steps on the same
    old = s.to_numpy()
    old["link_index"] = old["link_index"].astype(np.int64)
    back = DNCState.from_numpy(old)
    assert back.link_index.dtype == torch.int32 and torch.equal(back.link_index, s.link_index)
    x = inputs(2, 2, seed=3)
    torch.testing.assert_close(model(x, back)[0], model(x, s.detach())[0], rtol=0, atol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("kw", [dict(), dict(sparse_k=3)])
def test_cuda_matches_cpu(kw):
    model = make(**kw)
    x = inputs(5, 2)
    y_cpu, _ = model(x)
    y_gpu, s = model.to("cuda")(x.cuda())
    assert s.memory.is_cuda
    torch.testing.assert_close(y_gpu.cpu(), y_cpu, rtol=1e-9, atol=1e-9)


# -- sequence, step, truncation, batches ------------------------------------------------------
def step_by_step(model, x):
    """`step` over `x [T, B, X]` from the zero state: the outputs `[T, B, Y]`, the output layer's
    inputs `[h_t ; flatten(r_t)]` `[T, B, H + R W]` and the final state."""
    ys, features, s = [], [], None
    for x_t in x.unbind(0):
        y_t, s = model.step(x_t, s)
        f_t = torch.cat([s.h, s.r.reshape(s.batch_size, -1)], dim=-1)
        assert torch.equal(y_t, model.output(f_t))  # the same product on the same [B, F] operands
        ys.append(y_t)
        features.append(f_t)
    return torch.stack(ys), torch.stack(features), s


def assert_same_output_layer(model, got, want, features):
    """`got` and `want` are the output layer `y = W_y f + b_y` of the same `features` `[..., F]`,
    computed as products of different shapes: within the rounding any two summation orders allow.

    `step` applies the layer to `[B, F]`, `forward` once to the whole sequence `[T B, F]`, and BLAS
    chooses its kernel (blocking, summation order, FMA or not) by the product's shape and by the CPU:
    on some CPUs the two differ in the last bits (by one ulp in float64 on a Xeon with AVX-512; by up
    to 6e-17, a few ulps of `y`, on an AMD EPYC with MKL_CBWR=COMPATIBLE), on others they agree.
    Whatever the order, a floating-point sum of the `F` products and the bias is within
    `gamma_{F+1} (|W_y| |f| + |b_y|)` of the exact value, with `gamma_n = n u / (1 - n u)` and `u`
    the unit roundoff (Higham, Accuracy and Stability of Numerical Algorithms, 2nd ed., §3.1; it
    holds for any order, with or without FMA), so two of them are within twice that: for `F = 26`
    in float64 `6.0e-15` times the terms' absolute sum, about 27 ulps of that sum (here 6e-16 to
    1.7e-15). It covers nothing but this one product's rounding: the callers compare every input
    to it (the states) bit for bit."""
    n = features.shape[-1] + 1
    u = torch.finfo(features.dtype).eps / 2
    gamma = n * u / (1 - n * u)
    weight, bias = model.output.weight.detach(), model.output.bias.detach()
    with torch.no_grad():
        bound = 2 * gamma * (features.abs() @ weight.abs().t() + bias.abs())
        diff = (got - want).abs()
    assert (diff <= bound).all(), (diff.max().item(), bound.min().item())


@pytest.mark.parametrize("kw", all_variants())
def test_step_gives_exactly_the_sequence_states_and_its_outputs(kw):
    """`step` runs the sequence's computation: the states after each step are `forward`'s bit for
    bit; the outputs differ at most by the rounding of the output product, which `forward` takes
    once for the whole sequence (`assert_same_output_layer`)."""
    model = make(**kw)
    x = inputs(6, 2)
    y_seq, s_seq = model(x)
    y_steps, features, s = step_by_step(model, x)
    for a, b in zip(s, s_seq, strict=True):
        assert torch.equal(a, b)
    assert_same_output_layer(model, y_steps, y_seq, features)


def test_steps_without_autograd_see_every_change_of_the_controller_weights():
    """Without autograd the controller's joined `[W_ih, W_hh]` is kept between calls (rollouts
    step one timestep per call); an optimizer step or a loaded state must still be seen."""
    model, fresh = make(), make(seed=5)
    x = inputs(3, 2)
    with torch.no_grad():
        model(x)
    model(x)[0].sum().backward()
    torch.optim.SGD(model.parameters(), lr=0.5).step()  # in place, as training does
    reference = make(seed=9)
    reference.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert torch.equal(model(x)[0], reference(x)[0])
        model.load_state_dict(fresh.state_dict())
        assert torch.equal(model(x)[0], fresh(x)[0])
        model.controller.bias_hh.add_(1.0)
        fresh.controller.bias_hh.add_(1.0)
        assert torch.equal(model.step(x[0])[0], fresh.step(x[0])[0])

@pytest.mark.parametrize("kw", all_variants())
def test_chunked_tbptt_equals_whole_sequence_forward(kw):
    model = make(**kw)
    x = inputs(9, 2)
    y_all, s_all = model(x)
    y1, s = model(x[:4])
    y2, s = model(x[4:], s.detach())
    for a, b in zip(s, s_all, strict=True):  # the same steps on the same values
        assert torch.equal(a, b)
    # the output layer runs on [4 B, F] and [5 B, F] against [9 B, F]: see assert_same_output_layer
    assert_same_output_layer(model, torch.cat([y1, y2]), y_all, step_by_step(model, x)[1])


@pytest.mark.parametrize("kw", all_variants())
def test_batch_of_two_equals_two_batches_of_one(kw):
    model = make(**kw)
    x = inputs(7, 2)
    y, s = model(x)
    loss = (y**2).sum()
    grads = torch.autograd.grad(loss, list(model.parameters()))
    grads_single = None
    for b in range(2):
        y_b, s_b = model(x[:, b : b + 1])
        torch.testing.assert_close(y_b, y[:, b : b + 1], rtol=0, atol=1e-12)
        for a, c in zip(s_b, s, strict=True):
            torch.testing.assert_close(a, c[b : b + 1], rtol=0, atol=1e-12)
        g = torch.autograd.grad((y_b**2).sum(), list(model.parameters()))
        grads_single = g if grads_single is None else [p + q for p, q in zip(grads_single, g, strict=True)]
    for a, c in zip(grads, grads_single, strict=True):
        torch.testing.assert_close(a, c, rtol=1e-10, atol=1e-12)


def test_sparse_equals_dense_when_k_covers_every_slot():
    dense, sparse = make(), make(sparse_k=N)
    x = inputs(8, 2)
    y_d, s_d = dense(x)
    y_s, s_s = sparse(x)
    torch.testing.assert_close(y_s, y_d, rtol=0, atol=1e-12)
    torch.testing.assert_close(Lk.sparse_to_dense(s_s.link, s_s.link_index), s_d.link, rtol=0, atol=1e-12)
    g_d = torch.autograd.grad(y_d.pow(2).sum(), list(dense.parameters()))
    g_s = torch.autograd.grad(y_s.pow(2).sum(), list(sparse.parameters()))
    for a, b in zip(g_s, g_d, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("sparse_k", [0, 3])
@pytest.mark.parametrize("kernels", [True, False])
@pytest.mark.parametrize("path", ["autograd", "no_grad", "in_place", "step", "memory_checkpoint"])
def test_every_path_of_the_fast_layer_equals_the_reference_step(sparse_k, kernels, path, monkeypatch):
    """The fast layer against `DNC.reference_step` on each of its paths: with and without autograd,
    in place, one `step` at a time, with a memory checkpoint; dense and sparse; the Numba kernels or
    torch's operations. The final state is compared field by field, and under autograd the gradients
    of the weights and of the initial memory too."""
    if not kernels:
        monkeypatch.setattr(fast_threads, "kernels", None)
    fast = make(sparse_k=sparse_k, memory_checkpoint=2 if path == "memory_checkpoint" else 0)
    reference = make(sparse_k=sparse_k, fused=False)
    x, B = inputs(6, 2), 2

    def run(model):
        state = model.initial_state(B, dtype=torch.float64)
        memory = torch.randn(B, N, W, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
        state = state._replace(memory=memory.requires_grad_(torch.is_grad_enabled()))
        if path == "step":
            ys, final = [], state
            for x_t in x.unbind(0):
                y_t, final = model.step(x_t, final)
                ys.append(y_t)
            y = torch.stack(ys)
        else:
            y, final = model(x, state, in_place=path == "in_place")
        grads = []
        if torch.is_grad_enabled():
            grads = torch.autograd.grad(y.square().sum(), [*model.parameters(), state.memory])
        return [y, *final], grads

    with torch.no_grad() if path in ("no_grad", "in_place") else torch.enable_grad():
        got, got_grads = run(fast)
        want, want_grads = run(reference)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a.detach(), b.detach(), rtol=0, atol=1e-12)
    assert len(got_grads) == len(want_grads)
    for a, b in zip(got_grads, want_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("kw", [dict(), dict(sparse_k=3), dict(stop_usage_gradient=False)])
def test_fused_equals_autograd_reference_in_values_and_gradients(kw):
    fast, ref = make(**kw), make(fused=False, **kw)
    x = inputs(8, 2)
    y_f, _ = fast(x)
    y_r, _ = ref(x)
    torch.testing.assert_close(y_f, y_r, rtol=0, atol=1e-12)
    for a, b in zip(torch.autograd.grad(y_f.sum(), list(fast.parameters())),
                    torch.autograd.grad(y_r.sum(), list(ref.parameters())), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


# -- gradients --------------------------------------------------------------------------------
@pytest.mark.parametrize("kw", [dict(), dict(fused=False), dict(sparse_k=3)])
def test_gradcheck_through_full_steps_with_allocation(kw):
    """float64 numerical gradients through 4 steps w.r.t. the inputs and the interface layer.

    The usage's stop-gradient (DeepMind's, on by default) is switched off: it deliberately makes the
    analytical gradient differ from the numerical one.
    """
    model = make(clip=None, stop_usage_gradient=False, **kw)
    with torch.no_grad():  # lean on allocation so that its path carries the gradient
        model.interface.bias[interface_offsets()[7]] = 2.0  # allocation gate
        model.interface.bias[interface_offsets()[8]] = 2.0  # write gate
    x = inputs(4, 2).requires_grad_()
    weight = model.interface.weight.detach().clone().requires_grad_()
    bias = model.interface.bias.detach().clone().requires_grad_()

    def run(x, weight, bias):
        params = dict(model.named_parameters())
        params["interface.weight"], params["interface.bias"] = weight, bias
        y, s = torch.func.functional_call(model, params, (x,))
        return y, s.memory, s.read_weights

    # every entry of the inputs and the interface bias; the interface weight along random directions
    assert torch.autograd.gradcheck(lambda x, b: run(x, weight.detach(), b), (x, bias), atol=1e-6, rtol=1e-4)
    assert torch.autograd.gradcheck(run, (x, weight, bias), atol=1e-6, rtol=1e-4, fast_mode=True)


@pytest.mark.parametrize("rows", [3, 4096])
def test_controller_weights_gradient_summed_over_the_steps_equals_the_reference(rows, monkeypatch):
    """The fast layer takes the controller's weight gradient over many steps at once
    (`SequenceProduct`, in parts of `ROWS` rows): the same gradients as autograd's step by step, a
    second backward through a kept graph the same again, a loss on the first steps only its own,
    and float64 numerical gradients of the controller's weights agree."""
    from dnc.fast.controller import SequenceProduct

    monkeypatch.setattr(SequenceProduct, "ROWS", rows)  # 3: a part every two steps of B = 2
    fast, ref = make(), make(fused=False)
    x = inputs(7, 2)
    y_f, _ = fast(x)
    y_r, _ = ref(x)
    weights = lambda m: [m.controller.weight_ih, m.controller.weight_hh, m.controller.bias_ih]  # noqa: E731
    for loss_f, loss_r in [(y_f.sum(), y_r.sum()), ((y_f[:3] ** 2).sum(), (y_r[:3] ** 2).sum())]:
        got = torch.autograd.grad(loss_f, weights(fast), retain_graph=True)
        again = torch.autograd.grad(loss_f, weights(fast), retain_graph=True)
        want = torch.autograd.grad(loss_r, weights(ref), retain_graph=True)
        for a, b, c in zip(got, again, want, strict=True):
            torch.testing.assert_close(a, c, rtol=1e-9, atol=1e-12)
            assert torch.equal(a, b)

    def run(weight_hh, bias_ih):
        params = dict(fast.named_parameters())
        params["controller.weight_hh"], params["controller.bias_ih"] = weight_hh, bias_ih
        return torch.func.functional_call(fast, params, (inputs(4, 2),))[0]

    args = (fast.controller.weight_hh.detach().clone().requires_grad_(),
            fast.controller.bias_ih.detach().clone().requires_grad_())
    assert torch.autograd.gradcheck(run, args, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_previous_read_vectors_reach_the_controller():
    model = make()
    _, s = model(inputs(3, 2))
    assert s.r.abs().sum() > 0
    r = s.r.detach().clone().requires_grad_()
    s = s.detach()._replace(r=r)
    y, s2 = model.step(inputs(1, 2, seed=5)[0], s)
    (g,) = torch.autograd.grad(s2.h.sum(), r)
    assert g.abs().min() > 0  # every read-vector entry feeds the next step's controller
    y_zero, _ = model.step(inputs(1, 2, seed=5)[0], s._replace(r=torch.zeros_like(r)))
    assert not torch.allclose(y, y_zero)


@pytest.mark.parametrize("kw", [dict(), dict(sparse_k=3)])
def test_keys_strengths_and_gates_receive_gradient(kw, monkeypatch):
    model = make(**kw)
    captured = []
    owner = model._stepper if model.fused else model  # the layer that splits the interface
    original = owner.split_interface

    def spy(*args):
        xi = args[-1]
        xi.retain_grad()
        captured.append(xi)
        return original(*args)

    monkeypatch.setattr(owner, "split_interface", spy)
    y, _ = model(inputs(5, 2))
    y.pow(2).sum().backward()
    sizes = dict(read_keys=R * W, read_strengths=R, write_key=W, write_strength=1, erase=W,
                 write_vector=W, free_gates=R, allocation_gate=1, write_gate=1, read_modes=3 * R)
    grad = torch.stack([xi.grad for xi in captured[:-1]])  # the last step's writes only affect later steps
    start = 0
    for name, size in sizes.items():
        part = grad[..., start : start + size]
        assert part.abs().sum() > 0, f"{name} gets no gradient"
        start += size


def test_no_nan_or_inf_with_zero_memory_and_zero_keys():
    model = make()
    with torch.no_grad():
        model.interface.weight.zero_()
        model.interface.bias.zero_()  # zero keys, and keys meet an all-zero memory at step 1
    x = inputs(4, 2).requires_grad_()
    y, s = model(x)
    y.sum().backward()
    assert torch.isfinite(y).all() and all(torch.isfinite(t).all() for t in s)
    assert torch.isfinite(x.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


@pytest.mark.parametrize("kw", [dict(), dict(sparse_k=3)])
def test_allocation_writes_march_through_free_slots(kw):
    """With the write and allocation gates open and nothing freed, each step writes (almost all of
    its weight) to a slot no earlier step used, until the memory is full.

    Catches a sparse link that sorts the write weights in place (every allocation in slot 0).
    """
    model = make(**kw)
    offsets = interface_offsets()
    with torch.no_grad():
        model.interface.weight.zero_()
        model.interface.bias.zero_()
        model.interface.bias[offsets[6] : offsets[7]] = -20.0  # free gates closed
        model.interface.bias[offsets[7]] = 20.0  # allocation gate open
        model.interface.bias[offsets[8]] = 20.0  # write gate open
    s, used = None, []
    for t in range(N):
        _, s = model.step(inputs(1, 2, seed=t)[0], s)
        assert (s.write_weights.max(-1).values > 0.99).all()
        used.append(s.write_weights.argmax(-1))
    used = torch.stack(used, 1)  # (B, N)
    assert used[:, 0].tolist() == [0, 0]  # ties in an empty memory go to the first slot
    for b in range(2):
        assert sorted(used[b].tolist()) == list(range(N)), used[b]


# -- learning ---------------------------------------------------------------------------------
def test_copy_task_learns():
    """A short copy-task run: the loss falls well below the untrained loss (about 6 s)."""
    from dnc import tasks

    torch.set_num_threads(min(2, torch.get_num_threads()))
    result = tasks.quick_learning_check(iterations=400, seed=0)
    assert result["final_loss"] < 0.5 * result["initial_loss"], result


@pytest.mark.parametrize("kernels", [True, False])
@pytest.mark.parametrize("kw", all_variants())
def test_in_place_steps_give_the_same_values_and_reuse_the_buffers(kw, kernels, monkeypatch):
    if not kernels:
        monkeypatch.setattr(fast_threads, "kernels", None)
    model = make(**kw)
    x = inputs(5, 3)
    with torch.no_grad():
        y_ref, s_ref = model(x)
        state = model.initial_state(3, dtype=torch.float64)
        first_link = state.link  # held, so that a rebuilt link cannot land in its freed block
        memory, link = state.memory.data_ptr(), first_link.data_ptr()
        ys = []
        for t in range(5):
            y, state = model.step(x[t], state, in_place=True)
            ys.append(y)
    torch.testing.assert_close(torch.stack(ys), y_ref, rtol=0, atol=1e-12)
    for a, b in zip(state, s_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    if not model.fused:  # in place is the fast layer's; the reference step allocates
        return
    assert state.memory.data_ptr() == memory
    assert (state.link.data_ptr() == link) == (not model.sparse_k)  # the sparse link is rebuilt each step


def test_in_place_steps_refuse_autograd():
    model = make()
    with pytest.raises(ValueError, match="no_grad"):
        model.step(inputs(1, 2)[0], None, in_place=True)


def assert_same_up_to_the_builds_rounding(got, want):
    """`got` and `want` are the same model run with the kernels of `dnc.fast.kernels.PARALLEL` in their
    `parallel=True` builds and in their serial builds: equal up to a few roundings.

    The two builds are separate LLVM compilations of one source under `fastmath`, which lets LLVM
    vectorise and reassociate a sum (or cancel `x + y - y`) differently in each, depending on the
    CPU it compiles for: on this AVX2 machine they write the same bits, compiled for another
    (`NUMBA_CPU_NAME=generic`) `link_backward` wrote one ulp more or less in some entries
    (`test_parallel_builds_split_the_batch_exactly_and_agree_with_the_serial_builds` in
    tests/test_dnc_addressing.py). Measured: one ulp up or down at random in every output of every
    parallel kernel call moved the outputs and the gradients of this test's runs (5 steps, forward
    and backward) by at most 1.1 eps times the largest entry of each array, so 16 eps of it leaves
    room for a few such ulps per call and is still a few ulps of each array's scale."""
    for a, b in zip(got, want, strict=True):
        scale = b.abs().max().item()
        torch.testing.assert_close(a, b, rtol=0, atol=16 * torch.finfo(b.dtype).eps * scale)


@pytest.mark.parametrize("mode", ["pool", "numba"])
@pytest.mark.parametrize("kw", [dict(), dict(sparse_k=3)])
def test_kernels_on_two_threads_give_the_values_of_one_thread(kw, mode, monkeypatch):
    """Every kernel on two threads, split across the pool's Python threads or run by the
    `parallel=True` builds on Numba's threads (and, in Numba's mode, the kernels without a parallel
    build split across the pool): each sample's arithmetic is the same compiled code,
    whichever thread runs it, so the outputs and gradients equal bit for bit those of the same
    builds on one thread (the serial run for the pool, which runs the serial builds; the parallel
    builds on one of Numba's threads for Numba). The parallel builds also give the serial run's
    values, up to the rounding in which the two compilations may differ
    (`assert_same_up_to_the_builds_rounding`)."""
    model, x = make(**kw), inputs(5, 3)

    def run():
        y, _ = model(x)
        return [y, *torch.autograd.grad(y.pow(2).sum(), list(model.parameters()))]

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        monkeypatch.setattr(fast_threads, "KERNEL_THREADS", "serial")
        serial = run()
        monkeypatch.setattr(fast_threads, "KERNEL_THREADS", mode)
        ran = []
        monkeypatch.setattr(fast_threads, "SPLIT_MIN_ELEMENTS", dict.fromkeys(fast_threads.kernels.KERNELS, 0))
        monkeypatch.setattr(fast_threads, "_POOL", None)
        monkeypatch.setattr(fast_threads, "_POOL_SIZE", 0)
        if mode == "pool":
            threaded = run()
        else:
            parallel = fast_threads.kernels.run_parallel
            monkeypatch.setattr(fast_threads.kernels, "run_parallel",
                                lambda name, *a: (ran.append(name), parallel(name, *a)))
            threaded = run()
            monkeypatch.setattr(fast_threads.kernels, "run_parallel", lambda name, n, *a: parallel(name, 1, *a))
            one_thread = run()  # the same parallel builds, on one of Numba's threads
    finally:
        torch.set_num_threads(threads)
    if mode == "pool":
        assert fast_threads._POOL is not None  # the pool did run parts
        for a, b in zip(threaded, serial, strict=True):
            assert torch.equal(a, b)
    else:  # every parallel build the model calls ran, and the pool took the others' parts
        assert fast_threads._POOL is not None
        link = ["sparse_mix_forward", "sparse_mix_backward"] if kw else ["link_forward", "link_backward"]
        called = {"content_similarity", "erase_write_forward", "erase_write_backward", *link}
        assert set(ran) == called & set(fast_threads.kernels.PARALLEL) and ran
        for a, b in zip(threaded, one_thread, strict=True):
            assert torch.equal(a, b)
        assert_same_up_to_the_builds_rounding(threaded, serial)


def test_bad_kernel_threads_setting_is_refused(monkeypatch):
    monkeypatch.setattr(fast_threads, "KERNEL_THREADS", "openmp")
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with pytest.raises(ValueError, match="KERNEL_THREADS.*'openmp'"):
            make()(inputs(2, 3))
    finally:
        torch.set_num_threads(threads)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_a_child_forked_after_numba_threads_ran_uses_the_pool():
    """GNU OpenMP does not survive a fork: a child forked after the parent's Numba threads ran
    must not start them again (Numba terminates it: "fork() called from a process already using
    GNU OpenMP"). It uses the pool and gets the values the parent gets with the same arithmetic
    (torch's own OpenMP threads do not survive a fork either, so the child's torch runs on one
    thread, and only the kernels are told of two: the parent's reference is its run on one thread,
    with the kernels' serial builds, which the pool runs on parts of the batch)."""
    if fast_threads.kernels.threading_layer() != "omp":
        pytest.skip(f"Numba's threading layer here is {fast_threads.kernels.threading_layer()}, not OpenMP")
    code = textwrap.dedent("""
        import os, torch
        from dnc import DNC
        from dnc.fast import threads as fast_threads
        torch.set_num_threads(2)
        torch.manual_seed(0)
        model, x = DNC(3, 2, 8, 16, 4, 2), torch.randn(4, 3, 3)
        def run():
            y, _ = model(x)
            return torch.autograd.grad(y.pow(2).sum(), list(model.parameters()))[0]
        run()
        assert fast_threads.kernel_threading() == "numba" and fast_threads._NUMBA_STARTED
        # what the child computes: torch on one thread, the kernels' serial builds (its pool runs
        # them on parts of the batch; the parallel builds, a separate compilation, may differ in
        # the last bits on some CPUs)
        torch.set_num_threads(1)
        parent = run()
        torch.set_num_threads(2)
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:
            torch.set_num_threads(1)
            torch.get_num_threads = lambda: 2
            ok = fast_threads.kernel_threading() == "pool" and torch.equal(run(), parent)
            os.write(w, b"ok" if ok else b"bad")
            os._exit(0)
        _, status = os.waitpid(pid, 0)
        print(os.read(r, 8).decode() if status == 0 else f"child status {status}")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, GOMP_SPINCOUNT="10000"), cwd=str(ROOT))
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "ok", (out.stdout, out.stderr[-2000:])


@pytest.mark.parametrize("kw", [dict(), dict(sparse_k=3)])
def test_fused_without_kernels_equals_with_kernels(kw, monkeypatch):
    """The torch code that CUDA runs gives the CPU kernels' values and gradients."""
    model = make(**kw)
    x = inputs(6, 2)
    y_k, _ = model(x)
    g_k = torch.autograd.grad(y_k.pow(2).sum(), list(model.parameters()))
    monkeypatch.setattr(fast_threads, "kernels", None)
    monkeypatch.setattr(Lk, "_INT32_INDEX", False)  # CUDA's gathers and scatters get int64 indices
    y_t, _ = model(x)
    g_t = torch.autograd.grad(y_t.pow(2).sum(), list(model.parameters()))
    torch.testing.assert_close(y_t, y_k, rtol=0, atol=1e-12)
    for a, b in zip(g_t, g_k, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


# -- activation memory ------------------------------------------------------------------------
def _bench_saved_bytes():
    """`saved_bytes` of bench/bench_dnc.py: the benchmark's own count."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "bench_dnc.py"
    spec = importlib.util.spec_from_file_location("bench_dnc", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.saved_bytes


def test_sparse_step_saves_at_most_its_budget_per_slot():
    """The bytes autograd keeps per timestep, counted as the benchmark counts them, grow with the
    memory size `N` by no more than what the sparse step needs per slot (float32 and int32 are
    4 bytes; per sample, slot and step):

    * the memory `M_t`: `W`;
    * the link's values and int32 columns: `2 K`;
    * the read weightings `w^r_t` and the read content's cosine similarity: `2 R`;
    * seven vectors: the write content's similarity, the two memory norms (before and after the
      write), `u_t`, the sort's int32 permutation, `w^w_t`, `p_t`: `7`;
    * and once per sequence the initial (or final) state: `W + 2 K + R + 3`.

    A small controller (`H = 3`) against `N = 64` and `128` slots makes the slots dominate. Before
    `SparseLink`, `UsageAllocation` and `WeightedContent` the same count was 368 bytes per slot
    and step (more than twice this budget: int64 columns, four more `[B, N, K]`, seven more
    `[B, R, N]`, a dozen more `[B, N]`).
    """
    saved_bytes = _bench_saved_bytes()
    T, B, K, W, R, Hc, Xc = 5, 2, 2, 4, 2, 3, 2

    def per_step(n):
        torch.manual_seed(0)
        model = DNC(Xc, 2, hidden_size=Hc, memory_slots=n, memory_width=W, read_heads=R, sparse_k=K)
        x = torch.randn(T, B, Xc)
        nbytes, _ = saved_bytes(lambda: model(x)[0], model)
        return nbytes / T

    budget = 4 * B * ((W + 2 * K + 2 * R + 7) + (W + 2 * K + R + 3) / T)  # bytes per slot and step
    small, large = per_step(64), per_step(128)
    slope = (large - small) / 64
    assert slope <= budget, (slope, budget)
    assert slope >= 0.9 * budget  # the count sees the step's tensors (the budget is not loose)
    assert large <= 1.1 * budget * 128  # what does not grow with N is small here


# -- memory checkpoint --------------------------------------------------------------------------
def fast_variants():
    return [kw for kw in all_variants() if kw.get("fused", True)]


@pytest.mark.parametrize("kw", fast_variants() + [dict(stop_usage_gradient=False)])
@pytest.mark.parametrize("every", [2, 3, 20])
def test_memory_checkpoint_gives_exactly_the_same_values_and_gradients(kw, every):
    """The memories rebuilt in backward are those of the forward pass, so everything agrees
    exactly, gradients into the initial state included; T = 7 is not a multiple of `every`."""
    T, B = 7, 2
    results = []
    for spacing in (0, every):
        model = make(memory_checkpoint=spacing, **kw)
        state = model.initial_state(B, dtype=torch.float64)
        state = state._replace(memory=torch.randn(B, N, W, dtype=torch.float64,
                                                  generator=torch.Generator().manual_seed(5)).requires_grad_())
        y, final = model(inputs(T, B), state)
        (y.square().sum() + (final.memory * final.read_weights.sum(1).unsqueeze(-1)).sum()).backward()
        results.append((y, final, [p.grad for p in model.parameters()], state.memory.grad))
    (y0, s0, g0, m0), (y1, s1, g1, m1) = results
    assert torch.equal(y0, y1)
    for a, b in zip(s0, s1, strict=True):
        assert torch.equal(a, b)
    for a, b in zip(g0 + [m0], g1 + [m1], strict=True):
        assert torch.equal(a, b)


def test_memory_checkpoint_is_refused_by_the_reference_step():
    with pytest.raises(ValueError, match="memory_checkpoint is the fast layer's"):
        make(memory_checkpoint=3, fused=False)
    make(memory_checkpoint=1, fused=False)  # 0 and 1 keep every memory: nothing to refuse


def test_memory_checkpoint_keeps_the_memory_only_every_s_steps():
    """The saved bytes fall by exactly the memories not kept, `[B, N, W]` each (all of steps 1-10
    but 4 and 8 with S = 4), and backward rebuilds each segment once."""
    from dnc.fast import memory_tape
    from dnc.fast.perf import count_saved

    T, B = 10, 2
    counts, rebuilds = [], []
    original = memory_tape.MemoryTape.memory

    def counting(self, t):
        before = self.rebuilds
        out = original(self, t)
        rebuilds.append(self.rebuilds - before)
        return out

    for spacing in (0, 4):
        model = make(memory_checkpoint=spacing, sparse_k=3, dtype=torch.float32)
        with count_saved(exclude=list(model.parameters())) as counted:
            y, _ = model(inputs(T, B, dtype=torch.float32))
        counts.append(counted.nbytes)
        memory_tape.MemoryTape.memory = counting
        try:
            y.sum().backward()
        finally:
            memory_tape.MemoryTape.memory = original
    not_kept = T - 2  # M_4 and M_8 are kept; M_10, which step 10's read saves, is rebuilt
    assert counts[0] - counts[1] == not_kept * B * N * W * 4, counts
    assert sum(rebuilds) == 3  # segments 1-3, 5-7 and 9-10, each rebuilt once


def test_memory_checkpoint_is_off_without_autograd_and_rejects_bad_spacings():
    model = make(memory_checkpoint=3)
    with torch.no_grad():
        y, _ = model(inputs(4, 2))
    torch.testing.assert_close(y, make()(inputs(4, 2))[0].detach(), rtol=0, atol=0)
    with pytest.raises(ValueError, match="memory_checkpoint"):
        make(memory_checkpoint=-1)
    from dnc.fast.memory_tape import MemoryTape

    with pytest.raises(ValueError, match="every"):
        MemoryTape(1, lambda *a: a[0], torch.zeros(1, 2, 3))
    tape = MemoryTape(2, lambda *a: a[0], torch.zeros(1, 2, 3))
    with pytest.raises(ValueError, match="step 2 recorded after step 0"):
        tape.record(2, torch.zeros(1, 2, 3), torch.zeros(1, 2), torch.zeros(1, 3), torch.zeros(1, 3))


def test_memory_checkpoint_survives_a_second_backward_with_retain_graph():
    model = make(memory_checkpoint=3)
    y, _ = model(inputs(8, 2))
    (first,) = torch.autograd.grad(y.sum(), model.interface.weight, retain_graph=True)
    (second,) = torch.autograd.grad(y.sum(), model.interface.weight)
    assert torch.equal(first, second)


def test_memory_checkpoint_steps_aside_for_other_saved_tensor_hooks():
    """Inside another library's saved-tensor hooks (here `save_on_cpu`) the tape would hide the
    DNC's tensors from them: the DNC keeps its memories instead, says so, and stays correct."""
    plain, checkpointed = make(), make(memory_checkpoint=3)
    y0, _ = plain(inputs(7, 2))
    with torch.autograd.graph.save_on_cpu(), pytest.warns(UserWarning, match="memory_checkpoint is off"):
        y1, _ = checkpointed(inputs(7, 2))
    y0.sum().backward()
    y1.sum().backward()
    for a, b in zip(plain.parameters(), checkpointed.parameters(), strict=True):
        assert torch.equal(a.grad, b.grad)


@pytest.mark.parametrize("clip", [20.0, None])
@pytest.mark.parametrize("where", ["input", "read_strength"])
@pytest.mark.parametrize("kw", [dict(), dict(sparse_k=3), dict(memory_checkpoint=2)])
def test_a_non_finite_interface_gives_the_reference_result_on_the_fast_path(clip, where, kw):
    """A NaN (from the input) or an inf (in the interface's bias, at a read strength) reaches the
    interface: the fast layer (whose kernels assume finite numbers) gives what the reference step
    gives, NaN where it gives NaN, with and without autograd and in place, so a diverged model is
    seen. A clipped inf is +-clip on both paths, and only then do the outputs stay finite."""
    fast = make(clip=clip, **kw)
    reference = make(clip=clip, fused=False, sparse_k=kw.get("sparse_k", 0))
    x = inputs(4, 2)
    with torch.no_grad():
        if where == "input":
            x[1, 0, 0] = float("nan")
        else:
            for model in (fast, reference):
                model.interface.bias[interface_offsets()[1]] = float("inf")

    def run(model, **how):
        y, state = model(x, **how)
        return [y, *state]

    want = run(reference)
    diverged = where == "input" or clip is None
    assert any(not torch.isfinite(t).all() for t in want) == diverged
    with torch.no_grad():
        quiet, in_place = run(fast), run(fast, in_place=True)
    got = run(fast)
    got[0].sum().backward()  # a step taken by the reference inside a fast sequence has a backward too
    for result in (got, quiet, in_place):
        for a, b in zip(result, want, strict=True):
            assert torch.equal(torch.isnan(a), torch.isnan(b))
            finite = torch.isfinite(b)
            torch.testing.assert_close(a[finite], b[finite], rtol=0, atol=1e-12)


def test_a_copy_or_a_replica_of_the_module_steps_with_its_own_parameters():
    """The fast layer's stepper reads the module it is called for: a deep copy, and a shallow replica
    sharing the stepper (as `nn.DataParallel`'s replicas share attributes), step with their own weights."""
    import copy

    model, x = make(), inputs(3, 2)
    twin = copy.deepcopy(model)
    with torch.no_grad():
        twin.interface.bias.add_(0.5)
        twin.controller.weight_ih.mul_(2.0)
    replica = copy.copy(model)
    replica._modules = dict(model._modules)  # as nn.DataParallel's replicas: their own dict of layers
    replica.interface, replica.controller = twin.interface, twin.controller  # its own layers, the same stepper
    assert replica._stepper is model._stepper
    with torch.no_grad():
        y, y_twin, y_replica = model(x)[0], twin(x)[0], replica(x)[0]
        reference = make(fused=False)
        reference.load_state_dict(twin.state_dict())
        y_reference = reference(x)[0]
    assert not torch.allclose(y, y_twin)
    torch.testing.assert_close(y_twin, y_reference, rtol=0, atol=1e-12)
    torch.testing.assert_close(y_replica, y_reference, rtol=0, atol=1e-12)
