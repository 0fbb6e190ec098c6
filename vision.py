"""Stage 2: train the Vision on the random rollouts (thesis 3.1.2, 4.3.1.2; Tables 4.1, 4.4, 4.8, 4.9).

The Vision is the World Models ConvVAE for the pixel games (`--vision_type cvae`), and for
Pommerman's 375-value state frames the dense VAE (`vae`, Table 4.8) or autoencoder (`ae`, Table 4.9).

Reads   DATA_DIR/GAME/EXPERIMENT/random_rollouts/rollout_NNNNNN.npz   (or --rollouts_from's)
Writes  DATA_DIR/GAME/EXPERIMENT/vision/
          vision.npz                 the Vision's weights + settings
          latents/rollout_NNNNNN.npz mu, logvar (T+1, z) float32 of every frame of every rollout
          log.csv, loss.png          the losses every --snapshot_interval iterations
          samples/iteration_N.png    originals, reconstructions and decoded random z
          snapshot.npz               weights, Adam state, RNG and position, to resume from

    python vision.py --tag dtc/mdn-lstm
    python vision.py --tag ptc/mdn-lstm            # the dense VAE; then the test of Table 5.3:
    python -m worldmodels.state_reconstruction --tag ptc/mdn-lstm --compare ptc/vision-ae/mdn-lstm
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from envs import game_spec
from worldmodels.core import seeding
from worldmodels.core.artefacts import check_headers, trained_epochs
from worldmodels.core.checkpoints import resume_training, save_snapshot
from worldmodels.core.cli import resolve
from worldmodels.core.devices import adam, autocast, bf16_supported, set_threads, torch_device
from worldmodels.core.errors import UserError, report_errors
from worldmodels.core.executors import make_executor
from worldmodels.core.layout import (
    finish_stage,
    prepare_stage,
    stage_dir,
    stage_status,
    stage_threads,
    upstream_settings,
)
from worldmodels.core.logs import CSVLog, read_log
from worldmodels.core.media import collage, upscale, write_png
from worldmodels.core.plots import plot_log
from worldmodels.core.records import Inputs, Status
from worldmodels.core.settings import VisionSettings, identity, to_dict
from worldmodels.data.episodes import FrameStream
from worldmodels.data.rollouts import load_frames, rollout_ids, rollout_path, rollout_schema, state_rollout_schema
from worldmodels.vision.files import VISION_FILE, build_vision, encode_rollout, save_vision
from worldmodels.vision.vae import vae_loss

STAGE = "vision"
SAMPLES = 8  # frames in each sample collage


def rollout_files(settings: VisionSettings) -> list[Path]:
    """The rollouts to train on: 64x64 frames for the ConvVAE, Pommerman's states for the dense Visions."""
    pixels = game_spec(settings.game).pixels
    if pixels and settings.vision_type != "cvae":
        raise UserError(f"--vision_type {settings.vision_type}: the dense VAE and AE are for Pommerman's "
                        f"375-value states; {settings.game}'s rollouts are pixel frames (use --vision_type cvae)")
    if not pixels and settings.vision_type == "cvae":
        raise UserError(f"--vision_type cvae: the ConvVAE needs pixel frames; {settings.game}'s rollouts are "
                        "375-value states (use --vision_type vae or ae, Tables 4.8, 4.9)")
    folder = stage_dir(settings, "random_rollouts")
    upstream = upstream_settings(folder, "random_rollouts")
    if pixels and upstream.get("frame_resize") != 64:
        raise UserError(f"{folder / 'settings.json'}: frames are {upstream.get('frame_resize')} pixels wide; "
                        "the ConvVAE needs --frame_resize 64")
    paths = [rollout_path(folder, i) for i in rollout_ids(folder)]
    if not paths:
        raise UserError(f"{folder}: no rollout files; run random_rollouts.py first")
    schema = (rollout_schema(upstream["frame_resize"], game_spec(settings.game).action_dim) if pixels
              else state_rollout_schema())
    for path in paths:  # every file's keys, dtypes and shapes, before any training
        check_headers(path, schema)
    return paths


def inputs(settings: VisionSettings) -> dict[str, Inputs]:
    """What the Vision is made from: the rollout files (`worldmodels.core.records`)."""
    folder = stage_dir(settings, "random_rollouts")
    return {"the rollouts": Inputs(folder, tuple(rollout_path("", i).name for i in rollout_ids(folder)))}


def outputs(settings: VisionSettings) -> list[str]:
    """The Vision and a latent file per rollout."""
    return [VISION_FILE] + [f"latents/{name}" for name in inputs(settings)["the rollouts"].names]


def sidecars(settings: VisionSettings) -> list[str]:
    """The loss curve, once the log has a row."""
    log = stage_dir(settings, STAGE) / "log.csv"
    return ["loss.png"] if log.exists() and read_log(log) else []


def status(settings: VisionSettings) -> Status:
    """Whether the Vision is trained for these settings on these rollouts, and every rollout encoded."""
    return stage_status(settings, STAGE, inputs(settings), outputs(settings), sidecars(settings), "this Vision")


def is_complete(settings: VisionSettings) -> bool:
    return status(settings).complete


def write_sidecars(settings: VisionSettings) -> None:
    """The loss curve from `log.csv`."""
    folder = stage_dir(settings, STAGE)
    if sidecars(settings):
        plot_log(folder / "log.csv", "iteration", ["loss", "reconstruction", "kl"], folder / "loss.png",
                 title=f"Vision {settings.vision_type} ({settings.game}, z = {settings.z_dim})")


def sample_collage(vae, frames: np.ndarray, z: torch.Tensor, device) -> np.ndarray:
    """Rows: originals, their reconstructions (from mu), decoded random z (thesis Figure 3.2); a
    Pommerman frame is shown as its board."""
    vae.eval()
    with torch.no_grad():
        mu, _ = vae.encode(vae.frames_to_tensor(frames, device))
        rows = [frames, vae.tensor_to_frames(vae.decode(mu)), vae.tensor_to_frames(vae.decode(z))]
    vae.train()
    return upscale(collage([vae.frames_to_images(row) for row in rows]), 2)


def train_step(vae, optimizer, x: torch.Tensor, generator: torch.Generator, kl_tolerance: float,
               use_bf16: bool) -> tuple[float, float, float]:
    """One Adam step on the batch `x` (B, ...); returns its loss, reconstruction loss and KL. A
    non-finite loss takes no step (the caller stops on it)."""
    with autocast(x.device, use_bf16):
        reconstruction, mu, logvar = vae(x, generator)
        loss, r_loss, kl = vae_loss(x, reconstruction, mu, logvar, kl_tolerance, vae.variational)
    if not math.isfinite(loss.item()):
        return math.nan, math.nan, math.nan
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.item(), r_loss.item(), kl.item()


def train(settings: VisionSettings, folder: Path, paths: list[Path], device: torch.device) -> None:
    """Train the Vision (thesis 3.1.2, 4.3.1.2), resuming from the snapshot if there is one."""
    torch.manual_seed(settings.seed)  # the initial weights
    vae = build_vision(to_dict(settings)).to(device).to(memory_format=torch.channels_last)
    optimizer = adam(vae.parameters(), settings.learning_rate)
    generator = torch.Generator(device).manual_seed(seeding.int_seed(settings.seed, seeding.VISION_TRAINING))
    fresh = {"epoch": 0, "chunk": 0, "batch": 0, "iteration": 0}
    snapshot, progress = resume_training(settings, folder, vae, optimizer, generator, fresh)

    fixed = load_frames(str(paths[0]))
    fixed = fixed[np.linspace(0, len(fixed) - 1, SAMPLES).astype(int)]
    fixed_z = torch.randn(SAMPLES, settings.z_dim, generator=torch.Generator().manual_seed(settings.seed)).to(device)
    use_bf16 = vae.autocast_bf16 and bf16_supported(device)
    with make_executor(settings.cores) as executor:
        stream = FrameStream(paths, settings.batch_size, settings.chunk_rollouts, settings.seed,
                             executor if executor.workers > 1 else None)
        per_epoch = stream.batches_per_epoch(0)
        total = settings.epoch * per_epoch
        sums, frames_seen, start = np.zeros(3), 0, time.perf_counter()
        with CSVLog(folder / "log.csv", ["iteration", "epoch", "loss", "reconstruction", "kl", "frames_per_s"],
                    resume_after=("iteration", progress["iteration"])) as log, \
                tqdm(total=total, initial=progress["iteration"], unit="batch", desc=STAGE, dynamic_ncols=True) as bar:
            for epoch in range(progress["epoch"], settings.epoch):
                resume = epoch == progress["epoch"]
                for batch in stream.epoch(epoch, progress["chunk"] if resume else 0,
                                          progress["batch"] if resume else 0):
                    losses = train_step(vae, optimizer, vae.frames_to_tensor(batch.frames, device), generator,
                                        settings.kl_tolerance, use_bf16)
                    if not math.isfinite(losses[0]):
                        raise UserError(f"NaN loss at epoch {epoch + 1}, batch {progress['iteration'] + 1}; "
                                        f"the last good snapshot {snapshot} is kept (try a lower --learning_rate)")
                    sums += losses
                    frames_seen += len(batch.frames)
                    progress.update(epoch=epoch, chunk=batch.chunk, batch=batch.index + 1,
                                    iteration=progress["iteration"] + 1)
                    bar.update()
                    bar.set_postfix(loss=f"{losses[0]:.1f}", kl=f"{losses[2]:.1f}")
                    if progress["iteration"] % settings.snapshot_interval == 0:
                        n = frames_seen / len(batch.frames) or 1
                        log.write(dict(iteration=progress["iteration"], epoch=epoch + 1,
                                       loss=f"{sums[0] / n:.3f}", reconstruction=f"{sums[1] / n:.3f}",
                                       kl=f"{sums[2] / n:.3f}",
                                       frames_per_s=f"{frames_seen / (time.perf_counter() - start):.0f}"))
                        sums, frames_seen, start = np.zeros(3), 0, time.perf_counter()
                        write_png(folder / "samples" / f"iteration_{progress['iteration']:07d}.png",
                                  sample_collage(vae, fixed, fixed_z, device))
                        save_snapshot(snapshot, vae, optimizer, generator, progress, to_dict(settings))
                progress.update(epoch=epoch + 1, chunk=0, batch=0)
    save_vision(folder / VISION_FILE, vae.to(memory_format=torch.contiguous_format).cpu(), to_dict(settings))
    save_snapshot(snapshot, vae, optimizer, generator, progress, to_dict(settings))


def encode_latents(settings: VisionSettings, folder: Path, paths: list[Path]) -> None:
    """Encode every frame of every rollout to mu and logvar, in parallel (thesis 3.1.2); a latent file
    of the same settings is kept only if the Vision has not trained on since (its epochs are recorded)."""
    same = identity(settings) | {"epoch": trained_epochs(folder / VISION_FILE)}
    jobs = [(str(folder / VISION_FILE), str(p), str(folder / "latents" / p.name), same) for p in paths]
    counts = {"kept": 0, "encoded": 0}
    with make_executor(settings.cores, len(jobs)) as executor:
        for _, status in tqdm(executor.map_unordered(encode_rollout, jobs), total=len(jobs), unit="rollout",
                              desc="encoding", dynamic_ncols=True):
            counts[status] += 1
    print(f"latents of {len(jobs)} rollouts in {folder / 'latents'} ({counts['encoded']} encoded, "
          f"{counts['kept']} kept)")


def main(argv: list[str] | None = None) -> Path:
    # 1. Settings and the rollouts of stage 1.
    settings = resolve(STAGE, argv, __doc__)
    paths = rollout_files(settings)
    folder = prepare_stage(settings, STAGE, inputs(settings))
    device = torch_device(settings.gpu)
    set_threads(stage_threads(folder))

    # 2. Train the Vision on frames shuffled across rollouts, chunk by chunk.
    train(settings, folder, paths[:settings.train_rollouts], device)

    # 3. Pre-compute mu and logvar of every frame for the Model (thesis 3.1.2).
    encode_latents(settings, folder, paths)

    # 4. The record of what is complete, and the loss curve.
    finish_stage(folder, outputs(settings))
    write_sidecars(settings)
    return folder


if __name__ == "__main__":
    report_errors(main)()
