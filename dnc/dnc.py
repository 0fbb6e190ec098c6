"""The Differentiable Neural Computer as a PyTorch module (Graves et al. 2016; thesis 2.4, 3.2).

Time-major like `nn.LSTM`'s default: `forward(x [T, B, X], state) -> (y [T, B, Y], state)`.
Each sample of a batch has its own memory; nothing mixes two rows of a batch.

The step follows `shared/dnc/EQUATIONS.md` in order (equation numbers in the comments):
controller (1), interface (2), retention (4), usage (5), allocation (6), write weighting (7),
erase and write (8), link (9), precedence (10), directional weightings (11), read weighting
(12), read vectors (13), output (14).
"""

from __future__ import annotations

import math
import warnings
from contextlib import nullcontext
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
from torch.autograd.function import once_differentiable

from . import addressing as A
from . import link as Lk
from .memory_tape import MemoryTape, outer_hooks_active


class DNCState(NamedTuple):
    """The recurrent state of a `DNC`, one row per sample. All fields are tensors.

    Shapes (batch `B`, controller `H`, slots `N`, width `W`, read heads `R`, sparse row size `K`):

    | field | shape | meaning |
    |---|---|---|
    | `h` | `[B, H]` | controller LSTM output `h_t` |
    | `c` | `[B, H]` | controller LSTM cell `c_t` |
    | `r` | `[B, R, W]` | read vectors `r_t` (fed to the controller at `t + 1`) |
    | `memory` | `[B, N, W]` | memory `M_t` |
    | `usage` | `[B, N]` | usage `u_t` |
    | `precedence` | `[B, N]` | precedence `p_t` |
    | `write_weights` | `[B, N]` | write weighting `w^w_t` |
    | `read_weights` | `[B, R, N]` | read weightings `w^r_t` |
    | `link` | `[B, N, N]` dense, `[B, N, K]` sparse | link `L_t` (sparse: its values) |
    | `link_index` | `[B, N, 0]` dense, `[B, N, K]` sparse | int32 column of each sparse value |
    """

    h: torch.Tensor
    c: torch.Tensor
    r: torch.Tensor
    memory: torch.Tensor
    usage: torch.Tensor
    precedence: torch.Tensor
    write_weights: torch.Tensor
    read_weights: torch.Tensor
    link: torch.Tensor
    link_index: torch.Tensor

    # -- helpers ------------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return self.h.shape[0]

    @property
    def memory_slots(self) -> int:
        return self.memory.shape[1]

    def detach(self) -> DNCState:
        """The same values cut from the graph (between truncated-BPTT chunks)."""
        return DNCState(*(t.detach() for t in self))

    def to(self, *args, **kwargs) -> DNCState:
        """`Tensor.to` on every field (device and/or float dtype; `link_index` stays int32)."""
        out = []
        for name, t in zip(self._fields, self, strict=True):
            if name == "link_index":
                kw = {k: v for k, v in kwargs.items() if k != "dtype"}
                a = [x for x in args if not isinstance(x, torch.dtype)]
                out.append(t.to(*a, **kw))
            else:
                out.append(t.to(*args, **kwargs))
        return DNCState(*out)

    def reset(self, mask: torch.Tensor) -> DNCState:
        """Zero the rows whose `mask` is True (their episode ended); the other rows are untouched.

        Args:
          mask: `[B]` bool.

        Returns:
          A new state; rows under the mask equal a fresh zero state.
        """
        mask = torch.as_tensor(mask, dtype=torch.bool, device=self.h.device)
        out = []
        for name, t in zip(self._fields, self, strict=True):
            m = mask.view(-1, *([1] * (t.dim() - 1)))
            if name == "link_index":
                fresh = _initial_link_index(t.shape[0], t.shape[1], t.shape[2], t.device)
                out.append(torch.where(m, fresh, t))
            else:
                out.append(torch.where(m, torch.zeros((), dtype=t.dtype, device=t.device), t))
        return DNCState(*out)

    def to_numpy(self) -> dict[str, np.ndarray]:
        """A dict of numpy arrays, one per field (for `np.savez_compressed`; no pickle)."""
        return {name: t.detach().cpu().numpy() for name, t in zip(self._fields, self, strict=True)}

    @classmethod
    def from_numpy(cls, arrays: dict, device=None, dtype=None) -> DNCState:
        """The inverse of `to_numpy`; `arrays` may be an `np.load(..., allow_pickle=False)` result.

        `link_index` becomes int32 (states saved before it was int32 held int64)."""
        missing = [f for f in cls._fields if f not in arrays]
        if missing:
            raise KeyError(f"DNC state arrays lack {missing}")
        out = []
        for name in cls._fields:
            t = torch.from_numpy(np.asarray(arrays[name]).copy()).to(device)
            if name == "link_index":
                t = t.to(torch.int32)
            elif dtype is not None:
                t = t.to(dtype)
            out.append(t)
        return cls(*out)


def _initial_link_index(batch: int, slots: int, k: int, device) -> torch.Tensor:
    """`[B, N, K]` int32 columns `0..K-1` in each row (their values start at zero)."""
    return torch.arange(k, dtype=torch.int32, device=device).expand(batch, slots, k).contiguous()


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


def _joined_weights(weight_ih, weight_hh, bias_ih, bias_hh):
    """`([W_ih, W_hh] [4H, X + R W + H], b_ih + b_hh [4H, 1])` (`DNC._controller_weights`)."""
    return torch.cat([weight_ih, weight_hh], dim=1), (bias_ih + bias_hh).unsqueeze(1)


class LSTMGates(torch.autograd.Function):
    """`(gates [B, 4H], c_{t-1} [B, H]) -> (h_t, c_t)`: an LSTM cell's squashing and products in one
    Function. The same values as `nn.LSTMCell`'s; it saves the squashed gates and the two cells
    (`c_t` is the next step's `c_{t-1}`), where autograd keeps about ten `[B, H]` tensors. After
    `tanh(c_t)` the backward needs no transcendental function: on the CPU it is one kernel
    (`lstm_backward` in `dnc/_kernels.py`), elsewhere batched torch operations."""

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
        if Lk._use_kernels(squashed):
            grads = [t.contiguous() if t is not None else _NO_GRAD[squashed.dtype] for t in (grad_h, grad_c)]
            args = [t.contiguous() for t in (squashed, c_prev, tanh_c)]
            grad_gates, grad_c_prev = torch.empty_like(squashed), torch.empty_like(c_prev)
            Lk._run("lstm_backward", *(t.numpy() for t in args), grads[0].numpy(), grad_h is not None,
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


INTERFACE_PARTS = ("read_keys", "read_strengths", "write_key", "write_strength", "erase", "write_vector",
                   "free_gates", "allocation_gate", "write_gate", "read_modes", "write_allocation_gate",
                   "write_content_gate")
"""The names `squash_interface` returns, in `SquashedInterface`'s order of outputs."""


def _interface_sizes(read_heads: int, memory_width: int) -> list[int]:
    """The widths of `k^r, beta^r, k^w, beta^w, e, v, f, g^a, g^w, pi` in `xi` (eq. 2)."""
    R, W = read_heads, memory_width
    return [R * W, R, W, 1, W, W, R, 1, 1, 3 * R]


def _part_shapes(read_heads: int, memory_width: int) -> list[tuple[int, ...]]:
    """The shapes after the batch of `INTERFACE_PARTS`."""
    R, W = read_heads, memory_width
    return [(R, W), (R,), (1, W), (1,), (W,), (W,), (R,), (1,), (1,), (R, 3), (1,), (1,)]


def squash_interface(xi: torch.Tensor, read_heads: int, memory_width: int) -> dict[str, torch.Tensor]:
    """The interface parameters (eq. 2) from `xi [B, R*W + 3W + 5R + 3]`, and the two gates of eq. 7,
    `write_allocation_gate = g^w g^a` and `write_content_gate = g^w (1 - g^a)`."""
    B, R, W = xi.shape[0], read_heads, memory_width
    k_r, b_r, k_w, b_w, e, v, f, g_a, g_w, pi = torch.split(xi, _interface_sizes(R, W), dim=-1)
    allocation_gate, write_gate = torch.sigmoid(g_a), torch.sigmoid(g_w)  # (B, 1) each
    return dict(
        read_keys=k_r.reshape(B, R, W),  # linear
        read_strengths=A.oneplus(b_r),  # (B, R)
        write_key=k_w.reshape(B, 1, W),  # linear
        write_strength=A.oneplus(b_w),  # (B, 1)
        erase=torch.sigmoid(e),  # (B, W)
        write_vector=v,  # (B, W), linear
        free_gates=torch.sigmoid(f),  # (B, R)
        allocation_gate=allocation_gate,
        write_gate=write_gate,
        read_modes=torch.softmax(pi.reshape(B, R, 3), dim=-1),  # (B, R, 3): backward, content, forward
        write_allocation_gate=write_gate * allocation_gate,
        write_content_gate=write_gate * (1.0 - allocation_gate),
    )


def _squashed_parts(xi: torch.Tensor, read_heads: int, memory_width: int, clip: float | None) -> tuple:
    """The clip and `squash_interface`, the parts in `INTERFACE_PARTS` order, each its own tensor
    (none a view of `xi`): on the CPU one kernel (`interface_forward` in `dnc/_kernels.py`), else
    torch's operations."""
    if Lk._use_kernels(xi):
        B, R, W = xi.shape[0], read_heads, memory_width
        parts = tuple(xi.new_empty(B, *shape) for shape in _part_shapes(R, W))
        Lk._run("interface_forward", xi.detach().contiguous().numpy(), math.inf if clip is None else float(clip),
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
    kernel call each (`interface_forward`, `interface_backward` in `dnc/_kernels.py`; about 90
    scalar squashings per sample), elsewhere torch's operations. Saves `xi` only (the clip's input,
    which autograd's clip kept too); the backward recomputes the squashed values it needs. The
    linear parts are returned as copies (not views of `xi`).
    """

    @staticmethod
    def forward(ctx, xi, read_heads, memory_width, clip):
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(xi)
        ctx.sizes = (read_heads, memory_width, clip)
        return _squashed_parts(xi, read_heads, memory_width, clip)

    @staticmethod
    @once_differentiable
    def backward(ctx, *grads):
        (xi,) = ctx.saved_tensors
        R, W, clip = ctx.sizes
        B = xi.shape[0]
        if Lk._use_kernels(xi):
            grad_xi = torch.empty_like(xi, memory_format=torch.contiguous_format)
            has = np.array([g is not None for g in grads])
            arrays = [(g.contiguous() if g is not None else xi.new_empty((0,) * (len(shape) + 1))).numpy()
                      for g, shape in zip(grads, _part_shapes(R, W), strict=True)]
            Lk._run("interface_backward", xi.contiguous().numpy(), math.inf if clip is None else float(clip),
                    clip is not None, R, W, *arrays, has, grad_xi.numpy())
            return grad_xi, None, None, None
        g = dict(zip(INTERFACE_PARTS, grads, strict=True))
        sizes = _interface_sizes(R, W)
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


class DNC(nn.Module):
    """A Differentiable Neural Computer with an LSTM controller.

    Args:
      input_size: `X`, features of each input step.
      output_size: `Y`, features of each output step.
      hidden_size: `H`, controller LSTM units.
      memory_slots: `N`, default number of memory slots (not part of the parameters; a zero state
        with any other `N` may be passed in).
      memory_width: `W`, width of each memory word.
      read_heads: `R`.
      sparse_k: 0 for the dense link, else `K`: the sparse link keeping `K` entries of the write
        weighting and the precedence and `K` entries per link row (Graves et al. 2016, Methods).
      clip: the interface vector is clipped to `[-clip, clip]` (as Csordas and Schmidhuber's DNC
        does; DeepMind's `clip_value` bounds the controller's output and state instead); None for
        no clipping.
      fused: use the hand-written autograd Functions (`LSTMGates`, `SquashedInterface`,
        `addressing.UsageAllocation`, `addressing.WeightedWrite`, `addressing.WeightedRead`,
        `link.DenseLink` or `link.SparseLink`; fused Numba kernels on the CPU), which save less
        and run faster; False leaves every equation to autograd (the reference).
      stop_usage_gradient: no gradient through `w^w_{t-1}` in the usage (eq. 5, as DeepMind);
        False makes every step fully differentiable (used by the gradient checks).
      memory_checkpoint: 0 (or 1) keeps every step's memory `M_t` for backward; `S >= 2` keeps it only
        every `S` steps of a `forward` call and rebuilds the rest in backward from the kept ones
        (`dnc.memory_tape`): the same gradients, `[B, N, W]` per step less activation memory, one
        more erase-and-write pass per step.

    Shapes: `forward(x [T, B, X], state) -> (y [T, B, Y], state)`, `step(x [B, X], state) ->
    (y [B, Y], state)`. The output `y_t = W_y [h_t ; flatten(r_t)] + b_y`.
    """

    def __init__(
        self,
        input_size: int,
        output_size: int,
        hidden_size: int = 256,
        memory_slots: int = 256,
        memory_width: int = 64,
        read_heads: int = 4,
        sparse_k: int = 0,
        clip: float | None = 20.0,
        fused: bool = True,
        stop_usage_gradient: bool = True,
        memory_checkpoint: int = 0,
    ):
        super().__init__()
        for name, value in (("input_size", input_size), ("output_size", output_size), ("hidden_size", hidden_size),
                            ("memory_slots", memory_slots), ("memory_width", memory_width), ("read_heads", read_heads)):
            if int(value) < 1:
                raise ValueError(f"DNC {name} must be at least 1, got {value}")
        if int(sparse_k) < 0:
            raise ValueError(f"DNC sparse_k must be 0 (dense) or positive, got {sparse_k}")
        if int(memory_checkpoint) < 0:
            raise ValueError(f"DNC memory_checkpoint must be 0 (keep every memory) or a spacing S >= 1, "
                             f"got {memory_checkpoint}")
        self.input_size = input_size
        self.output_size = output_size
        self.hidden_size = hidden_size
        self.memory_slots = memory_slots
        self.memory_width = memory_width
        self.read_heads = read_heads
        self.sparse_k = int(sparse_k)
        self.clip = clip
        self.fused = fused
        self.stop_usage_gradient = stop_usage_gradient
        self.memory_checkpoint = int(memory_checkpoint)
        W, R, H = memory_width, read_heads, hidden_size
        # 1. controller: LSTM over [x_t ; flatten(r_{t-1})]; gates ordered i, f, g, o as nn.LSTM
        self.controller = nn.LSTMCell(input_size + R * W, H)
        # 2. interface: R*W + 3W + 5R + 3
        self.interface_size = R * W + 3 * W + 5 * R + 3
        self.interface = nn.Linear(H, self.interface_size)
        # 14. output
        self.output = nn.Linear(H + R * W, output_size)

    # -- state ----------------------------------------------------------------------------------
    def initial_state(
        self, batch_size: int, memory_slots: int | None = None, device=None, dtype=None
    ) -> DNCState:
        """The zero state (eq. 15) for `batch_size` samples and `memory_slots` slots (default N)."""
        p = self.interface.weight
        device = p.device if device is None else device
        dtype = p.dtype if dtype is None else dtype
        B, N = batch_size, memory_slots or self.memory_slots
        W, R, H = self.memory_width, self.read_heads, self.hidden_size
        z = lambda *s: torch.zeros(*s, device=device, dtype=dtype)  # noqa: E731
        if self.sparse_k:
            k = min(self.sparse_k, N)
            link, link_index = z(B, N, k), _initial_link_index(B, N, k, device)
        else:
            link, link_index = z(B, N, N), torch.zeros(B, N, 0, dtype=torch.int32, device=device)
        return DNCState(
            h=z(B, H), c=z(B, H), r=z(B, R, W), memory=z(B, N, W), usage=z(B, N), precedence=z(B, N),
            write_weights=z(B, N), read_weights=z(B, R, N), link=link, link_index=link_index,
        )

    # -- interface ----------------------------------------------------------------------------
    def split_interface(self, xi: torch.Tensor) -> dict[str, torch.Tensor]:
        """Clip `xi [B, R*W + 3W + 5R + 3]` to `[-clip, clip]` and split it into the named, squashed
        interface parameters (eq. 2) and the two gates of eq. 7 (`squash_interface`; in the fused
        variants the same values by `_squashed_parts`, with autograd as one Function,
        `SquashedInterface`)."""
        if self.fused:  # the same kernel with and without autograd
            args = (xi, self.read_heads, self.memory_width, self.clip)
            parts = SquashedInterface.apply(*args) if torch.is_grad_enabled() else _squashed_parts(*args)
            return dict(zip(INTERFACE_PARTS, parts, strict=True))
        if self.clip is not None:
            xi = xi.clamp(-self.clip, self.clip)
        return squash_interface(xi, self.read_heads, self.memory_width)

    # -- one step -------------------------------------------------------------------------------
    def _erase_and_write(self, in_place: bool):
        """The erase-and-write (eq. 8) this module's steps run."""
        if in_place:
            return A.erase_and_write_
        return A.fused_erase_and_write if self.fused else A.erase_and_write

    def _controller_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The controller's `[W_ih, W_hh]` `[4H, X + R W + H]` and `b_ih + b_hh` `[4H, 1]`: one product
        per step on `[x_t ; flatten(r_{t-1}) ; h_{t-1}]` instead of two and a sum (built once per
        `forward`, so their gradients are split once per sequence, not once per step).

        The step takes the product transposed, `W [x ; r ; h]^T` `[4H, B]`: MKL shares a product
        with `4H` rows between its threads, where with `B = 32` rows it hardly did (measured, 2
        threads, 32 x 544 x 1024, forward+backward: 1.22 against 1.72 ms)."""
        cell = self.controller
        params = (cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
        if torch.is_grad_enabled():
            return _joined_weights(*params)
        # without autograd (rollouts step one timestep per call), kept until a parameter changes
        key = tuple((p.data_ptr(), p._version, p.dtype, p.device) for p in params)
        cached = self.__dict__.get("_controller_cache")
        if cached is None or cached[0] != key:
            cached = key, _joined_weights(*params)
            self.__dict__["_controller_cache"] = cached
        return cached[1]

    def _step(self, x: torch.Tensor, s: DNCState, in_place: bool = False,
              tape: MemoryTape | None = None, t: int = 0,
              controller: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, DNCState]:
        """Equations 1-13 for one step: `([h_t ; flatten(r_t)] [B, H + R W], state)`.

        With a `tape`, the new memory is recorded as step `t` before anything saves it.
        `controller`: `_controller_weights()`, if already built (fused only)."""
        B = x.shape[0]
        if in_place and torch.is_grad_enabled():
            raise ValueError("DNC: in_place=True overwrites the state, which autograd needs; "
                             "use it under torch.no_grad()")
        # 1. controller sees the previous read vectors
        if self.fused:  # nn.LSTMCell's two products as one, its squashing as one Function
            weight, bias = self._controller_weights() if controller is None else controller
            inputs = torch.cat([x, s.r.reshape(B, -1), s.h], dim=-1)
            gates = torch.addmm(bias, weight, inputs.t()).t()  # [4H, B]: see _controller_weights
            h, c = lstm_gates(gates, s.c)
        else:
            h, c = self.controller(torch.cat([x, s.r.reshape(B, -1)], dim=-1), (s.h, s.c))
        # 2. interface
        io = self.split_interface(self.interface(h))
        fused = self.fused
        g_w, g_a = io["write_gate"], io["allocation_gate"]
        pi_b, pi_c, pi_f = io["read_modes"].unbind(-1)  # (B, R) each
        if fused:
            # 4-7. retention, usage and allocation in one Function; the write content weighting
            # (on the memory before the write) comes scaled by its gate
            u, alloc = A.usage_allocation(s.usage, s.write_weights, s.read_weights, io["free_gates"],
                                          io["write_allocation_gate"], self.stop_usage_gradient)
            scale = io["write_content_gate"]
            if not in_place:  # 7, 8. with the erase and write, one Function
                ww, memory = A.weighted_write(s.memory, io["write_key"], io["write_strength"], scale, alloc,
                                              io["erase"], io["write_vector"])
            else:
                ww = alloc + A.weighted_content(s.memory, io["write_key"], io["write_strength"], scale).squeeze(1)
        else:
            # 4-6. retention, usage, allocation
            psi = A.retention(io["free_gates"], s.read_weights)
            u = A.usage(s.usage, s.write_weights, psi, self.stop_usage_gradient)
            alloc = A.allocation(u)
            # 7. write weighting, content on the memory before the write
            c_w = A.content_weighting(s.memory, io["write_key"], io["write_strength"]).squeeze(1)
            ww = A.write_weighting(alloc, c_w, g_a, g_w)
        # 8. erase and write
        if not fused or in_place:
            memory = self._erase_and_write(in_place)(s.memory, ww, io["erase"], io["write_vector"])
        if tape is not None:
            tape.record(t, memory, ww, io["erase"], io["write_vector"])
        # 9, 11. link (with the previous precedence) and directional weightings; in the fused
        # variants already mixed by the read modes (the directional part of eq. 12)
        link_index = s.link_index
        if self.sparse_k:
            k = min(self.sparse_k, s.memory_slots)
            if fused:
                link, link_index, directional = Lk.sparse_link(s.link, s.link_index, ww, s.precedence,
                                                               s.read_weights, pi_b, pi_f, k)
            else:
                link, link_index = Lk.sparse_link_update(s.link, s.link_index, ww, s.precedence, k)
                fwd, bwd = Lk.sparse_directional_weights(link, link_index, s.read_weights)
        else:
            if in_place:
                link, fwd, bwd = Lk.dense_link_(s.link, ww, s.precedence, s.read_weights)
            elif fused:
                link, fwd, bwd = Lk.dense_link(s.link, ww, s.precedence, s.read_weights)
            else:
                link = Lk.link_update(s.link, ww, s.precedence)
                fwd, bwd = Lk.directional_weights(link, s.read_weights)
            if fused:
                directional = pi_b.unsqueeze(-1) * bwd + pi_f.unsqueeze(-1) * fwd
        # 10. precedence
        prec = A.precedence(s.precedence, ww)
        # 12, 13. read weighting (content on the memory after the write) and read vectors; in the
        # fused variants one Function
        if fused:
            wr, r = A.weighted_read(memory, io["read_keys"], io["read_strengths"], pi_c, directional)
        else:
            c_r = A.content_weighting(memory, io["read_keys"], io["read_strengths"])
            wr = A.read_weighting(bwd, c_r, fwd, io["read_modes"])
            r = A.read(memory, wr)
        # 14. the output layer's input [h_t ; flatten(r_t)] (the layer itself runs in step/forward)
        return torch.cat([h, r.reshape(B, -1)], dim=-1), DNCState(h, c, r, memory, u, prec, ww, wr, link, link_index)

    def step(self, x: torch.Tensor, state: DNCState | None = None,
             in_place: bool = False) -> tuple[torch.Tensor, DNCState]:
        """One step: `x [B, X] -> y [B, Y]`; the same computation as one step of `forward`."""
        if state is None:
            state = self.initial_state(x.shape[0], device=x.device, dtype=x.dtype)
        features, state = self._step(x, state, in_place)
        return self.output(features), state

    def forward(self, x: torch.Tensor, state: DNCState | None = None,
                in_place: bool = False) -> tuple[torch.Tensor, DNCState]:
        """Run a sequence: `x [T, B, X] -> (y [T, B, Y], state after the last step)`.

        `state=None` starts from the zero state with `memory_slots` slots; pass
        `initial_state(B, memory_slots=N2)` to run on a larger (or smaller) memory. `in_place=True`
        (under `torch.no_grad()`) writes the new memory and the dense link into the passed state's
        tensors instead of fresh ones, so the state passed in must not be used again; the values
        are the same. With `memory_checkpoint=S` (and autograd on) the memories of this call are
        kept for backward every `S` steps only.
        """
        if x.dim() != 3 or x.shape[-1] != self.input_size:
            raise ValueError(f"DNC input must be [T, B, {self.input_size}], got {tuple(x.shape)}")
        if state is None:
            state = self.initial_state(x.shape[1], device=x.device, dtype=x.dtype)
        features = []
        tape = None
        if self.memory_checkpoint > 1 and torch.is_grad_enabled() and not in_place:
            if outer_hooks_active():
                warnings.warn("DNC: memory_checkpoint is off inside other saved-tensor hooks (such as "
                              "torch.utils.checkpoint or save_on_cpu); every memory is kept", stacklevel=2)
            else:
                tape = MemoryTape(self.memory_checkpoint, self._erase_and_write(False), state.memory)
        controller = self._controller_weights() if self.fused else None
        with tape.hooks() if tape is not None else nullcontext():
            for t, x_t in enumerate(x.unbind(0), 1):
                f, state = self._step(x_t, state, in_place, tape, t, controller)
                features.append(f)
        # 14. one output product for the whole sequence (it is outside the recurrence)
        return self.output(torch.stack(features, 0)), state
