"""The Vision's files, for every kind of Vision: build one from its settings, save and load it, and
encode rollouts to the latents the Model trains on (thesis 3.1.2).

The ConvVAE (`worldmodels.vision.vae`) and Pommerman's dense VAE and AE (`worldmodels.vision.dense`)
share one file format, `vision.npz`: the module's arrays and the settings that made it, so that
`load_vision` rebuilds whichever Vision a file holds from the file alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from worldmodels.core.artefacts import load_npz, save_npz
from worldmodels.core.checkpoints import load_module, module_arrays
from worldmodels.core.errors import UserError
from worldmodels.data.episodes import latent_schema
from worldmodels.data.rollouts import frame_count, load_frames
from worldmodels.vision.dense import DenseVision
from worldmodels.vision.vae import ConvVAE

VISION_FILE = "vision.npz"


def build_vision(settings: dict) -> nn.Module:
    """The Vision that `settings` (a VisionSettings as a dict) describe: the ConvVAE (`cvae`), or the
    dense VAE (`vae`, Table 4.8) or AE (`ae`, Table 4.9) of Pommerman's state frames."""
    if settings["vision_type"] == "cvae":
        return ConvVAE(settings["z_dim"])
    hidden = tuple(settings["hidden_dims"])
    if not hidden or min(hidden) < 1:
        raise UserError(f"--hidden_dims {','.join(map(str, hidden))}: expected one or more sizes >= 1")
    return DenseVision(settings["z_dim"], hidden, variational=settings["vision_type"] == "vae")


def save_vision(path, vae: nn.Module, settings: dict) -> None:
    save_npz(path, module_arrays(vae), settings)


def load_vision(path, device: torch.device | str = "cpu") -> tuple[nn.Module, dict]:
    """Rebuild the Vision from its file alone: (model in eval mode, the settings that made it)."""
    data = load_npz(path)
    settings = data["settings"]
    if "z_dim" not in settings or "vision_type" not in settings:
        raise UserError(f"{path}: not a Vision file (its settings lack z_dim and vision_type)")
    vae = build_vision(settings)
    load_module(vae, data, path)
    return vae.to(device).eval(), settings


@torch.no_grad()
def encode_frames(vae: nn.Module, frames: np.ndarray, batch_size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """uint8 frames (N, 64, 64, 3) or states (N, 375) -> `mu`, `logvar` (N, z) float32, `batch_size`
    frames a call (by default the Vision's `encode_batch`)."""
    device = next(vae.parameters()).device
    batch_size = batch_size or vae.encode_batch
    mus, logvars = [], []
    for start in range(0, len(frames), batch_size):
        mu, logvar = vae.encode(vae.frames_to_tensor(frames[start:start + batch_size], device))
        mus.append(mu.float().cpu().numpy())
        logvars.append(logvar.float().cpu().numpy())
    return np.concatenate(mus), np.concatenate(logvars)


_VISIONS: dict[tuple[str, int], nn.Module] = {}  # per process: the Vision of a file, by path and modification time


def encode_rollout(job: tuple[str, str, str, dict]) -> str:
    """Task: encode one rollout to its latent file unless a complete one exists; returns the status."""
    vision_path, rollout, latent, identity = job
    if Path(latent).exists():
        try:
            data = load_npz(latent, latent_schema(identity["z_dim"]))
            if len(data["mu"]) == frame_count(rollout) and all(
                    data["settings"].get(k) == v for k, v in identity.items()):
                return "kept"
        except UserError:
            pass
    key = (vision_path, Path(vision_path).stat().st_mtime_ns if Path(vision_path).exists() else 0)
    if key not in _VISIONS:  # a Vision trained on since is a new file
        torch.set_num_threads(1)
        _VISIONS.clear()
        _VISIONS[key] = load_vision(vision_path)[0]
    mu, logvar = encode_frames(_VISIONS[key], load_frames(rollout))
    save_npz(latent, {"mu": mu, "logvar": logvar}, identity)
    return "encoded"
