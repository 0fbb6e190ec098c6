"""Memory checkpointing: keep the memory `M_t` for backward only every `S` steps.

Without it every step keeps its own `[B, N, W]` memory for backward (the erase-and-write of the
next step, both content weightings and the read all need it), and with the sparse link that is
most of what a step keeps: at N = 256, W = 64 the memory row is 256 bytes per slot against the
sparse link's 64. With `DNC(..., memory_checkpoint=S)` a `forward` call keeps `M_t` only where
`t` is a multiple of `S` (and the memory it started from); the other memories reach autograd as
small tokens, and backward rebuilds them segment by segment, replaying eq. 8 from the kept memory
with each step's `(w^w_t, e_t, v_t)`, which the step's erase-and-write keeps anyway. The replay
runs the same function as the forward pass on the same values, so the rebuilt memories, and
every gradient, are exactly those of the plain run. The cost is one more erase-and-write per step
in backward (one pass over `[B, N, W]`) and, at its peak, the `S - 1` rebuilt memories of one
segment.

It is done with `torch.autograd.graph.saved_tensors_hooks`: while a sequence is built, every tensor
autograd saves passes through `MemoryTape.pack`, which swaps the memories that are not kept for
`(t, size, stride, offset)`; `unpack` turns them back into (a view of) the rebuilt `M_t`.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import contextmanager

import torch

from . import perf


def _storage(t: torch.Tensor) -> int:
    return t.untyped_storage().data_ptr()


def outer_hooks_active() -> bool:
    """Whether saved-tensor hooks other than `perf.count_saved`'s are active on this thread (for
    example `torch.utils.checkpoint` or `torch.autograd.graph.save_on_cpu`). A tape's own hooks
    would hide the DNC's tensors from them, so the DNC then keeps its memories instead. (torch has
    no public query for this; where its private one is missing, none are assumed.)"""
    top = getattr(torch._C._autograd, "_top_saved_tensors_default_hooks", None)
    if top is None:
        return False
    try:
        hooks = top(False)
    except (TypeError, RuntimeError):
        return False
    return hooks is not None and hooks[0] is not perf.counting_pack_hook()


class MemoryTape:
    """The memories of one `forward` call, kept every `every` steps and rebuilt in backward.

    Args:
      every: `S >= 2`, the spacing of the kept memories.
      write: the erase-and-write `(M_{t-1}, w^w_t, e_t, v_t) -> M_t` the forward pass runs (eq. 8);
        the replay calls it under `torch.no_grad()`.
      initial_memory: `[B, N, W]` `M_0`, the memory the sequence starts from (always kept).

    Call `record(t, M_t, w^w_t, e_t, v_t)` right after each step's erase-and-write, before anything
    saves `M_t`, and build the sequence inside `hooks()`.
    """

    def __init__(self, every: int, write: Callable, initial_memory: torch.Tensor):
        if every < 2:
            raise ValueError(f"MemoryTape: every must be at least 2, got {every}")
        self.every = every
        self._write = write
        self._kept = {0: initial_memory.detach()}
        self._writes: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        self._last = 0
        # memories not kept that steps may still save: storage -> (t, M_t). Holding M_t here
        # until no later step can save it also keeps its address from being reused meanwhile.
        self._live: dict[int, tuple[int, torch.Tensor]] = {}
        self._segment: int | None = None
        self._rebuilt: dict[int, torch.Tensor] = {}
        self.rebuilds = 0
        """Segments replayed so far (each once per backward when backward runs in order)."""

    # -- forward --------------------------------------------------------------------------------
    def record(self, t: int, memory: torch.Tensor, write_weights: torch.Tensor, erase: torch.Tensor,
               write_vector: torch.Tensor) -> None:
        """Note step `t`'s memory `M_t [B, N, W]` and its write `(w^w_t [B, N], e_t [B, W], v_t [B, W])`."""
        if t != self._last + 1:
            raise ValueError(f"MemoryTape: step {t} recorded after step {self._last}")
        self._last = t
        writes = tuple(x.detach() for x in (write_weights, erase, write_vector))
        self._writes[t] = writes
        for x in writes:
            perf.note_saved(x)
        # M_{t-2} is saved by no step from t on: steps t - 1 and t are the last to use it
        for key in [k for k, (s, _) in self._live.items() if s < t - 1]:
            del self._live[key]
        if t % self.every == 0:
            self._kept[t] = memory.detach()
        else:
            self._live[_storage(memory)] = (t, memory)

    def close(self) -> None:
        """The sequence is built: drop the references to memories autograd does not keep."""
        self._live.clear()

    @contextmanager
    def hooks(self):
        """`saved_tensors_hooks` that swap the memories not kept for tokens, for the `with` body."""
        try:
            with torch.autograd.graph.saved_tensors_hooks(self.pack, self.unpack):
                yield self
        finally:
            self.close()

    def pack(self, tensor: torch.Tensor):
        if self._live:
            try:
                hit = self._live.get(_storage(tensor))
            except (RuntimeError, NotImplementedError):  # no plain storage: not a memory
                hit = None
            if hit is not None:
                return (hit[0], tensor.size(), tensor.stride(), tensor.storage_offset())
        perf.note_saved(tensor)
        return tensor

    # -- backward -------------------------------------------------------------------------------
    def unpack(self, packed):
        if isinstance(packed, torch.Tensor):
            return packed
        t, size, stride, offset = packed
        return self.memory(t).as_strided(size, stride, offset)

    def memory(self, t: int) -> torch.Tensor:
        """`M_t` as the forward pass computed it: kept, or rebuilt with the rest of its segment."""
        if t in self._kept:
            return self._kept[t]
        base = t - t % self.every
        if self._segment != base:
            self._rebuilt = {}  # free the previous segment first
            self._segment = base
            with torch.no_grad():
                m = self._kept[base]
                for s in range(base + 1, min(base + self.every, self._last + 1)):
                    m = self._write(m, *self._writes[s])
                    self._rebuilt[s] = m
            self.rebuilds += 1
        return self._rebuilt[t]
