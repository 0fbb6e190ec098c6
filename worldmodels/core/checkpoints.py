"""Weights, optimiser state and snapshots as `.npz` (never pickle).

A module's parameters and buffers become arrays named `PREFIX/NAME`; an optimiser's state becomes
arrays `PREFIX/state/INDEX/KEY` plus its param groups as JSON in `PREFIX/param_groups`. Loading
checks that every expected array is there with the expected shape and names the file otherwise.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from worldmodels.core.artefacts import load_npz, save_npz
from worldmodels.core.errors import UserError


def module_arrays(module: torch.nn.Module, prefix: str = "") -> dict[str, np.ndarray]:
    return {f"{prefix}{name}": tensor.detach().cpu().numpy() for name, tensor in module.state_dict().items()}


def load_module(module: torch.nn.Module, data: dict, path: os.PathLike | str, prefix: str = "") -> None:
    """Copy arrays `PREFIX/NAME` from `data` into `module`; a missing or misshapen one is a UserError."""
    state = module.state_dict()
    for name, tensor in state.items():
        key = f"{prefix}{name}"
        if key not in data:
            raise UserError(f"{path}: missing weights {key!r}; was it written by another version or stage?")
        if tuple(data[key].shape) != tuple(tensor.shape):
            raise UserError(f"{path}: weights {key!r} have shape {tuple(data[key].shape)}, "
                            f"expected {tuple(tensor.shape)} for these settings")
        state[name] = torch.from_numpy(np.array(data[key])).to(tensor.dtype)
    module.load_state_dict(state)


def optimizer_arrays(optimizer: torch.optim.Optimizer, prefix: str) -> dict[str, np.ndarray]:
    state = optimizer.state_dict()
    arrays = {f"{prefix}param_groups": np.asarray(json.dumps(state["param_groups"]))}
    for index, values in state["state"].items():
        for key, value in values.items():
            arrays[f"{prefix}state/{index}/{key}"] = torch.as_tensor(value).detach().cpu().numpy()
    return arrays


def load_optimizer(optimizer: torch.optim.Optimizer, data: dict, prefix: str) -> None:
    groups = json.loads(str(data[f"{prefix}param_groups"]))
    state: dict[int, dict] = {}
    start = f"{prefix}state/"
    for key, value in data.items():
        if key.startswith(start):
            index, name = key[len(start):].split("/")
            state.setdefault(int(index), {})[name] = torch.from_numpy(np.array(value))
    optimizer.load_state_dict({"state": state, "param_groups": groups})
    # Each moment in its parameter's memory layout: a fused Adam walks the two in memory order, so a
    # channels-last convolution's moments loaded contiguous would update the wrong weights.
    for group in optimizer.param_groups:
        for param in group["params"]:
            values = optimizer.state.get(param, {})
            for name, value in values.items():
                if torch.is_tensor(value) and value.shape == param.shape and value.stride() != param.stride():
                    values[name] = torch.empty_like(param, dtype=value.dtype).copy_(value)


def rng_arrays(generator: torch.Generator, prefix: str) -> dict[str, np.ndarray]:
    return {f"{prefix}rng": generator.get_state().numpy()}


def load_rng(generator: torch.Generator, data: dict, prefix: str, path="snapshot") -> None:
    """Restore `generator`; a state of another device's generator (a training started on the CPU and
    resumed with --gpu, or the other way) is a UserError naming `path`."""
    try:
        generator.set_state(torch.from_numpy(np.array(data[f"{prefix}rng"])))
    except RuntimeError as error:
        raise UserError(f"{path}: its random generator is not a {generator.device.type} generator (the training "
                        "started on another device); resume it with --gpu as it started, or pass --no_resume "
                        "to start over") from error


def save_snapshot(path, model: torch.nn.Module, optimizer: torch.optim.Optimizer, generator: torch.Generator,
                  progress: dict, settings: dict) -> None:
    """Everything needed to resume training bit-exactly: weights, Adam state, RNG and progress."""
    arrays = module_arrays(model, "model/") | optimizer_arrays(optimizer, "optimizer/") | rng_arrays(generator, "")
    arrays["progress"] = np.asarray(json.dumps(progress))
    save_npz(path, arrays, settings)


def load_snapshot(path, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                  generator: torch.Generator) -> tuple[dict, dict]:
    """Restore a snapshot written by `save_snapshot`; returns (progress, settings)."""
    data = load_npz(path)
    load_module(model, data, path, "model/")
    load_optimizer(optimizer, data, "optimizer/")
    load_rng(generator, data, "", path)
    return json.loads(str(data["progress"])), data["settings"]


def resume_training(settings, folder: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                    generator: torch.Generator, start: dict) -> tuple[Path, dict]:
    """Where a training stage snapshots (`FOLDER/snapshot.npz`: only ever its own folder) and the
    progress it starts from: that of `--resume_from` (only read) or of its own snapshot, else `start`.
    A snapshot that trained more epochs than `--epoch` is a UserError (it cannot be undone)."""
    snapshot = Path(folder) / "snapshot.npz"
    source = Path(settings.resume_from) if settings.resume_from else snapshot
    progress = start
    if source.exists():
        progress, _ = load_snapshot(source, model, optimizer, generator)
        print(f"resuming from {source} after {progress['epoch']} epochs" +
              (f", {progress['iteration']} iterations" if "iteration" in progress else ""))
    if progress["epoch"] > settings.epoch:
        raise UserError(f"{source}: trained {progress['epoch']} epochs, more than --epoch {settings.epoch}; pass "
                        "--no_resume to start over")
    return snapshot, progress
