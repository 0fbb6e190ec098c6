"""The Differentiable Neural Computer as a PyTorch module (Graves et al. 2016; thesis 2.4, 3.2).

Time-major like `nn.LSTM`'s default: `forward(x [T, B, X], state) -> (y [T, B, Y], state)`.
Each sample of a batch has its own memory; nothing mixes two rows of a batch.

`DNC.reference_step` is the step as the paper writes it, the equations of docs/dnc.md in order
(their numbers in the comments): controller (1), interface (2), retention (4), usage (5),
allocation (6), write weighting (7) with its content weighting (3), erase and write (8), link
(9), precedence (10), directional weightings (11), read weighting (12), read vectors (13) and
output (14), each a function of `dnc.addressing`, `dnc.link` and `dnc.interface`. By default the
module steps with the fast layer instead (`dnc.fast`: the same values, faster and with less kept
for backward); `fused=False` keeps the reference.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from . import addressing as A
from . import fast
from . import link as Lk
from .interface import squash_interface
from .state import DNCState, initial_link_index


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
      fused: True (the default) steps with the fast layer, `dnc.fast.step` (hand-written autograd
        Functions that fuse several equations and save less; Numba kernels on the CPU); False
        with `reference_step`, every equation left to autograd. The same values either way
        (tested); the choice is made here, once.
      stop_usage_gradient: no gradient through `w^w_{t-1}` in the usage (eq. 5, as DeepMind);
        False makes every step fully differentiable (used by the gradient checks).
      memory_checkpoint: 0 (or 1) keeps every step's memory `M_t` for backward; `S >= 2` keeps it only
        every `S` steps of a `forward` call and rebuilds the rest in backward from the kept ones
        (`dnc.fast.memory_tape`): the same gradients, `[B, N, W]` per step less activation memory, one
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
        if int(memory_checkpoint) > 1 and not fused:
            raise ValueError("DNC memory_checkpoint is the fast layer's (fused=True); the reference step "
                             "keeps every memory")
        self.input_size = input_size
        self.output_size = output_size
        self.hidden_size = hidden_size
        self.memory_slots = memory_slots
        self.memory_width = memory_width
        self.read_heads = read_heads
        self.sparse_k = int(sparse_k)
        self.clip = clip
        self.fused = bool(fused)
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
            link, link_index = z(B, N, k), initial_link_index(B, N, k, device)
        else:
            link, link_index = z(B, N, N), torch.zeros(B, N, 0, dtype=torch.int32, device=device)
        return DNCState(
            h=z(B, H), c=z(B, H), r=z(B, R, W), memory=z(B, N, W), usage=z(B, N), precedence=z(B, N),
            write_weights=z(B, N), read_weights=z(B, R, N), link=link, link_index=link_index,
        )

    # -- the reference step ------------------------------------------------------------------
    def split_interface(self, xi: torch.Tensor) -> dict[str, torch.Tensor]:
        """Clip `xi [B, R*W + 3W + 5R + 3]` to `[-clip, clip]` and split it into the named, squashed
        interface parameters (eq. 2) and the two gates of eq. 7 (`squash_interface`)."""
        if self.clip is not None:
            xi = xi.clamp(-self.clip, self.clip)
        return squash_interface(xi, self.read_heads, self.memory_width)

    def reference_step(self, x: torch.Tensor, s: DNCState) -> tuple[torch.Tensor, DNCState]:
        """Equations 1-13 for one step, in order, every one left to autograd: `([h_t ; flatten(r_t)]
        [B, H + R W], state)`. The fast layer's step (`dnc.fast.step`) computes the same values."""
        B = x.shape[0]
        # 1. controller, fed the previous read vectors
        h, c = self.controller(torch.cat([x, s.r.reshape(B, -1)], dim=-1), (s.h, s.c))
        # 2. interface
        io = self.split_interface(self.interface(h))
        # 4-6. retention, usage, allocation
        psi = A.retention(io["free_gates"], s.read_weights)
        u = A.usage(s.usage, s.write_weights, psi, self.stop_usage_gradient)
        alloc = A.allocation(u)
        # 7. write weighting, its content weighting on the memory before the write (3)
        c_w = A.content_weighting(s.memory, io["write_key"], io["write_strength"]).squeeze(1)
        ww = A.write_weighting(alloc, c_w, io["allocation_gate"], io["write_gate"])
        # 8. erase and write
        memory = A.erase_and_write(s.memory, ww, io["erase"], io["write_vector"])
        # 9, 11. link, with the previous precedence, and the directional weightings
        link_index = s.link_index
        if self.sparse_k:
            k = min(self.sparse_k, s.memory_slots)
            link, link_index = Lk.sparse_link_update(s.link, s.link_index, ww, s.precedence, k)
            fwd, bwd = Lk.sparse_directional_weights(link, link_index, s.read_weights)
        else:
            link = Lk.link_update(s.link, ww, s.precedence)
            fwd, bwd = Lk.directional_weights(link, s.read_weights)
        # 10. precedence
        prec = A.precedence(s.precedence, ww)
        # 12, 13. read weighting, its content weighting on the memory after the write (3), and
        # the read vectors
        c_r = A.content_weighting(memory, io["read_keys"], io["read_strengths"])
        wr = A.read_weighting(bwd, c_r, fwd, io["read_modes"])
        r = A.read(memory, wr)
        # 14. the output layer's input [h_t ; flatten(r_t)] (the layer itself runs in step/forward)
        return torch.cat([h, r.reshape(B, -1)], dim=-1), DNCState(h, c, r, memory, u, prec, ww, wr, link, link_index)

    # -- stepping -------------------------------------------------------------------------------
    @property
    def fused(self) -> bool:
        """Whether the module steps with the fast layer (see the class's docstring)."""
        return self._fused

    @fused.setter
    def fused(self, value: bool) -> None:
        self._fused = bool(value)
        self._stepper = fast.Stepper() if self._fused else None

    def step(self, x: torch.Tensor, state: DNCState | None = None,
             in_place: bool = False) -> tuple[torch.Tensor, DNCState]:
        """One step: `x [B, X] -> y [B, Y]`; the same computation as one step of `forward`."""
        if state is None:
            state = self.initial_state(x.shape[0], device=x.device, dtype=x.dtype)
        _check_in_place(in_place)
        if self._stepper is None:
            features, state = self.reference_step(x, state)
        else:
            features, state = self._stepper.step(self, x, state, in_place)
        return self.output(features), state

    def forward(self, x: torch.Tensor, state: DNCState | None = None,
                in_place: bool = False) -> tuple[torch.Tensor, DNCState]:
        """Run a sequence: `x [T, B, X] -> (y [T, B, Y], state after the last step)`.

        `state=None` starts from the zero state with `memory_slots` slots; pass
        `initial_state(B, memory_slots=N2)` to run on a larger (or smaller) memory. `in_place=True`
        (under `torch.no_grad()`) lets the fast layer write the new memory and the dense link into
        the passed state's tensors instead of fresh ones, so the state passed in must not be used
        again; the values are the same. With `memory_checkpoint=S` (and autograd on) the memories
        of this call are kept for backward every `S` steps only.
        """
        if x.dim() != 3 or x.shape[-1] != self.input_size:
            raise ValueError(f"DNC input must be [T, B, {self.input_size}], got {tuple(x.shape)}")
        if state is None:
            state = self.initial_state(x.shape[1], device=x.device, dtype=x.dtype)
        _check_in_place(in_place)
        if self._stepper is None:
            features = []
            for x_t in x.unbind(0):
                f, state = self.reference_step(x_t, state)
                features.append(f)
            features = torch.stack(features, 0)
        else:
            features, state = self._stepper.sequence(self, x, state, in_place)
        # 14. one output product for the whole sequence (it is outside the recurrence)
        return self.output(features), state


def _check_in_place(in_place: bool) -> None:
    if in_place and torch.is_grad_enabled():
        raise ValueError("DNC: in_place=True overwrites the state, which autograd needs; "
                         "use it under torch.no_grad()")
