"""The fast layer's controller and interface: the LSTM cell and the interface's clip and squashing,
each as one autograd Function.

* `LSTMGates`: the controller's LSTM cell (eq. 1) after its one product; the same values as
  `nn.LSTMCell`'s, saving the squashed gates and the two cells where autograd keeps about ten
  `[B, H]` tensors.
* `SquashedInterface`: the clip and the squashing of the interface vector (eq. 2), the same values
  as `dnc.interface.squash_interface` after a clamp; one graph node where autograd makes about
  sixteen, which at the DNC's sizes cost more in bookkeeping than in arithmetic.

On the CPU their kernels are in `dnc.fast.kernels`; elsewhere torch's operations.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.autograd.function import once_differentiable

from ..interface import INTERFACE_PARTS, interface_sizes, part_shapes, squash_interface
from .threads import run, use_kernels


def lstm_gates(gates: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The controller's LSTM cell (eq. 1) as `nn.LSTMCell` computes it, gates ordered i, f, g, o:
    `(h_t, c_t)` from the pre-activations `gates [B, 4H]` and `c [B, H]`; with autograd one
    Function (`LSTMGates`)."""
    if torch.is_grad_enabled():
        return LSTMGates.apply(gates, c)
    return _lstm_gates(gates, c)


def _squashed_gates(gates):
    """`[i, f, g, o]` as one `[B, 4H]` tensor from the pre-activations `[B, 4H]` (sigmoids, `g` a
    tanh): one sigmoid over all four quarters, then `g`'s quarter overwritten by its tanh, where
    four operations on `[B, H]` views cost more in dispatch than the wasted quarter's arithmetic.
    `gates` may be a transposed view (the controller's product is `[4H, B]`); the result is
    contiguous."""
    H = gates.shape[1] // 4
    gates = gates.contiguous()
    squashed = torch.sigmoid(gates)
    squashed[:, 2 * H:3 * H] = torch.tanh(gates[:, 2 * H:3 * H])
    return squashed


def _lstm_cell(squashed, c):
    """`(h_t, c_t, tanh(c_t))` from the squashed gates `[B, 4H]` and `c_{t-1} [B, H]`."""
    i, f, g, o = squashed.chunk(4, dim=1)
    c = torch.addcmul(f * c, i, g)
    tanh_c = torch.tanh(c)
    return o * tanh_c, c, tanh_c


def _lstm_gates(gates, c):
    """`(h_t, c_t)` from the gates' pre-activations `[B, 4H]` and `c_{t-1} [B, H]`."""
    return _lstm_cell(_squashed_gates(gates), c)[:2]


def joined_weights(weight_ih, weight_hh, bias_ih, bias_hh):
    """`([W_ih, W_hh] [4H, X + R W + H], b_ih + b_hh [4H, 1])` (`DNC._controller_weights`)."""
    return torch.cat([weight_ih, weight_hh], dim=1), (bias_ih + bias_hh).unsqueeze(1)


def controller_product(weight: torch.Tensor, bias: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
    """The gates' pre-activations `[B, 4H]` from the joined weights `[4H, K]`, `[4H, 1]` and
    `[x_t ; flatten(r_{t-1}) ; h_{t-1}]` `[B, K]`, taken transposed (`W inputs^T` `[4H, B]`): MKL
    shares a product with `4H` rows between its threads, where one with `B` rows (a few dozen) it
    hardly does."""
    return torch.addmm(bias, weight, inputs.t()).t()


class SequenceProduct:
    """`controller_product` for every step of one sequence under autograd, the weights' gradient
    taken over many steps at once.

    Autograd would give each step's product its own weight gradient, `grad^T inputs`: a product
    over `B` rows (a few dozen) writing all of `[4H, K]`, and a sum into the gradient so far, at
    every step; at the thesis's sizes (`[2048, 835]`, B = 16) these were a sixth of a training
    step. Here each step's backward gives its inputs' gradient only and keeps `(inputs, grad)`;
    the weights' gradient is one product over the kept steps (`[4H, n B] x [n B, K]`), taken when
    `ROWS` rows are kept (bounding the memory) and when the last step's backward has run. The sum
    is the same; only its order differs (to float rounding).

    `product = SequenceProduct(weight, bias)`, then `gates = product(inputs)` at each step.
    """

    ROWS = 4096
    """Kept rows (steps x batch) after which the weights' gradient so far is taken."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor):
        self.kept: list[tuple[torch.Tensor, torch.Tensor]] = []  # (inputs [B, K], grad [B, 4H])
        self.rows = 0
        self.summed: tuple[torch.Tensor, torch.Tensor] | None = None  # the gradient of taken steps
        self.weight, self.bias = _SummedGradient.apply(weight, bias, self)

    def __call__(self, inputs: torch.Tensor) -> torch.Tensor:
        return _StepProduct.apply(self.weight, self.bias, inputs, self)

    def keep(self, inputs: torch.Tensor, grad: torch.Tensor) -> None:
        self.kept.append((inputs, grad))
        self.rows += inputs.shape[0]
        if self.rows >= self.ROWS:
            self.take()

    def take(self) -> None:
        """Add the kept steps' `(grad^T inputs, sum(grad))` to `summed`, and forget them."""
        if not self.kept:
            return
        inputs = torch.cat([x for x, _ in self.kept])
        grad = torch.cat([g for _, g in self.kept])
        self.kept, self.rows = [], 0
        weight, bias = grad.t() @ inputs, grad.sum(0).unsqueeze(1)
        if self.summed is not None:
            weight, bias = weight.add_(self.summed[0]), bias.add_(self.summed[1])
        self.summed = weight, bias

    def gradient(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The weights' gradient over every step whose backward ran since the last call."""
        self.take()
        summed, self.summed = self.summed, None
        return (None, None) if summed is None else summed


class _SummedGradient(torch.autograd.Function):
    """`(weight, bias, product) -> (weight, bias)`, views for the steps to use: its backward runs
    after every step's (they all read these views) and hands the weights their summed gradient."""

    @staticmethod
    def forward(ctx, weight, bias, product):
        ctx.set_materialize_grads(False)
        ctx.product = product
        return weight.view_as(weight), bias.view_as(bias)

    @staticmethod
    @once_differentiable
    def backward(ctx, _grad_weight, _grad_bias):  # None: only the steps read the views
        return (*ctx.product.gradient(), None)


class _StepProduct(torch.autograd.Function):
    """One step's `controller_product` on `SequenceProduct`'s views; its backward gives the inputs'
    gradient and leaves the weights' to the sequence."""

    @staticmethod
    def forward(ctx, weight, bias, inputs, product):
        ctx.save_for_backward(weight, inputs)
        ctx.product = product
        return controller_product(weight, bias, inputs)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        weight, inputs = ctx.saved_tensors
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
            ctx.product.keep(inputs, grad)
        # (W^T grad^T)^T: the product with K rows, which MKL shares between its threads
        grad_inputs = torch.mm(weight.t(), grad.t()).t() if ctx.needs_input_grad[2] else None
        return None, None, grad_inputs, None


class LSTMGates(torch.autograd.Function):
    """`(gates [B, 4H], c_{t-1} [B, H]) -> (h_t, c_t)`: an LSTM cell's squashing and products in one
    Function. The same values as `nn.LSTMCell`'s; it saves the squashed gates and the two cells
    (`c_t` is the next step's `c_{t-1}`), where autograd keeps about ten `[B, H]` tensors. After
    `tanh(c_t)` the backward needs no transcendental function: on the CPU it is one kernel
    (`lstm_backward` in `dnc.fast.kernels`), elsewhere batched torch operations."""

    @staticmethod
    def forward(ctx, gates, c_prev):
        ctx.set_materialize_grads(False)
        squashed = _squashed_gates(gates)
        h, c, _ = _lstm_cell(squashed, c_prev)
        ctx.save_for_backward(squashed, c_prev, c)
        return h, c

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_h, grad_c):
        squashed, c_prev, c = ctx.saved_tensors
        tanh_c = torch.tanh(c)
        if use_kernels(squashed):
            grads = [t.contiguous() if t is not None else _NO_GRAD[squashed.dtype] for t in (grad_h, grad_c)]
            args = [t.contiguous() for t in (squashed, c_prev, tanh_c)]
            grad_gates, grad_c_prev = torch.empty_like(squashed), torch.empty_like(c_prev)
            run("lstm_backward", *(t.numpy() for t in args), grads[0].numpy(), grad_h is not None,
                    grads[1].numpy(), grad_c is not None, grad_gates.numpy(), grad_c_prev.numpy())
            return grad_gates, grad_c_prev
        i, f, g, o = squashed.chunk(4, dim=1)
        grad_c = torch.zeros_like(c_prev) if grad_c is None else grad_c.clone()
        if grad_h is None:
            grad_o = torch.zeros_like(o)
        else:
            grad_o = grad_h * tanh_c
            grad_c.addcmul_(grad_h * o, 1.0 - tanh_c * tanh_c)
        grad_gates = torch.cat([grad_c * g * i * (1.0 - i), grad_c * c_prev * f * (1.0 - f),
                                grad_c * i * (1.0 - g * g), grad_o * o * (1.0 - o)], dim=1)
        return grad_gates, grad_c * f


_NO_GRAD = {dtype: torch.empty(0, 0, dtype=dtype) for dtype in (torch.float32, torch.float64)}
"""Stand-ins for an absent gradient in a kernel call (the kernels take a flag and ignore it)."""


def squashed_parts(xi: torch.Tensor, read_heads: int, memory_width: int, clip: float | None) -> tuple:
    """The clip and `squash_interface`, the parts in `INTERFACE_PARTS` order, each its own tensor
    (none a view of `xi`): on the CPU one kernel (`interface_forward` in `dnc.fast.kernels`), else
    torch's operations."""
    if use_kernels(xi):
        B, R, W = xi.shape[0], read_heads, memory_width
        parts = tuple(xi.new_empty(B, *shape) for shape in part_shapes(R, W))
        run("interface_forward", xi.detach().contiguous().numpy(), math.inf if clip is None else float(clip),
                R, W, *(t.numpy() for t in parts))
        return parts
    if clip is not None:
        xi = xi.clamp(-clip, clip)
    parts = squash_interface(xi, read_heads, memory_width)
    for name in ("read_keys", "write_key", "write_vector"):
        parts[name] = parts[name].clone(memory_format=torch.contiguous_format)
    return tuple(parts[name] for name in INTERFACE_PARTS)


class SquashedInterface(torch.autograd.Function):
    """The clip and `squash_interface` as one Function: `(xi, R, W, clip) -> ` the parts in
    `INTERFACE_PARTS` order (`clip` None: no clip).

    The same values; one graph node where autograd makes about sixteen (the clip, the split, the
    views, six squashing functions, the softmax and the gates' products), which at the DNC's sizes
    cost more in bookkeeping than in arithmetic. On the CPU the forward and the backward are one
    kernel call each (`interface_forward`, `interface_backward` in `dnc.fast.kernels`; about 90
    scalar squashings per sample), elsewhere torch's operations. Saves `xi` only (the clip's input,
    which autograd's clip kept too); the backward recomputes the squashed values it needs. The
    linear parts are returned as copies (not views of `xi`).
    """

    @staticmethod
    def forward(ctx, xi, read_heads, memory_width, clip):
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(xi)
        ctx.sizes = (read_heads, memory_width, clip)
        return squashed_parts(xi, read_heads, memory_width, clip)

    @staticmethod
    @once_differentiable
    def backward(ctx, *grads):
        (xi,) = ctx.saved_tensors
        R, W, clip = ctx.sizes
        B = xi.shape[0]
        if use_kernels(xi):
            grad_xi = torch.empty_like(xi, memory_format=torch.contiguous_format)
            has = np.array([g is not None for g in grads])
            arrays = [(g.contiguous() if g is not None else xi.new_empty((0,) * (len(shape) + 1))).numpy()
                      for g, shape in zip(grads, part_shapes(R, W), strict=True)]
            run("interface_backward", xi.contiguous().numpy(), math.inf if clip is None else float(clip),
                    clip is not None, R, W, *arrays, has, grad_xi.numpy())
            return grad_xi, None, None, None
        g = dict(zip(INTERFACE_PARTS, grads, strict=True))
        sizes = interface_sizes(R, W)
        clipped = xi if clip is None else xi.clamp(-clip, clip)
        raw = torch.split(clipped, sizes, dim=-1)
        grad_xi = torch.zeros_like(xi)
        out = torch.split(grad_xi, sizes, dim=-1)  # views: filling them fills grad_xi

        def sigmoid_grad(i, grad):  # d sigmoid(x) = s (1 - s)
            s = torch.sigmoid(raw[i])
            out[i].copy_(grad * s * (1.0 - s))

        if g["read_keys"] is not None:
            out[0].copy_(g["read_keys"].reshape(B, R * W))
        if g["read_strengths"] is not None:  # d oneplus(x) = sigmoid(x)
            out[1].copy_(g["read_strengths"] * torch.sigmoid(raw[1]))
        if g["write_key"] is not None:
            out[2].copy_(g["write_key"].reshape(B, W))
        if g["write_strength"] is not None:
            out[3].copy_(g["write_strength"] * torch.sigmoid(raw[3]))
        if g["erase"] is not None:
            sigmoid_grad(4, g["erase"])
        if g["write_vector"] is not None:
            out[5].copy_(g["write_vector"])
        if g["free_gates"] is not None:
            sigmoid_grad(6, g["free_gates"])
        # the gates, directly and through g^w g^a and g^w (1 - g^a)
        g_a, g_w = torch.sigmoid(raw[7]), torch.sigmoid(raw[8])
        grad_a, grad_w = g["allocation_gate"], g["write_gate"]
        grad_a = torch.zeros_like(g_a) if grad_a is None else grad_a.clone()
        grad_w = torch.zeros_like(g_w) if grad_w is None else grad_w.clone()
        if g["write_allocation_gate"] is not None:
            grad_a.addcmul_(g["write_allocation_gate"], g_w)
            grad_w.addcmul_(g["write_allocation_gate"], g_a)
        if g["write_content_gate"] is not None:
            grad_a.addcmul_(g["write_content_gate"], g_w, value=-1.0)
            grad_w.addcmul_(g["write_content_gate"], 1.0 - g_a)
        out[7].copy_(grad_a * g_a * (1.0 - g_a))
        out[8].copy_(grad_w * g_w * (1.0 - g_w))
        if g["read_modes"] is not None:  # softmax over the three modes
            pi = torch.softmax(raw[9].reshape(B, R, 3), dim=-1)
            grad_pi = g["read_modes"]
            out[9].copy_((pi * (grad_pi - (grad_pi * pi).sum(-1, keepdim=True))).reshape(B, 3 * R))
        if clip is not None:  # as torch's clamp: the gradient passes where -clip <= xi <= clip
            grad_xi.mul_((xi >= -clip) & (xi <= clip))
        return grad_xi, None, None, None
