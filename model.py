"""Stage 3: train the Model, an MDN-RNN with an LSTM or a DNC (thesis 3.1.3, 3.2.3; Tables 4.2, 4.5, 4.7,
4.11, 4.13).

Reads   random_rollouts/rollout_NNNNNN.npz (actions, terminated) and vision/latents/ (mu, logvar);
        with --model_input frames (Pommerman, no Vision) the rollouts' raw `states` instead
Writes  DATA_DIR/GAME/EXPERIMENT/model/
          model.npz          the MDN-RNN's weights + settings (z_dim and action_dim included)
          log.csv, loss.png  training and held-out NLL or MSE (and done loss/accuracy) per epoch
          samples/           real next frames beside decoded predictions; dream.gif at the end (latents)
          snapshot.npz       weights, Adam state, RNG and epoch, to resume from

Teacher forcing on whole rollouts in batches (padded and masked), truncated backprop every
--sequence_length steps, z resampled from mu and logvar every epoch. The no-vision Pommerman
Models (thesis 4.3.1.3) read the scaled 375-value frame s_t and the one-hot action and predict
s_{t+1} with the squared error (--model_input frames --model_output mse).

    python model.py --tag dtc/mdn-lstm
    python model.py --tag dtc/mdn-dnc
    python model.py --tag ptc/no-vision/model-dnc
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from envs import game_spec
from envs.pommerman.constants import NUM_ACTIONS
from envs.pommerman.frame import FRAME_SIZE
from worldmodels.control.dream import dream, scripted_actions
from worldmodels.core import seeding
from worldmodels.core.artefacts import save_npz
from worldmodels.core.checkpoints import module_arrays, resume_training, save_snapshot
from worldmodels.core.cli import resolve
from worldmodels.core.devices import adam, set_threads, torch_device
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
from worldmodels.core.media import collage, upscale, write_gif, write_png
from worldmodels.core.plots import plot_log
from worldmodels.core.records import Inputs, Status
from worldmodels.core.settings import ModelSettings, to_dict
from worldmodels.data.episodes import Episode, episode_batch, load_episode, load_frame_episode
from worldmodels.data.rollouts import load_frames, rollout_ids, rollout_path
from worldmodels.data.state_frames import board_images, decode, part_correct
from worldmodels.memory.mdnrnn import MODEL_FILE, build_model, load_model, model_loss
from worldmodels.memory.sampler import draw, sample_mixture
from worldmodels.vision.files import VISION_FILE, load_vision

STAGE = "model"


def model_dims(settings: ModelSettings) -> tuple[int, int]:
    """The size of what the Model reads and predicts and of its action input: z_dim (from the Vision
    unless given, and it must agree) and the game's action size; for raw frames 375 and 6 (one-hot)."""
    if settings.model_input == "frames":
        return frame_dims(settings)
    if settings.model_output != "mdn":
        raise UserError(f"--model_output {settings.model_output}: the Model predicts latents with an MDN; "
                        "the MSE model predicts raw Pommerman frames (with --model_input frames)")
    vision_folder = stage_dir(settings, "vision")
    vision = upstream_settings(vision_folder, "vision")
    if settings.z_dim is not None and settings.z_dim != vision["z_dim"]:
        raise UserError(f"{vision_folder / VISION_FILE}: the Vision has z_dim {vision['z_dim']}, "
                        f"but --z_dim is {settings.z_dim}")
    return vision["z_dim"], game_spec(settings.game).action_dim


def frame_dims(settings: ModelSettings) -> tuple[int, int]:
    """The no-vision Model's sizes (thesis 4.3.1.3): the 375-value frame in and out, one-hot actions."""
    if game_spec(settings.game).pixels:
        raise UserError(f"--model_input frames: raw frames are Pommerman's 375-value states; --game "
                        f"{settings.game} needs --model_input latents (a Vision's z)")
    if settings.model_output != "mse":
        raise UserError(f"--model_output {settings.model_output}: with --model_input frames the Model predicts "
                        "the next frame directly (--model_output mse, thesis 4.3.1.3)")
    if settings.z_dim not in (None, FRAME_SIZE):
        raise UserError(f"--z_dim {settings.z_dim}: with --model_input frames the Model reads and predicts "
                        f"the {FRAME_SIZE}-value frame; leave --z_dim out")
    return FRAME_SIZE, NUM_ACTIONS


def load_episodes(settings: ModelSettings) -> list[Episode]:
    """Every rollout's actions and latents (small enough to hold: 0.5 KB per frame at z = 64), or its
    raw frames (375 bytes per frame)."""
    rollouts, latents = stage_dir(settings, "random_rollouts"), stage_dir(settings, "vision") / "latents"
    ids = rollout_ids(rollouts)
    if not ids:
        raise UserError(f"{rollouts}: no rollout files; run random_rollouts.py first")
    if settings.model_input == "frames":
        jobs = [(i, str(rollout_path(rollouts, i))) for i in ids]
        with make_executor(settings.cores, len(jobs)) as executor:
            loaded = dict(executor.map_unordered(load_frame_episode, jobs))
        return [loaded[i] for i in range(len(jobs))]
    missing = [i for i in ids if not (latents / rollout_path(latents, i).name).exists()]
    if missing:
        raise UserError(f"{rollout_path(latents, missing[0])}: no latents for {len(missing)} rollouts; "
                        "run vision.py first")
    jobs = [(i, str(rollout_path(rollouts, i)), str(rollout_path(latents, i)), settings.z_dim,
             game_spec(settings.game).action_dim) for i in ids]
    with make_executor(settings.cores, len(jobs)) as executor:
        loaded = dict(executor.map_unordered(load_episode, jobs))
    return [loaded[i] for i in range(len(jobs))]


def split(episodes: list[Episode], fraction: float, seed: int) -> tuple[list[Episode], list[Episode]]:
    """Hold out a seeded share of the rollouts (at least one when there are two or more)."""
    held = min(len(episodes) - 1, max(1 if fraction > 0 else 0, round(fraction * len(episodes))))
    order = seeding.generator(seed, seeding.MODEL_HELD_OUT).permutation(len(episodes))
    return [episodes[i] for i in sorted(order[held:])], [episodes[i] for i in sorted(order[:held])]


def loss_name(model) -> str:
    """What the prediction loss is called in logs: the MDN's NLL, or the MSE of the frame model."""
    return "mse" if model.output == "mse" else "nll"


def tensors(batch, device):
    return tuple(torch.as_tensor(x, device=device) for x in (batch.z, batch.actions, batch.done, batch.mask))


def epoch_batches(lengths: np.ndarray, batch_size: int, pool: int, rng: np.random.Generator) -> list[np.ndarray]:
    """The rollout indices of each mini-batch of one epoch: a shuffled order cut into batches, or with
    `pool` > 0 each run of `pool * batch_size` shuffled rollouts sorted by length, cut into batches and
    the batches shuffled (every rollout once either way; batches of similar lengths pad less).

    Args:
      lengths: `[E]` steps of each rollout.
    Returns:
      batches of at most `batch_size` indices into `lengths`.
    """
    order = rng.permutation(len(lengths))
    if pool == 0:
        return [order[i:i + batch_size] for i in range(0, len(order), batch_size)]
    batches = []
    for start in range(0, len(order), pool * batch_size):
        run = order[start:start + pool * batch_size]
        run = run[np.argsort(lengths[run], kind="stable")]
        batches += [run[i:i + batch_size] for i in range(0, len(run), batch_size)]
    return [batches[i] for i in rng.permutation(len(batches))]


def train_chunk(model, optimizer, z, a, done, mask, state, settings: ModelSettings):
    """One Adam step of truncated backprop over a chunk of `S` steps: inputs `z` (S+1, B, D) (the last
    row is only a target), actions `a` (S, B, A), `done` and `mask` (S, B). Returns the losses (total,
    prediction, done) and the state, detached, to carry into the next chunk; a non-finite loss takes
    no step (the caller stops on it)."""
    prediction, state = model(z[:-1], a, state)
    loss, nll, done_loss = model_loss(prediction, z[1:], done, mask, settings.done_pos_weight)
    if not math.isfinite(loss.item()):
        return (math.nan,) * 3, state
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if settings.gradient_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), settings.gradient_clip)
    optimizer.step()
    return (loss.item(), nll.item(), done_loss.item()), state.detach()


def train_epoch(model, optimizer, episodes, settings: ModelSettings, epoch: int, device, bar) -> dict:
    """One epoch of teacher forcing with truncated backprop (thesis 3.1.3)."""
    lengths = np.array([len(e.actions) for e in episodes])
    batches = epoch_batches(lengths, settings.batch_size, settings.length_pool,
                            seeding.generator(settings.seed, seeding.MODEL_BATCHES, epoch))
    rng = seeding.generator(settings.seed, seeding.MODEL_Z_SAMPLES, epoch)  # z ~ N(mu, sigma), anew each epoch
    sums, steps = np.zeros(3), 0
    for number, indices in enumerate(batches):
        batch = episode_batch([episodes[i] for i in indices], rng)
        z, a, done, mask = tensors(batch, device)
        state = None
        for t0 in range(0, a.shape[0], settings.sequence_length):
            t1 = min(t0 + settings.sequence_length, a.shape[0])
            losses, state = train_chunk(model, optimizer, z[t0:t1 + 1], a[t0:t1], done[t0:t1], mask[t0:t1],
                                        state, settings)
            if not math.isfinite(losses[0]):
                raise UserError(f"NaN loss at epoch {epoch + 1}, batch {number + 1}; "
                                "the last good snapshot is kept (try a lower --learning_rate or --gradient_clip)")
            n = int(mask[t0:t1].sum())
            sums += np.array(losses) * n
            steps += n
        bar.update(int(batch.mask.sum()))
    return dict(zip(["loss", loss_name(model), "done_loss"], sums / max(steps, 1), strict=True)) | {"steps": steps}


@torch.no_grad()
def evaluate(model, episodes, settings: ModelSettings, device) -> dict:
    """Held-out NLL with z = mu (or MSE), the done head's accuracy at 0.5, and for raw frames the mean
    share of the parts of thesis 4.3.2.2 predicted right."""
    name = loss_name(model)
    if not episodes:
        return {f"val_{name}": float("nan"), "val_done_accuracy": float("nan"), "val_parts_accuracy": float("nan")}
    model.eval()
    sums, steps, correct, parts = 0.0, 0, 0, 0.0
    episodes = sorted(episodes, key=lambda e: len(e.actions))  # less padding; the sums are the same
    for start in range(0, len(episodes), settings.batch_size):
        z, a, done, mask = tensors(episode_batch(episodes[start:start + settings.batch_size], None), device)
        prediction, _ = model(z[:-1], a)
        _, loss, _ = model_loss(prediction, z[1:], None, mask)
        n = int(mask.sum())
        sums, steps = sums + loss.item() * n, steps + n
        if prediction.done_logit is not None:
            correct += int((((model.done_probability(prediction.done_logit) > 0.5) == done) & mask).sum())
        if settings.model_input == "frames":
            valid = mask.cpu().numpy()
            predicted, real = decode(prediction.mean.cpu().numpy()[valid]), decode(z[1:].cpu().numpy()[valid])
            parts += part_correct(predicted, real).mean(1).sum()
    model.train()
    accuracy = correct / steps if model.done is not None else float("nan")
    return {f"val_{name}": sums / steps, "val_done_accuracy": accuracy,
            "val_parts_accuracy": parts / steps if settings.model_input == "frames" else float("nan")}


@torch.no_grad()
def prediction_collage(model, vae, episode: Episode, frames: np.ndarray, settings, device, steps: int = 64):
    """Rows: real frames t+1 and the decoded samples of z_{t+1} given the real history (thesis 3.1.3)."""
    n = min(steps, len(episode.actions))
    prediction, _ = model(torch.as_tensor(episode.mu[:n, None], device=device),
                          torch.as_tensor(episode.actions[:n, None], device=device))
    mixture = prediction.mixture
    rng = seeding.generator(settings.seed, seeding.MODEL_SAMPLES_GIF)
    uniforms, normals = draw(rng, n, settings.z_dim, mixture.logpi.shape[-2] == 1)
    z = sample_mixture(*(m[:, 0].cpu().numpy() for m in mixture), uniforms, normals, settings.sample_temperature)
    decoded = vae.decode(torch.as_tensor(z, dtype=torch.float32)).clamp(0, 1)
    predicted = vae.tensor_to_frames(decoded)
    every = max(1, n // 8)
    rows = [frames[1:n + 1:every][:8], predicted[::every][:8]]
    return upscale(collage([vae.frames_to_images(row) for row in rows]), 2)


@torch.no_grad()
def frame_collage(model, episode: Episode, device, steps: int = 64) -> np.ndarray:
    """Rows: the real boards of s_{t+1} and the boards of the decoded predictions given the real history."""
    n = min(steps, len(episode.actions))
    prediction, _ = model(torch.as_tensor(episode.inputs(None)[:n, None], device=device),
                          torch.as_tensor(episode.actions[:n, None], device=device))
    every = max(1, n // 8)
    real = episode.states[1:n + 1:every][:8].astype(np.int64)
    predicted = decode(prediction.mean[:, 0].cpu().numpy())[::every][:8]
    return upscale(collage([board_images(real), board_images(predicted)]), 2)


@torch.no_grad()
def dream_gif(model, vae, episode: Episode, settings: ModelSettings, path: Path, steps: int = 300) -> int:
    """A dream from a real first frame under the scripted actions (thesis 4.2.1.3); returns its length."""
    actions = scripted_actions(settings.game, steps)[:, None]
    rng = seeding.generator(settings.seed, seeding.MODEL_DREAM_GIF)
    z, alive = dream(model, episode.mu[:1], actions, settings.sample_temperature, rng)
    length = int(alive[:, 0].sum())
    decoded = vae.decode(torch.as_tensor(z[:length, 0])).clamp(0, 1)
    write_gif(path, vae.frames_to_images(vae.tensor_to_frames(decoded)), fps=30, scale=4)
    return length


def inputs(settings: ModelSettings) -> dict[str, Inputs]:
    """What the Model is made from: the rollouts (their actions and done flags, or their raw frames),
    and the latents and Vision of stage 2 (`worldmodels.core.records`)."""
    rollouts = stage_dir(settings, "random_rollouts")
    names = tuple(rollout_path("", i).name for i in rollout_ids(rollouts))
    groups = {"the rollouts": Inputs(rollouts, names)}
    if settings.model_input == "latents":
        vision = stage_dir(settings, "vision")
        groups |= {"the latents": Inputs(vision, tuple(f"latents/{name}" for name in names)),
                   VISION_FILE: Inputs(vision, (VISION_FILE,))}
    return groups


def sidecars(settings: ModelSettings) -> list[str]:
    """The loss curves and, for a latent Model, the dream under scripted actions."""
    return ["loss.png"] + (["samples/dream.gif"] if settings.model_input == "latents" else [])


def status(settings: ModelSettings) -> Status:
    """Whether the Model is trained for these settings on these inputs (`worldmodels.core.records`)."""
    try:
        settings.z_dim = model_dims(settings)[0]  # as main() fills it in, from the Vision
    except UserError as error:
        return Status(False, str(error))
    return stage_status(settings, STAGE, inputs(settings), [MODEL_FILE], sidecars(settings), "this Model")


def is_complete(settings: ModelSettings) -> bool:
    return status(settings).complete


def sample_episode(settings: ModelSettings) -> Episode:
    """The rollout the samples and the dream GIF show: the first held-out one (`split`), else the first."""
    rollouts = stage_dir(settings, "random_rollouts")
    ids = rollout_ids(rollouts)
    order = split(list(range(len(ids))), settings.validation_fraction, settings.seed)
    i = ids[(order[1] or order[0])[0]]
    if settings.model_input == "frames":
        return load_frame_episode((i, str(rollout_path(rollouts, i))))
    latents = stage_dir(settings, "vision") / "latents"
    return load_episode((i, str(rollout_path(rollouts, i)), str(rollout_path(latents, i)), settings.z_dim,
                         game_spec(settings.game).action_dim))


def write_sidecars(settings: ModelSettings) -> int | None:
    """The missing loss curves and dream GIF, from `model.npz` (and the Vision); returns the dream's
    length when it was written."""
    settings.z_dim = model_dims(settings)[0]
    folder = stage_dir(settings, STAGE)
    name = "mse" if settings.model_output == "mse" else "nll"
    frames = settings.model_input == "frames"
    if not (folder / "loss.png").exists():
        plot_log(folder / "log.csv", "epoch", [name, f"val_{name}", *(["val_parts_accuracy"] if frames else [])],
                 folder / "loss.png", title=(f"{settings.model_type.upper()} on raw frames, MSE ({settings.game})"
                                             if frames else f"MDN-{settings.model_type.upper()} ({settings.game})"))
    if frames or (folder / "samples" / "dream.gif").exists():
        return None
    model, _ = load_model(folder / MODEL_FILE)
    vae, _ = load_vision(stage_dir(settings, "vision") / VISION_FILE)
    return dream_gif(model, vae, sample_episode(settings), settings, folder / "samples" / "dream.gif")


def main(argv: list[str] | None = None) -> Path:
    # 1. Settings; the sizes come from the Vision and the game.
    settings = resolve(STAGE, argv, __doc__)
    settings.z_dim, action_dim = model_dims(settings)
    device = torch_device(settings.gpu)
    episodes = load_episodes(settings)
    folder = prepare_stage(settings, STAGE, inputs(settings))
    set_threads(stage_threads(folder))
    train_set, validation = split(episodes, settings.validation_fraction, settings.seed)
    described = to_dict(settings) | {"action_dim": action_dim}

    # 2. The MDN-RNN, its optimiser, and the snapshot to resume from.
    torch.manual_seed(settings.seed)
    model = build_model(described).to(device)
    optimizer = adam(model.parameters(), settings.learning_rate)
    generator = torch.Generator().manual_seed(settings.seed)  # kept in snapshots for later stochastic parts
    snapshot, progress = resume_training(settings, folder, model, optimizer, generator, {"epoch": 0})

    # 3. Train, epoch by epoch, logging the held-out NLL (or MSE).
    frames = settings.model_input == "frames"
    vae = None if frames else load_vision(stage_dir(settings, "vision") / VISION_FILE)[0]
    sample = validation[0] if validation else train_set[0]
    sample_frames = None if frames else load_frames(str(rollout_path(stage_dir(settings, "random_rollouts"),
                                                                     sample.rollout_id)))
    name = loss_name(model)
    columns = ["epoch", "loss", name, "done_loss", f"val_{name}", "val_done_accuracy",
               *(["val_parts_accuracy"] if frames else []), "steps_per_s"]
    total_steps = settings.epoch * sum(len(e.actions) for e in train_set)
    with CSVLog(folder / "log.csv", columns, resume_after=("epoch", progress["epoch"])) as log, \
            tqdm(total=total_steps, initial=progress["epoch"] * total_steps // settings.epoch, unit="step",
                 unit_scale=True, desc=f"{STAGE} ({settings.model_type})", dynamic_ncols=True) as bar:
        for epoch in range(progress["epoch"], settings.epoch):
            start = time.perf_counter()
            row = train_epoch(model, optimizer, train_set, settings, epoch, device, bar)
            row |= evaluate(model, validation, settings, device)
            log.write({"epoch": epoch + 1, "steps_per_s": f"{row['steps'] / (time.perf_counter() - start):.0f}",
                       **{k: f"{row[k]:.4f}" for k in columns[1:-1]}})
            bar.set_postfix({name: f"{row[name]:.4g}", f"val_{name}": f"{row[f'val_{name}']:.4g}"})
            progress = {"epoch": epoch + 1}
            if progress["epoch"] % settings.snapshot_interval == 0 or progress["epoch"] == settings.epoch:
                model.cpu()
                write_png(folder / "samples" / f"epoch_{epoch + 1:04d}.png",
                          frame_collage(model, sample, "cpu") if frames else
                          prediction_collage(model, vae, sample, sample_frames, settings, "cpu"))
                model.to(device)
                save_snapshot(snapshot, model, optimizer, generator, progress, described)

    # 4. The Model, the record of what is complete, its curves and (latents) a dream under scripted actions.
    model.cpu().eval()
    for old in sidecars(settings):  # of the Model as it was before this run, if any
        (folder / old).unlink(missing_ok=True)
    save_npz(folder / MODEL_FILE, module_arrays(model), described)
    finish_stage(folder, [MODEL_FILE])
    length = write_sidecars(settings)
    if frames:
        print(f"Model in {folder / MODEL_FILE}; held-out MSE {last_logged(folder, f'val_{name}')}, parts "
              f"predicted right {last_logged(folder, 'val_parts_accuracy')} (python -m worldmodels.dnc_vs_lstm "
              "compares the LSTM and DNC Models)")
        return folder
    print(f"Model in {folder / MODEL_FILE}; a dream under scripted actions lasted {length - 1} steps "
          f"({folder / 'samples' / 'dream.gif'})")
    return folder


def last_logged(folder: Path, column: str) -> str:
    """The last logged value of `column` (a resumed, complete run trains no epoch to report)."""
    rows = read_log(folder / "log.csv")
    return rows[-1][column] if rows else "nan"


if __name__ == "__main__":
    report_errors(main)()
