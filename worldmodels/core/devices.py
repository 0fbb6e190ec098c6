"""Where tensors live: CUDA with `--gpu` when available, else the CPU with its compute threads."""

from __future__ import annotations

import contextlib
import sys

import torch

NO_CUDA_WARNING = "warning: --gpu given but CUDA is not available; using the CPU"
"""What `torch_device` prints on stderr when `--gpu` finds no CUDA device."""

_warned_no_cuda = False  # whether this process has printed NO_CUDA_WARNING


def torch_device(gpu: bool) -> torch.device:
    """CUDA with `gpu` when torch sees a CUDA device; else the CPU, saying so on stderr in one line when
    `gpu` asked for CUDA: once per process, since `python -m worldmodels.run` runs every stage (the
    Vision, the Model, an evaluation) in one process."""
    global _warned_no_cuda
    if gpu and torch.cuda.is_available():
        return torch.device("cuda")
    if gpu and not _warned_no_cuda:
        print(NO_CUDA_WARNING, file=sys.stderr)
        _warned_no_cuda = True
    return torch.device("cpu")


def set_threads(threads: int) -> None:
    """The compute threads of this process: torch's intra-op threads, which the DNC's Numba kernels
    share. A training stage takes the count its record holds (`layout.stage_threads`), so that a
    resume computes as the run it continues did."""
    torch.set_num_threads(threads)


def bf16_supported(device: torch.device) -> bool:
    """Whether bf16 autocast pays off here: native bf16 units (AVX512-BF16/AMX) or a recent GPU."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        with open("/proc/cpuinfo") as file:
            flags = file.read()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def autocast(device: torch.device, enabled: bool):
    """bf16 autocast on `device` when `enabled`, else a no-op context."""
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def adam(parameters, lr: float) -> torch.optim.Adam:
    """Adam as the stages train with it: torch's fused implementation (all parameters in a few
    kernels) where this torch has one for the parameters' device (CPU and CUDA from torch 2.4), else
    the default. On the development CPU it makes a Vision training step 1.03-1.06x faster, the same
    updates to float rounding (`python bench/bench_vision_model.py`, its paired "fused Adam" row)."""
    parameters = list(parameters)
    try:
        return torch.optim.Adam(parameters, lr=lr, fused=True)
    except (RuntimeError, TypeError):  # a torch, or a device, without the fused Adam
        return torch.optim.Adam(parameters, lr=lr)
