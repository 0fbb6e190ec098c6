"""The interface vector `xi_t` (eq. 2 in docs/dnc.md): how the controller's output becomes the
read and write heads' parameters. The reference; `dnc.fast.controller.SquashedInterface` computes
the same values in one Function."""

from __future__ import annotations

import torch

from .addressing import oneplus

INTERFACE_PARTS = ("read_keys", "read_strengths", "write_key", "write_strength", "erase", "write_vector",
                   "free_gates", "allocation_gate", "write_gate", "read_modes", "write_allocation_gate",
                   "write_content_gate")
"""The names `squash_interface` returns, in the order the fast layer's `SquashedInterface` returns them."""


def interface_sizes(read_heads: int, memory_width: int) -> list[int]:
    """The widths of `k^r, beta^r, k^w, beta^w, e, v, f, g^a, g^w, pi` in `xi` (eq. 2)."""
    R, W = read_heads, memory_width
    return [R * W, R, W, 1, W, W, R, 1, 1, 3 * R]


def part_shapes(read_heads: int, memory_width: int) -> list[tuple[int, ...]]:
    """The shapes after the batch of `INTERFACE_PARTS`."""
    R, W = read_heads, memory_width
    return [(R, W), (R,), (1, W), (1,), (W,), (W,), (R,), (1,), (1,), (R, 3), (1,), (1,)]


def squash_interface(xi: torch.Tensor, read_heads: int, memory_width: int) -> dict[str, torch.Tensor]:
    """The interface parameters (eq. 2) from `xi [B, R*W + 3W + 5R + 3]`, and the two gates of eq. 7,
    `write_allocation_gate = g^w g^a` and `write_content_gate = g^w (1 - g^a)`."""
    B, R, W = xi.shape[0], read_heads, memory_width
    k_r, b_r, k_w, b_w, e, v, f, g_a, g_w, pi = torch.split(xi, interface_sizes(R, W), dim=-1)
    allocation_gate, write_gate = torch.sigmoid(g_a), torch.sigmoid(g_w)  # (B, 1) each
    return dict(
        read_keys=k_r.reshape(B, R, W),  # linear
        read_strengths=oneplus(b_r),  # (B, R)
        write_key=k_w.reshape(B, 1, W),  # linear
        write_strength=oneplus(b_w),  # (B, 1)
        erase=torch.sigmoid(e),  # (B, W)
        write_vector=v,  # (B, W), linear
        free_gates=torch.sigmoid(f),  # (B, R)
        allocation_gate=allocation_gate,
        write_gate=write_gate,
        read_modes=torch.softmax(pi.reshape(B, R, 3), dim=-1),  # (B, R, 3): backward, content, forward
        write_allocation_gate=write_gate * allocation_gate,
        write_content_gate=write_gate * (1.0 - allocation_gate),
    )
