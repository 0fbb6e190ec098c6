"""The DNC's memory addressing as small pure functions: the reference (Graves et al. 2016, Methods).

One concept per function, in the order of a step: content weighting (eq. 3), retention (4),
usage (5), allocation (6), write weighting (7), erase and write (8), precedence (10), read
weighting (12) and read vectors (13); equation numbers as in docs/dnc.md. Every function works
per sample along its last dimensions, so nothing mixes two rows of a batch. Shapes use the
paper's symbols: batch `B`, memory slots `N`, word width `W`, read heads `R` and, for content
lookups, any number of keys `H`. Plain torch, left to autograd; the temporal link (eqs. 9, 11) is
in `dnc.link`, and the fast layer that computes the same values (`dnc.fast`) is checked against
these functions in the tests.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

EPSILON = 1e-6
"""The one small constant of the DNC: keeps norms, divisions and the allocation's products away
from zero (DeepMind's `_EPSILON`)."""


def oneplus(x: torch.Tensor) -> torch.Tensor:
    """`oneplus(x) = 1 + softplus(x)`, in `[1, inf)`: the key strengths `beta`."""
    return 1.0 + F.softplus(x)


def cosine_similarity(memory: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
    """Cosine similarity `D(k, M_i)` between each key and each memory word.

    Args:
      memory: `[B, N, W]` memory `M`.
      keys: `[B, H, W]` keys `k`.

    Returns:
      `[B, H, N]`: `<k, M_i> / (sqrt(|k|^2 + eps) * sqrt(|M_i|^2 + eps) + eps)`.
    """
    dot = torch.bmm(keys, memory.transpose(1, 2))  # (B, H, N)
    memory_norm = torch.sqrt(memory.pow(2).sum(-1) + EPSILON)  # (B, N)
    key_norm = torch.sqrt(keys.pow(2).sum(-1) + EPSILON)  # (B, H)
    return dot / (key_norm.unsqueeze(2) * memory_norm.unsqueeze(1) + EPSILON)


def content_weighting(
    memory: torch.Tensor, keys: torch.Tensor, strengths: torch.Tensor
) -> torch.Tensor:
    """Content-based addressing `C(M, k, beta)` (eq. 3).

    Args:
      memory: `[B, N, W]` memory `M`.
      keys: `[B, H, W]` keys `k`.
      strengths: `[B, H]` key strengths `beta >= 1`.

    Returns:
      `[B, H, N]`: `softmax_i(beta * D(k, M_i))`, each row summing to one.
    """
    return torch.softmax(cosine_similarity(memory, keys) * strengths.unsqueeze(-1), dim=-1)


def retention(free_gates: torch.Tensor, prev_read_weights: torch.Tensor) -> torch.Tensor:
    """Memory retention vector `psi_t = prod_r (1 - f_r * w^r_{t-1, r})` (eq. 4).

    Args:
      free_gates: `[B, R]` free gates `f`, in `[0, 1]`.
      prev_read_weights: `[B, R, N]` previous read weightings `w^r_{t-1}`.

    Returns:
      `[B, N]` retention `psi`, in `[0, 1]`.
    """
    return torch.prod(1.0 - free_gates.unsqueeze(-1) * prev_read_weights, dim=1)


def usage(
    prev_usage: torch.Tensor, prev_write_weights: torch.Tensor, psi: torch.Tensor, stop_gradient: bool = True
) -> torch.Tensor:
    """Usage `u_t = (u_{t-1} + w - u_{t-1} * w) * psi_t` with `w = w^w_{t-1}` (eq. 5).

    As in DeepMind's implementation no gradient flows through the previous write weights here
    (`stop_gradient=True`; the usage still passes gradient to the free gates through `psi`).
    `stop_gradient=False` keeps the whole step differentiable, for numerical gradient checks.

    Args:
      prev_usage: `[B, N]` usage `u_{t-1}`, in `[0, 1]`.
      prev_write_weights: `[B, N]` write weighting `w^w_{t-1}`.
      psi: `[B, N]` retention `psi_t`.

    Returns:
      `[B, N]` usage `u_t`, in `[0, 1]`.
    """
    w = prev_write_weights.detach() if stop_gradient else prev_write_weights
    return (prev_usage + w - prev_usage * w) * psi


def allocation(u: torch.Tensor) -> torch.Tensor:
    """Allocation weighting `a_t` (eq. 6): the least used slots first.

    `u_hat = eps + (1 - eps) u` is sorted ascending into `(s, phi)`,
    `a[phi_j] = (1 - s_j) prod_{i<j} s_i`. The gradient flows through the sorted values; the
    permutation `phi` is a constant, and the input is never reordered in place.

    Args:
      u: `[B, N]` usage `u_t`, in `[0, 1]`.

    Returns:
      `[B, N]` allocation weighting, in `[0, 1]`, summing to at most one.
    """
    u_hat = EPSILON + (1.0 - EPSILON) * u
    s, phi = torch.sort(u_hat, dim=-1, stable=True)  # (B, N) each; ties keep slot order
    # exclusive cumulative product: [1, s_0, s_0 s_1, ...]
    exclusive = torch.cumprod(torch.cat([torch.ones_like(s[:, :1]), s[:, :-1]], dim=-1), dim=-1)
    a_sorted = (1.0 - s) * exclusive  # (B, N)
    return torch.zeros_like(a_sorted).scatter(-1, phi, a_sorted)


def write_weighting(
    alloc: torch.Tensor, content: torch.Tensor, allocation_gate: torch.Tensor, write_gate: torch.Tensor
) -> torch.Tensor:
    """Write weighting `w^w_t = g^w (g^a a_t + (1 - g^a) c^w_t)` (eq. 7).

    Args:
      alloc: `[B, N]` allocation weighting `a_t`.
      content: `[B, N]` write content weighting `c^w_t = C(M_{t-1}, k^w, beta^w)`.
      allocation_gate: `[B, 1]` `g^a`, in `[0, 1]`.
      write_gate: `[B, 1]` `g^w`, in `[0, 1]`.

    Returns:
      `[B, N]` write weighting, summing to at most one.
    """
    return write_gate * (allocation_gate * alloc + (1.0 - allocation_gate) * content)


def erase_and_write(
    memory: torch.Tensor, write_weights: torch.Tensor, erase: torch.Tensor, write_vector: torch.Tensor
) -> torch.Tensor:
    """Memory update `M_t = M_{t-1} * (1 - w^w e^T) + w^w v^T` (eq. 8).

    Args:
      memory: `[B, N, W]` memory `M_{t-1}`.
      write_weights: `[B, N]` `w^w_t`.
      erase: `[B, W]` erase vector `e`, in `[0, 1]`.
      write_vector: `[B, W]` write vector `v`.

    Returns:
      `[B, N, W]` memory `M_t`.
    """
    w = write_weights.unsqueeze(-1)  # (B, N, 1)
    return memory * (1.0 - w * erase.unsqueeze(1)) + w * write_vector.unsqueeze(1)


def precedence(prev_precedence: torch.Tensor, write_weights: torch.Tensor) -> torch.Tensor:
    """Precedence `p_t = (1 - sum_i w^w_t[i]) p_{t-1} + w^w_t` (eq. 10).

    Args:
      prev_precedence: `[B, N]` `p_{t-1}`.
      write_weights: `[B, N]` `w^w_t`.

    Returns:
      `[B, N]` `p_t`, summing to at most one.
    """
    return (1.0 - write_weights.sum(-1, keepdim=True)) * prev_precedence + write_weights


def read_weighting(
    backward: torch.Tensor, content: torch.Tensor, forward: torch.Tensor, read_modes: torch.Tensor
) -> torch.Tensor:
    """Read weighting `w^r_t = pi_b b_t + pi_c c^r_t + pi_f f_t` (eq. 12).

    Args:
      backward: `[B, R, N]` backward weightings `b_t = L_t^T w^r_{t-1}`.
      content: `[B, R, N]` read content weightings `c^r_t = C(M_t, k^r, beta^r)`.
      forward: `[B, R, N]` forward weightings `f_t = L_t w^r_{t-1}`.
      read_modes: `[B, R, 3]` `pi` = softmax over `[backward, content, forward]`.

    Returns:
      `[B, R, N]` read weightings.
    """
    pi_b, pi_c, pi_f = read_modes.unbind(-1)  # (B, R) each
    return pi_b.unsqueeze(-1) * backward + pi_c.unsqueeze(-1) * content + pi_f.unsqueeze(-1) * forward


def read(memory: torch.Tensor, read_weights: torch.Tensor) -> torch.Tensor:
    """Read vectors `r_t = w^r_t M_t` (eq. 13).

    Args:
      memory: `[B, N, W]` memory `M_t`.
      read_weights: `[B, R, N]` read weightings.

    Returns:
      `[B, R, W]` read vectors.
    """
    return torch.bmm(read_weights, memory)
