"""The DNC's recurrent state (Graves et al. 2016, Methods; docs/dnc.md, eq. 15 for the zero state)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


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
                fresh = initial_link_index(t.shape[0], t.shape[1], t.shape[2], t.device)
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


def initial_link_index(batch: int, slots: int, k: int, device) -> torch.Tensor:
    """`[B, N, K]` int32 columns `0..K-1` in each row (their values start at zero)."""
    return torch.arange(k, dtype=torch.int32, device=device).expand(batch, slots, k).contiguous()
