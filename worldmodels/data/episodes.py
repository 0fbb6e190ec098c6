"""Streaming training data from rollout files with bounded memory (thesis 3.3.1).

The thesis could not hold 10,000 rollouts in memory and wrote a loader that reads them in chunks,
in subprocesses. `FrameStream` does that for the Vision: each epoch it shuffles the rollouts,
reads them `chunk_rollouts` at a time (the next chunk loads in worker processes while the current
one trains), and shuffles the frames of a chunk across its rollouts. Every order derives from the
seed and the epoch, so a resumed run sees the same batches as an unbroken one.

The Model holds whole rollouts as `Episode`s (latents and actions; with `--model_input frames` the
raw Pommerman frames as uint8 and the actions one-hot, thesis 4.3.1.3) and trains on padded,
masked batches of them (`episode_batch`); the latents are the Vision's encodings of the rollouts,
one file per rollout (`latent_schema`).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from envs.pommerman.constants import NUM_ACTIONS
from worldmodels.core import seeding
from worldmodels.core.artefacts import Field, check_schema, load_npz
from worldmodels.core.errors import UserError
from worldmodels.data.rollouts import frame_count, load_frames, state_rollout_schema
from worldmodels.data.state_frames import scale


@dataclass(frozen=True)
class Batch:
    epoch: int
    chunk: int  # index of the chunk in this epoch's plan
    index: int  # index of the batch in its chunk
    frames: np.ndarray  # (B, H, W, 3) uint8 pixel frames, or (B, 375) uint8 Pommerman states


class FrameStream:
    """Shuffled mini-batches of frames from `paths`, `chunk_rollouts` rollouts in memory at a time."""

    def __init__(self, paths: Sequence[str], batch_size: int, chunk_rollouts: int, seed: int, executor=None):
        self.paths = [str(p) for p in paths]
        self.batch_size = batch_size
        self.chunk_rollouts = max(1, chunk_rollouts)
        self.seed = seed
        self.executor = executor
        self.counts = [frame_count(p) for p in self.paths]

    def plan(self, epoch: int) -> list[list[int]]:
        """The rollouts of each chunk of `epoch`, in the epoch's shuffled order."""
        order = seeding.generator(self.seed, seeding.VISION_FILE_ORDER, epoch).permutation(len(self.paths))
        return [order[i:i + self.chunk_rollouts].tolist() for i in range(0, len(order), self.chunk_rollouts)]

    def batches_in_chunk(self, chunk: list[int]) -> int:
        return math.ceil(sum(self.counts[i] for i in chunk) / self.batch_size)

    def batches_per_epoch(self, epoch: int) -> int:
        return sum(self.batches_in_chunk(chunk) for chunk in self.plan(epoch))

    def _load(self, chunk: list[int]) -> np.ndarray:
        paths = [self.paths[i] for i in chunk]
        if self.executor is None:
            return np.concatenate([load_frames(p) for p in paths])
        loaded = dict(self.executor.map_unordered(load_frames, paths))
        return np.concatenate([loaded[i] for i in range(len(paths))])

    def epoch(self, epoch: int, start_chunk: int = 0, start_batch: int = 0) -> Iterator[Batch]:
        """The batches of `epoch`, from batch `start_batch` of chunk `start_chunk` on (for resuming)."""
        plan = self.plan(epoch)
        pending: dict[int, object] = {}

        def prefetch(c: int) -> None:
            if c < len(plan):
                result: dict = {}
                thread = threading.Thread(target=lambda: result.setdefault("frames", self._load(plan[c])),
                                          daemon=True)
                thread.start()
                pending[c] = (thread, result)

        prefetch(start_chunk)
        for c in range(start_chunk, len(plan)):
            thread, result = pending.pop(c)
            thread.join()
            if "frames" not in result:  # the loader failed: load here to raise its error
                result["frames"] = self._load(plan[c])
            prefetch(c + 1)
            frames = result["frames"]
            order = seeding.generator(self.seed, seeding.VISION_FRAME_ORDER, epoch, c).permutation(len(frames))
            first = start_batch if c == start_chunk else 0
            for b in range(first, math.ceil(len(frames) / self.batch_size)):
                yield Batch(epoch, c, b, frames[order[b * self.batch_size:(b + 1) * self.batch_size]])


# ------------------------------------------------------------------------------ the Model's episodes

@dataclass(frozen=True)
class Episode:
    """One rollout as the Model sees it: the latents of its T+1 frames (or, with `--model_input
    frames`, the raw Pommerman frames), its T actions and terminations."""

    rollout_id: int
    mu: np.ndarray | None  # (T+1, z) float32 the Vision's latents; None for raw frames
    logvar: np.ndarray | None  # (T+1, z) float32
    actions: np.ndarray  # (T, A) float32, as the Model reads them (one-hot for Pommerman frames)
    terminated: np.ndarray  # (T,) bool
    states: np.ndarray | None = None  # (T+1, 375) uint8 raw Pommerman frames (thesis 4.3.1.3)

    @property
    def input_dim(self) -> int:
        return (self.mu if self.states is None else self.states).shape[1]

    def inputs(self, rng: np.random.Generator | None) -> np.ndarray:
        """(T+1, D) float32: the scaled raw frames, else z ~ N(mu, sigma) with `rng` (thesis 3.1.3) or mu."""
        if self.states is not None:
            return scale(self.states)
        if rng is None:
            return self.mu
        return self.mu + np.exp(0.5 * self.logvar) * rng.standard_normal(self.mu.shape, np.float32)


def latent_schema(z_dim: int) -> dict[str, Field]:
    """The keys of a rollout's latent file (`vision/latents/rollout_NNNNNN.npz`), one row per frame."""
    return {"mu": Field(np.float32, ("T+1", z_dim)), "logvar": Field(np.float32, ("T+1", z_dim))}


def load_episode(job: tuple[int, str, str, int, int]) -> Episode:
    """Task: read one rollout's actions and terminations and its latents, checking their sizes."""
    rollout_id, rollout, latent, z_dim, action_dim = job
    with np.load(rollout, allow_pickle=False) as data:
        try:
            actions, terminated = data["actions"], data["terminated"]
        except (KeyError, ValueError, OSError) as error:
            raise UserError(f"{rollout}: cannot read actions and terminated ({error})") from error
    check_schema(rollout, {"actions": actions, "terminated": terminated},
                 {"actions": Field(np.float32, ("T", action_dim)), "terminated": Field(np.bool_, ("T",))})
    latents = load_npz(latent)
    z_found = latents["mu"].shape[-1] if "mu" in latents and latents["mu"].ndim == 2 else None
    if z_found is not None and z_found != z_dim:
        raise UserError(f"{latent}: latents have z size {z_found}, but --z_dim is {z_dim}")
    check_schema(latent, latents, latent_schema(z_dim))
    if len(latents["mu"]) != len(actions) + 1:
        raise UserError(f"{latent}: {len(latents['mu'])} latents for a rollout of {len(actions)} steps "
                        f"({rollout}); rerun vision.py to re-encode it")
    return Episode(rollout_id, latents["mu"], latents["logvar"], actions, terminated)


def one_hot_actions(actions: np.ndarray, count: int) -> np.ndarray:
    """(T, 1) discrete actions 0..count-1 (Pommerman's) -> (T, count) float32 one-hot rows."""
    return np.eye(count, dtype=np.float32)[np.asarray(actions[:, 0], np.int64)]


def load_frame_episode(job: tuple[int, str]) -> Episode:
    """Task: one Pommerman rollout as raw frames (`states`) and one-hot actions, checked (thesis 4.3.1.3)."""
    rollout_id, rollout = job
    data = load_npz(rollout, state_rollout_schema())
    actions = data["actions"]
    if not np.all((actions == np.rint(actions)) & (actions >= 0) & (actions < NUM_ACTIONS)):
        raise UserError(f"{rollout}: 'actions' must be Pommerman's actions 0..{NUM_ACTIONS - 1}")
    return Episode(rollout_id, None, None, one_hot_actions(actions, NUM_ACTIONS), data["terminated"],
                   states=data["states"])


@dataclass
class EpisodeBatch:
    """Whole episodes padded to the longest: time-major arrays."""

    z: np.ndarray  # (T+1, B, D) the Model's inputs: sampled latents z, or scaled raw frames
    actions: np.ndarray  # (T, B, A)
    done: np.ndarray  # (T, B) the episode ended after this step
    mask: np.ndarray  # (T, B) the step is inside its episode


def episode_batch(episodes: Sequence[Episode], rng: np.random.Generator | None) -> EpisodeBatch:
    """Pad `episodes` into one batch; z ~ N(mu, sigma) with `rng` (thesis 3.1.3), or z = mu if None
    (raw frames are the same either way)."""
    T = max(len(e.actions) for e in episodes)
    B, D, A = len(episodes), episodes[0].input_dim, episodes[0].actions.shape[1]
    batch = EpisodeBatch(np.zeros((T + 1, B, D), np.float32), np.zeros((T, B, A), np.float32),
                         np.zeros((T, B), bool), np.zeros((T, B), bool))
    for b, e in enumerate(episodes):
        n = len(e.actions)
        batch.z[:n + 1, b] = e.inputs(rng)
        batch.actions[:n, b] = e.actions
        batch.done[:n, b] = e.terminated
        batch.mask[:n, b] = True
    return batch
