"""The fast step: `DNC.reference_step`'s equations in the same order, by the fast layer's Functions.

`Stepper()` is what a `DNC` built with `fused=True` steps with. Each line of `Stepper.step`
stands for a line of the reference step (the equation numbers match); where several equations
are one Function here, the comment names them all:

* controller (1): `nn.LSTMCell`'s two products as one, on weights joined once per sequence (under
  autograd their gradient taken over many steps at once, `SequenceProduct`), and `LSTMGates`;
* interface (2): `SquashedInterface`;
* retention, usage, allocation (4-6): `UsageAllocation`, with the allocation's gate of eq. 7;
* write weighting and erase and write (3, 7, 8): `WeightedWrite`;
* link and directional weightings (9, 11): `DenseLink` or `SparseLink` (the sparse one with the
  read modes' mix, the directional part of eq. 12);
* precedence (10): the reference function;
* read weighting and read vectors (3, 12, 13): `WeightedRead`.

Without autograd, `in_place=True` overwrites the previous memory and dense link instead of
allocating new ones (`erase_and_write_`, `dense_link_`), and with `memory_checkpoint=S` a sequence
keeps its memories for backward every `S` steps only (`MemoryTape`).

The kernels are compiled with `fastmath`, which assumes finite numbers: a step whose interface
vector is not finite (a diverged model) is computed by the reference step instead, so a NaN
reaches the output on every path, as it does in the reference.
"""

from __future__ import annotations

import warnings
from contextlib import nullcontext

import torch

from .. import addressing as A
from ..interface import INTERFACE_PARTS
from . import addressing as FA
from . import link as FL
from .controller import (
    SequenceProduct,
    SquashedInterface,
    controller_product,
    joined_weights,
    lstm_gates,
    squashed_parts,
)
from .memory_tape import MemoryTape, outer_hooks_active
from .threads import use_kernels


class Stepper:
    """The fast layer's steps for a `DNC`, passed in each call (its weights and sizes): the stepper
    holds only a cache of the joined controller weights, so a copy or a replica of the module steps
    with its own parameters.

    `step(module, x [B, X], state, in_place)` and `sequence(module, x [T, B, X], state, in_place)`
    return the controller's and the reads' features `[h_t ; flatten(r_t)]` (`[B, H + R W]`, or
    `[T, B, H + R W]`) and the new state, as `DNC.reference_step` does; the module applies the output
    layer (eq. 14).
    """

    def __init__(self):
        self._controller_cache = None

    # -- the controller's weights -------------------------------------------------------------
    def controller_weights(self, module) -> tuple[torch.Tensor, torch.Tensor]:
        """The controller's `[W_ih, W_hh]` `[4H, X + R W + H]` and `b_ih + b_hh` `[4H, 1]`: one product
        per step on `[x_t ; flatten(r_{t-1}) ; h_{t-1}]` instead of two and a sum (built once per
        sequence, so their gradients are split once per sequence, not once per step)."""
        cell = module.controller
        params = (cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
        if torch.is_grad_enabled():
            return joined_weights(*params)
        # without autograd (rollouts step one timestep per call), kept until a parameter changes
        key = tuple((p.data_ptr(), p._version, p.dtype, p.device) for p in params)
        if self._controller_cache is None or self._controller_cache[0] != key:
            self._controller_cache = key, joined_weights(*params)
        return self._controller_cache[1]

    def split_interface(self, module, xi: torch.Tensor) -> dict[str, torch.Tensor]:
        """`DNC.split_interface`'s values by `SquashedInterface` (or its kernel, without autograd)."""
        args = (xi, module.read_heads, module.memory_width, module.clip)
        parts = SquashedInterface.apply(*args) if torch.is_grad_enabled() else squashed_parts(*args)
        return dict(zip(INTERFACE_PARTS, parts, strict=True))

    # -- one step -------------------------------------------------------------------------------
    def step(self, m, x: torch.Tensor, s, in_place: bool = False, tape: MemoryTape | None = None, t: int = 0,
             controller: tuple[torch.Tensor, torch.Tensor] | SequenceProduct | None = None):
        """Equations 1-13 for one step, as `DNC.reference_step`. With a `tape`, the new memory is
        recorded as step `t` before anything saves it; `controller`: `controller_weights()`, if
        already built, or the sequence's `SequenceProduct`; `m` is the module."""
        B = x.shape[0]
        # 1. controller, fed the previous read vectors (nn.LSTMCell's two products as one)
        inputs = torch.cat([x, s.r.reshape(B, -1), s.h], dim=-1)
        if isinstance(controller, SequenceProduct):
            gates = controller(inputs)
        else:
            gates = controller_product(*(self.controller_weights(m) if controller is None else controller), inputs)
        h, c = lstm_gates(gates, s.c)
        # 2. interface
        xi = m.interface(h)
        if use_kernels(xi) and not bool(torch.isfinite(xi).all()):
            return self._reference(m, x, s, tape, t)
        io = self.split_interface(m, xi)
        pi_b, pi_c, pi_f = io["read_modes"].unbind(-1)  # (B, R) each
        # 4-6. retention, usage and allocation, the allocation scaled by its gate g^w g^a (7)
        u, alloc = FA.usage_allocation(s.usage, s.write_weights, s.read_weights, io["free_gates"],
                                       io["write_allocation_gate"], m.stop_usage_gradient)
        # 3, 7, 8. write weighting, its content weighting on the memory before the write scaled by
        # g^w (1 - g^a), and the erase and write
        if in_place:
            ww = alloc + FA.weighted_content(s.memory, io["write_key"], io["write_strength"],
                                             io["write_content_gate"]).squeeze(1)
            memory = FA.erase_and_write_(s.memory, ww, io["erase"], io["write_vector"])
        else:
            ww, memory = FA.weighted_write(s.memory, io["write_key"], io["write_strength"], io["write_content_gate"],
                                           alloc, io["erase"], io["write_vector"])
        if tape is not None:
            tape.record(t, memory, ww, io["erase"], io["write_vector"])
        # 9, 11. link, with the previous precedence, and the directional weightings mixed by the
        # read modes (the directional part of 12)
        link_index = s.link_index
        if m.sparse_k:
            k = min(m.sparse_k, s.memory_slots)
            link, link_index, directional = FL.sparse_link(s.link, s.link_index, ww, s.precedence, s.read_weights,
                                                           pi_b, pi_f, k)
        else:
            dense_link = FL.dense_link_ if in_place else FL.dense_link
            link, fwd, bwd = dense_link(s.link, ww, s.precedence, s.read_weights)
            directional = pi_b.unsqueeze(-1) * bwd + pi_f.unsqueeze(-1) * fwd
        # 10. precedence
        prec = A.precedence(s.precedence, ww)
        # 3, 12, 13. read weighting, its content weighting on the memory after the write, and the
        # read vectors
        wr, r = FA.weighted_read(memory, io["read_keys"], io["read_strengths"], pi_c, directional)
        # 14. the output layer's input [h_t ; flatten(r_t)]
        return torch.cat([h, r.reshape(B, -1)], dim=-1), type(s)(h, c, r, memory, u, prec, ww, wr, link, link_index)

    def _reference(self, m, x, s, tape, t):
        """A step with a non-finite interface, by the reference (see the module's docstring)."""
        features, state = m.reference_step(x, s)
        if tape is not None:  # the tape replays this step's write like any other
            io = m.split_interface(m.interface(state.h))
            tape.record(t, state.memory, state.write_weights, io["erase"], io["write_vector"])
        return features, state

    # -- a sequence -----------------------------------------------------------------------------
    def sequence(self, m, x: torch.Tensor, state, in_place: bool = False):
        """`step` over `x [T, B, X]`: `([T, B, H + R W] features, state after the last step)`, the
        controller's weights joined once and, with `memory_checkpoint=S` under autograd, the memories
        kept every `S` steps only."""
        tape = None
        every = m.memory_checkpoint
        if every > 1 and torch.is_grad_enabled() and not in_place:
            if outer_hooks_active():
                warnings.warn("DNC: memory_checkpoint is off inside other saved-tensor hooks (such as "
                              "torch.utils.checkpoint or save_on_cpu); every memory is kept", stacklevel=3)
            else:
                tape = MemoryTape(every, FA.erase_and_write, state.memory)
        controller = self.controller_weights(m)
        if torch.is_grad_enabled() and controller[0].requires_grad:
            controller = SequenceProduct(*controller)
        features = []
        with tape.hooks() if tape is not None else nullcontext():
            for t, x_t in enumerate(x.unbind(0), 1):
                f, state = self.step(m, x_t, state, in_place, tape, t, controller)
                features.append(f)
        return torch.stack(features, 0), state

