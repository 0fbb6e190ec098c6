"""`python -m worldmodels.run TAG --estimate`: the work of a tag's pipeline, how long it will take on this
machine, the disk it will write and the memory it will need, before any of it runs.

Each step of the pipeline is timed by running the stage's own code for about a second at the tag's
sizes (`CALIBRATION_SECONDS`), in a temporary folder that is removed afterwards, so nothing is written
under `--data_dir`:

    random_rollouts  a few rollouts of Algorithm 1 (`collect_rollout`, `collect_game`), compressed as
                     the stage writes them: seconds and bytes per frame, and the episodes' length
    vision           Adam steps of the Vision on those frames (`vision.train_step`) and the encoding
                     of latents (`encode_frames`)
    model            truncated-backprop chunks of the MDN-RNN at its sizes (`model.train_chunk`)
    controller       dream steps of the whole population (`dream_returns`), or real episodes in
                     lockstep batches (`run_episodes`; Pommerman `run_team_game`) with a Vision and
                     Model of the tag's sizes
    test             real episodes, as the controller's
    evaluations      fresh random games and the Models' predictions (dnc-vs-lstm), or the Visions'
                     reconstructions (state reconstruction)

The work is counted as the stage will do it: the rollouts of `--num_rollouts`; the Vision's batches
from the frames on disk (`FrameStream`) or, before the rollouts exist, from the calibrated episode
length; the Model's chunks from the same seeded batch plan as `model.py` (`epoch_batches`);
generations x population x trials episodes. Where a length is not known before the run (a trained
agent's or a dream's episodes), the projection is a range from episodes as long as random ones to
episodes at the cap, and the figure given is its middle. A step already complete for its settings and
inputs costs nothing. Disk: the stage's files (rollouts and latents from the bytes the calibration
wrote; Vision and Model files and their snapshots from their parameters). Memory: the process's
resident size after the calibration, once per worker, plus what the stage holds (a chunk of frames,
the Model's latents, the activations of a step counted by `dnc.fast.perf.count_saved`).

    python -m worldmodels.run dtc/mdn-dnc --estimate             # every stage, then the total
    python -m worldmodels.run cr0/mdn-lstm --estimate --cores 16 # on a machine with 16 cores
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import json
import math
import os
import resource
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dnc.fast.perf import count_saved
from envs import game_spec
from envs.pommerman.constants import NUM_ACTIONS
from envs.pommerman.frame import FRAME_SIZE
from worldmodels.control.agent import LOCKSTEP, EpisodeJob, forget_worker, lockstep_tasks, run_episodes
from worldmodels.control.dream import dream_returns
from worldmodels.control.policy import controller_shape
from worldmodels.core import seeding, tags
from worldmodels.core.artefacts import save_npz
from worldmodels.core.checkpoints import module_arrays
from worldmodels.core.cli import resolve
from worldmodels.core.devices import adam, bf16_supported, set_threads
from worldmodels.core.executors import resolve_cores
from worldmodels.core.layout import stage_dir
from worldmodels.core.settings import STAGES, identity, to_dict
from worldmodels.data.rollouts import (
    AGENTS_PER_GAME,
    close_envs,
    collect_game,
    collect_rollout,
    frame_count,
    load_frames,
    rollout_ids,
    rollout_path,
)
from worldmodels.memory.mdnrnn import MODEL_FILE, build_model
from worldmodels.pommerman import team
from worldmodels.pommerman.pair import GAME_STEPS
from worldmodels.stages import flags_taken, load_stage
from worldmodels.vision.files import VISION_FILE, build_vision, encode_frames, save_vision

CALIBRATION_SECONDS = 1.0
"""How long each calibration times the stage's code (after a warm-up call), at least two calls."""

CALIBRATION_STEPS = 128
"""At most this many steps in a timed Model chunk (the thesis's --sequence_length: a shorter chunk
keeps its activations in cache and steps about a third faster than the training does)."""

DREAM_STEPS = 4
"""A dream is timed over this many steps and twice as many (the difference is a step's cost)."""

CALIBRATION_EPISODES = (10, 100)
"""The steps of the short and the long episodes an episode's cost is fitted to (`episode_cost`)."""


@dataclass
class Estimate:
    """One step of a pipeline: the work it will do and what that costs here."""

    step: str  # the stage (or evaluation), with a part after a colon: "vision: latents"
    folder: str  # where its outputs go: GAME/EXPERIMENT/STAGE
    work: str  # the work in words
    seconds: float  # projected; the middle of [low, high]
    low: float
    high: float
    disk: int  # bytes it writes
    memory: int  # peak resident bytes, over all its processes
    basis: str  # the calibrated rate it rests on
    complete: bool = False  # complete already: nothing to do
    open_ended: bool = False  # a controller that runs until a target: what one more generation costs
    counts: dict = field(default_factory=dict)  # the exact work: rollouts, batches, chunks, episodes


def projected(step, folder, work, per_unit: float, low_units: float, high_units: float, workers: int = 1,
              **rest) -> Estimate:
    """An estimate of `low_units` to `high_units` of work at `per_unit` seconds each, on `workers`; a
    step already complete (`complete=True`) costs nothing."""
    if rest.get("complete"):
        per_unit = 0.0
    low, high = per_unit * low_units / workers, per_unit * high_units / workers
    return Estimate(step, folder, work, (low + high) / 2, low, high, **rest)


def lockstep_workers(game: str, cores: int, episodes: int) -> float:
    """The workers a call of `episodes` real episodes keeps busy on average: its tasks (a pixel game's
    lockstep batches, `worldmodels.control.agent.run_jobs`; a Pommerman game each) in waves of `cores`."""
    tasks = lockstep_tasks(episodes) if game_spec(game).pixels else episodes
    return tasks / math.ceil(tasks / cores) if tasks else 1.0


# -------------------------------------------------------------------------------------- measuring

def timed(call: Callable[[], object], least: int = 3) -> float:
    """Seconds of one `call()`, after a warm-up call: the median of at least `least` calls, more while
    within `CALIBRATION_SECONDS` (the fastest call, steadier on a shared machine, predicted the
    Model's training about 20% fast: a stage meets the same noise the calibration does)."""
    budget = CALIBRATION_SECONDS
    call()
    times, start = [], time.perf_counter()
    while len(times) < least or time.perf_counter() - start < budget:
        begin = time.perf_counter()
        call()
        times.append(time.perf_counter() - begin)
    return float(np.median(times))


def resident_bytes() -> int:
    """This process's resident size now (what a worker of the stage starts from); the peak so far where
    /proc is not there."""
    try:
        with open("/proc/self/statm") as file:
            return int(file.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


@contextlib.contextmanager
def threads(count: int):
    """torch's compute threads set to `count` for the block (the stage's `--cores`), then restored."""
    before = torch.get_num_threads()
    set_threads(count)
    try:
        yield
    finally:
        set_threads(before)


@dataclass(frozen=True)
class EpisodeCost:
    """What an episode costs on one core: seconds per step, and per episode apart from its steps (the
    reset, a file written)."""

    per_step: float
    per_episode: float

    def seconds(self, episodes: float, steps: float) -> float:
        return episodes * self.per_episode + steps * self.per_step

    def __str__(self) -> str:
        return f"{1e3 * self.per_step:.2f} ms per step and {1e3 * self.per_episode:.0f} ms per episode on one core"


def episode_cost(play: Callable[[int, int], tuple[float, int]], cap: int) -> EpisodeCost:
    """Fit `EpisodeCost` to episodes cut at `CALIBRATION_EPISODES` steps, short and long (`play(index,
    steps)` plays episode `index` for at most `steps`, returning its seconds and steps), after a warm-up
    episode that builds the environment; the faster of two of each length, since noise only slows."""
    few, many = CALIBRATION_EPISODES
    play(0, min(cap, few))
    short, long = (min(play(i, min(cap, n)) for i in ids) for n, ids in ((few, (1, 2)), (many, (3, 4))))
    if long[1] <= short[1]:  # episodes that end before the short ones' cut
        return EpisodeCost(long[0] / max(long[1], 1), 0.0)
    per_step = max(long[0] - short[0], 0.0) / (long[1] - short[1])
    return EpisodeCost(per_step, max(short[0] - per_step * short[1], 0.0))


def parameter_bytes(module: torch.nn.Module) -> int:
    return sum(p.numel() * p.element_size() for p in module.parameters())


def training_bytes(module: torch.nn.Module) -> int:
    """Four copies of a trained module's weights: on disk its file and its snapshot (the weights and
    Adam's two moments); in memory the weights, their gradients and Adam's two moments."""
    return 4 * parameter_bytes(module)


def mb(n: float) -> str:
    return f"{n / 2**20:,.0f} MB" if n < 2**30 else f"{n / 2**30:,.1f} GB"


def duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


# ----------------------------------------------------------------------------------- the workspace

@dataclass
class Rollouts:
    """What a rollout set is, measured or known: the length of each episode (steps), the seconds and
    bytes per frame of collecting it, and whether the lengths are the real ones on disk."""

    lengths: np.ndarray  # (rollouts,) steps of each episode (Pommerman: of each game)
    view_lengths: np.ndarray  # (files,) steps of each rollout file (Pommerman: four views a game)
    cost: EpisodeCost  # of a rollout (Pommerman: of a game), its files written
    bytes_per_frame: float
    on_disk: bool
    paths: list[str]  # files of frames to calibrate the Vision with


class Workspace:
    """The temporary folder of one estimate and what its calibrations measured (each once)."""

    def __init__(self, cores: int):
        self.folder = Path(tempfile.mkdtemp(prefix="worldmodels-estimate-"))
        self.cores = resolve_cores(cores)
        self.cache: dict = {}

    def close(self) -> None:
        close_envs()
        forget_worker(str(self.folder))
        team.forget_worker(str(self.folder))
        shutil.rmtree(self.folder, ignore_errors=True)

    def once(self, key, make: Callable[[], object]):
        if key not in self.cache:
            self.cache[key] = make()
        return self.cache[key]


def key_of(settings, **more) -> str:
    """What a calibration of these settings depends on: their identity (not the run-time flags)."""
    return json.dumps(identity(settings) | more, sort_keys=True, default=str)


def episode_cap(game: str, steps: int | None = None) -> int:
    """A real episode's cap: `--max_episode_steps` when given, else the game's (Pommerman's time-out)."""
    spec = game_spec(game)
    return steps or (spec.max_episode_steps if spec.pixels else GAME_STEPS)


def folder_of(settings, stage: str) -> str:
    return str(stage_dir(settings, stage).relative_to(Path(settings.data_dir)))


# ---------------------------------------------------------------------------------- 1. the rollouts

def rollout_settings(tag_argv: list[str]):
    return load_stage("random_rollouts").fill_game_defaults(resolve("random_rollouts", tag_argv))


def measure_rollouts(ws: Workspace, settings) -> Rollouts:
    """Collect rollouts into the workspace for about a second: seconds and bytes per frame, and the
    episodes' length. An episode cut short by the calibration's own cap counts as reaching the game's."""
    pixels = game_spec(settings.game).pixels
    collect = collect_rollout if pixels else collect_game
    folder = ws.folder / f"rollouts-{len(ws.cache)}"
    folder.mkdir()
    make_jobs = load_stage("random_rollouts").make_jobs

    def job(rollout_id: int, cap: int):
        one = dataclasses.replace(settings, max_episode_steps=cap, offset=rollout_id, num_rollouts=1)
        return make_jobs(one, folder)[0]

    def play(rollout_id: int, cap: int) -> tuple[float, int]:
        result = collect(job(rollout_id, cap))
        return result.seconds, result.steps
    cost = episode_cost(play, settings.max_episode_steps)
    # Whole episodes where they take under ~2 s; one cut at that cap counts as reaching the game's cap.
    cap = int(min(settings.max_episode_steps, max(100, 2 * CALIBRATION_SECONDS / max(cost.per_step, 1e-6))))
    results, start, rollout_id = [], time.perf_counter(), 5
    while len(results) < 2 or time.perf_counter() - start < CALIBRATION_SECONDS:
        results.append(collect(job(rollout_id, cap)))
        rollout_id += 1
    close_envs()  # an idle ViZDoom engine slows what this process times next several-fold
    views = 1 if pixels else AGENTS_PER_GAME
    frames = sum(views * (r.steps + 1) for r in results)
    lengths = [settings.max_episode_steps if r.steps >= cap and not r.terminated else r.steps for r in results]
    files = sorted(str(p) for p in folder.glob("rollout_*.npz"))
    # The rollouts' lengths drawn from the calibration's, so that batches pad as they will (seeded).
    expected = np.random.default_rng(settings.seed).choice(np.array(lengths, float), settings.num_rollouts)
    return Rollouts(expected, np.repeat(expected, views), cost, sum(r.bytes for r in results) / frames, False, files)


def rollouts_of(ws: Workspace, settings) -> Rollouts:
    """The rollout set these settings read: the files on disk when complete, else calibrated."""
    folder = stage_dir(settings, "random_rollouts")

    def make():
        measured = ws.once(("calibrated", key_of(settings)), lambda: measure_rollouts(ws, settings))
        if load_stage("random_rollouts").status(settings).complete:
            ids = rollout_ids(folder)
            views = 1 if game_spec(settings.game).pixels else AGENTS_PER_GAME
            files = np.array([frame_count(rollout_path(folder, i)) - 1 for i in ids], float)
            lengths = files.reshape(-1, views).max(1)  # a game's length: its longest view
            return dataclasses.replace(measured, lengths=lengths, view_lengths=files, on_disk=True,
                                       paths=[str(rollout_path(folder, i)) for i in ids])
        return measured
    return ws.once(("rollouts", str(folder)), make)


def estimate_rollouts(ws: Workspace, argv: list[str]) -> list[Estimate]:
    settings = rollout_settings(argv)
    data = rollouts_of(ws, settings)
    views = 1 if game_spec(settings.game).pixels else AGENTS_PER_GAME
    frames = float((data.view_lengths + 1).sum())
    workers = min(ws.cores, settings.num_rollouts)
    unit = "rollouts" if views == 1 else f"games ({views} rollouts each)"
    complete = load_stage("random_rollouts").status(settings).complete
    estimate = projected("random_rollouts", folder_of(settings, "random_rollouts"),
                         f"{settings.num_rollouts:,} {unit} x {data.lengths.mean():,.0f} steps = {frames:,.0f} frames",
                         1.0, *[data.cost.seconds(len(data.lengths), data.lengths.sum())] * 2,
                         workers, disk=int(frames * data.bytes_per_frame), memory=workers * resident_bytes(),
                         basis=f"{data.cost}; {data.bytes_per_frame:,.0f} bytes per frame", complete=complete,
                         counts={"rollouts": settings.num_rollouts})
    return [estimate]


# ------------------------------------------------------------------------------------ 2. the Vision

def estimate_vision(ws: Workspace, argv: list[str]) -> list[Estimate]:
    settings = resolve("vision", argv)
    data = rollouts_of(ws, rollout_settings(argv))
    lengths = data.view_lengths
    train = lengths[:settings.train_rollouts] if settings.train_rollouts else lengths
    if data.on_disk:
        stream = importlib.import_module("worldmodels.data.episodes").FrameStream(
            data.paths[:len(train)], settings.batch_size, settings.chunk_rollouts, settings.seed)
        batches = sum(stream.batches_per_epoch(epoch) for epoch in range(settings.epoch))
    else:
        chunks = [train[i:i + settings.chunk_rollouts] for i in range(0, len(train), settings.chunk_rollouts)]
        batches = settings.epoch * sum(math.ceil((c + 1).sum() / settings.batch_size) for c in chunks)
    rates = vision_rates(ws, settings, data.paths[0])
    per_batch, per_frame, per_read, latent_bytes, activations, vae, use_bf16, frame_bytes = rates
    # Reading the frames (decompressing the rollout files) competes with the training for the same cores.
    per_batch, per_frame = per_batch + settings.batch_size * per_read, per_frame + per_read
    chunk_frames = int(np.sort(lengths + 1)[::-1][:settings.chunk_rollouts].sum())
    held = 2 * chunk_frames * frame_bytes  # a chunk of frames and the next one, prefetched
    status = load_stage("vision").status(settings)
    folder = folder_of(settings, "vision")
    trained = [
        projected("vision", folder, f"{settings.epoch} epoch(s) x {len(train):,} rollouts: {batches:,} batches of "
                  f"{settings.batch_size}", per_batch, batches, batches,
                  disk=training_bytes(vae), memory=resident_bytes() + held + activations + training_bytes(vae),
                  basis=f"{per_batch:.3f} s per batch on {ws.cores} thread(s), its frames read"
                        + (" with bf16" if use_bf16 else ""), complete=status.complete, counts={"batches": batches}),
    ]
    total = float((lengths + 1).sum())
    trained.append(projected("vision: latents", folder, f"{total:,.0f} frames encoded",
                             per_frame, total, total, min(ws.cores, len(lengths)),
                             disk=int(total * latent_bytes), memory=ws.cores * resident_bytes(),
                             basis=f"{1e6 * per_frame:.0f} us per frame read, encoded and written on one core",
                             complete=status.complete,
                             counts={"frames": int(total)}))
    return trained


def vision_rates(ws: Workspace, settings, frames_path: str) -> tuple:
    """For the Vision of these settings (once per its identity): seconds per training batch on the
    stage's threads, seconds per frame encoded (a rollout a call) and written on one thread, seconds
    per frame read from a rollout file (decompressed) on one thread, the bytes per frame of its latent
    files, the activation bytes of a batch, the model, whether bf16 is used, and the bytes of a frame."""
    def make():
        frames = load_frames(frames_path)
        with threads(1):
            per_read = timed(lambda: load_frames(frames_path)) / len(frames)
        vae = build_vision(to_dict(settings)).to(memory_format=torch.channels_last)
        device = torch.device("cpu")
        use_bf16 = vae.autocast_bf16 and bf16_supported(device)
        optimizer = adam(vae.parameters(), settings.learning_rate)
        generator = torch.Generator().manual_seed(settings.seed)
        batch = frames[np.arange(settings.batch_size) % len(frames)]
        x = vae.frames_to_tensor(batch, device)
        train_step = load_stage("vision").train_step
        with threads(ws.cores):
            per_batch = timed(lambda: train_step(vae, optimizer, x, generator, settings.kl_tolerance, use_bf16))
            with count_saved(exclude=list(vae.parameters())) as saved:
                vae(x, generator)
        vae.to(memory_format=torch.contiguous_format).eval()  # as `encode_rollout` loads it
        with threads(1):  # the encoding runs in --cores workers of one thread, a rollout a call
            per_frame = timed(lambda: encode_frames(vae, frames)) / len(frames)
            mu, logvar = encode_frames(vae, frames)
            latent = ws.folder / "latent.npz"
            per_frame += timed(lambda: save_npz(latent, {"mu": mu, "logvar": logvar}, {})) / len(frames)
        latent_bytes = latent.stat().st_size / len(frames)
        return per_batch, per_frame, per_read, latent_bytes, saved.nbytes, vae, use_bf16, batch[0].nbytes
    return ws.once(("vision", key_of(settings)), make)


# ------------------------------------------------------------------------------------- 3. the Model

def model_described(argv: list[str]) -> dict:
    """The Model's settings as `model.py` records them (z_dim from the Vision's settings, action_dim
    from the game), without reading the Vision's files."""
    settings = resolve("model", argv)
    if settings.model_input == "frames":
        z_dim, action_dim = FRAME_SIZE, NUM_ACTIONS
    else:
        z_dim = settings.z_dim or resolve("vision", argv).z_dim
        action_dim = game_spec(settings.game).action_dim
    return to_dict(settings) | {"z_dim": z_dim, "action_dim": action_dim}


def chunk_plan(settings, lengths: np.ndarray) -> tuple[int, int, int]:
    """The training's (chunks, batch-steps) over every epoch, and the held-out evaluations' batch-steps:
    the batches `model.py` makes (its held-out split and seeded batch plan; held-out rollouts sorted
    by length), each training batch cut into --sequence_length chunks."""
    model = load_stage("model")
    train, held = model.split(list(range(len(lengths))), settings.validation_fraction, settings.seed)
    train_lengths = lengths[train].astype(int)
    held_out = np.sort(lengths[held].astype(int))
    evaluated = settings.epoch * int(sum(held_out[i:i + settings.batch_size].max()
                                         for i in range(0, len(held_out), settings.batch_size)))
    chunks = steps = 0
    for epoch in range(settings.epoch):
        rng = seeding.generator(settings.seed, seeding.MODEL_BATCHES, epoch)
        for batch in model.epoch_batches(train_lengths, settings.batch_size, settings.length_pool, rng):
            longest = int(train_lengths[batch].max())
            chunks += math.ceil(longest / settings.sequence_length)
            steps += longest
    return chunks, steps, evaluated


def model_rates(ws: Workspace, settings, described: dict) -> tuple[float, float, int, torch.nn.Module]:
    """Seconds per step of a full batch, trained and predicted (no gradient), the activation bytes of a
    --sequence_length chunk, and the model."""
    key = ("model", key_of(settings, z_dim=described["z_dim"], action_dim=described["action_dim"]))

    def make():
        torch.manual_seed(0)
        model = build_model(described)
        optimizer = adam(model.parameters(), settings.learning_rate)
        S, B = min(settings.sequence_length, CALIBRATION_STEPS), settings.batch_size
        rng = np.random.default_rng(0)
        z = torch.as_tensor(rng.standard_normal((S + 1, B, described["z_dim"]), np.float32))
        a = torch.as_tensor(rng.random((S, B, described["action_dim"]), np.float32))
        done, mask = torch.zeros(S, B, dtype=torch.bool), torch.ones(S, B, dtype=torch.bool)
        train_chunk = load_stage("model").train_chunk
        with threads(ws.cores):
            trained = timed(lambda: train_chunk(model, optimizer, z, a, done, mask, None, settings)) / S
            with torch.no_grad():
                predicted = timed(lambda: model(z[:-1], a)) / S
            with count_saved(exclude=list(model.parameters())) as saved:
                model(z[:-1], a)
        return trained, predicted, saved.nbytes * settings.sequence_length // S, model
    return ws.once(key, make)


def estimate_model(ws: Workspace, argv: list[str], step: str = "model") -> list[Estimate]:
    settings = resolve("model", argv)
    described = model_described(argv)
    data = rollouts_of(ws, rollout_settings(argv))
    lengths = data.view_lengths
    chunks, steps, evaluated = chunk_plan(settings, lengths)
    per_step, predicted, activations, model = model_rates(ws, settings, described)
    seconds = steps * per_step + evaluated * predicted
    frames = float((lengths + 1).sum())
    held = frames * 4 * (2 * described["z_dim"] + described["action_dim"] + 1)  # mu, logvar, actions, done
    complete = load_stage("model").status(settings).complete
    return [projected(step, folder_of(settings, "model"),
                      f"{settings.epoch} epoch(s) x {len(lengths):,} rollouts: {chunks:,} chunks of up to "
                      f"{settings.sequence_length} steps, batches of {settings.batch_size} "
                      f"({settings.model_type}, hidden {settings.hidden_dim})",
                      1.0, seconds, seconds, disk=training_bytes(model),
                      memory=int(resident_bytes() + held + activations + training_bytes(model)),
                      basis=f"{1e3 * per_step:.1f} ms per step of a batch on {ws.cores} thread(s), "
                            f"{1e3 * predicted:.1f} ms held out",
                      complete=complete, counts={"chunks": chunks, "batch_steps": steps})]


# -------------------------------------------------------------------------------- 4. the Controller

def agent_files(ws: Workspace, argv: list[str]) -> tuple[str, str, dict]:
    """A Vision and a Model of the tag's sizes (fresh weights) in the workspace, for real episodes."""
    def make():
        described = model_described(argv)
        folder = ws.folder / f"agent-{len(ws.cache)}"
        folder.mkdir()
        vision_settings = to_dict(resolve("vision", argv))
        torch.manual_seed(0)
        save_vision(folder / VISION_FILE, build_vision(vision_settings), vision_settings)
        save_npz(folder / MODEL_FILE, module_arrays(build_model(described)), described)
        return str(folder / VISION_FILE), str(folder / MODEL_FILE), described
    return ws.once(("agent", tuple(argv)), make)


def episode_rate(ws: Workspace, argv: list[str], settings) -> EpisodeCost:
    """What a real episode (environment, Vision, Model, controller) costs on one core, played in a
    lockstep batch as the stages play them; Pommerman's: a game of the pair against SimpleAgents."""
    def make():
        vision_path, model_path, described = agent_files(ws, argv)
        spec = game_spec(settings.game)
        if spec.pixels:
            shape = controller_shape(settings.game, settings.weights_type, settings.controller_inputs,
                                     described["z_dim"], described["hidden_dim"], described["action_dim"])
            params = seeding.generator(settings.seed, seeding.CONTROLLER_X0).standard_normal(shape.parameters)

            def play(index: int, cap: int) -> tuple[float, int]:  # a lockstep batch, as the stages play
                results = run_episodes([EpisodeJob(vision_path, model_path, shape, params.astype(np.float32),
                                                   index * LOCKSTEP + k, cap) for k in range(LOCKSTEP)])
                return sum(r.seconds for r in results) / LOCKSTEP, round(np.mean([r.steps for r in results]))
        else:
            shape = team.team_shape(settings.weights_type, settings.controller_inputs, described["z_dim"],
                                    described["hidden_dim"])
            pair = seeding.generator(settings.seed, seeding.PAIR_X0, 0).standard_normal((2, shape.parameters))

            def play(index: int, cap: int) -> tuple[float, int]:
                setup = team.trial_setup(settings.seed, seeding.PAIR_TRIALS, 0, index)
                result = team.run_team_game(team.TeamJob(vision_path, model_path, shape, pair.astype(np.float32),
                                                         setup, "simple", None, cap, GAME_STEPS))
                return result.seconds, result.steps
        cost = episode_cost(play, episode_cap(settings.game))
        forget_worker(str(ws.folder))  # an idle ViZDoom engine slows what this process times next
        return cost
    key = (key_of(settings), key_of(resolve("vision", argv)), key_of(resolve("model", argv)))
    return ws.once(("episode", key), make)


def dream_rate(ws: Workspace, argv: list[str], settings, described: dict) -> float:
    """Seconds per episode-step of the whole population dreaming together (lambda x trials episodes)."""
    torch.manual_seed(0)
    model = build_model(described).eval()
    shape = controller_shape(settings.game, settings.weights_type, settings.controller_inputs, described["z_dim"],
                             described["hidden_dim"], described["action_dim"])
    episodes = settings.lambda_ * settings.trials
    rng = seeding.generator(settings.seed, seeding.CONTROLLER_X0)
    params = rng.standard_normal((episodes, shape.parameters)).astype(np.float32)
    z0 = rng.standard_normal((episodes, described["z_dim"])).astype(np.float32)
    steps = max(1, min(DREAM_STEPS, settings.dream_max_len // 2))

    def generation(length: int) -> Callable[[], None]:  # the done head never ends a calibration's dream
        def call():
            rngs = [np.random.default_rng(i) for i in range(episodes)]
            dream_returns(model, shape, params, z0, length, settings.temperature, math.inf, rngs)
        return call
    with threads(ws.cores):  # a step's cost apart from the generation's start (its zeroed state)
        short, long = (timed(generation(n), least=2) for n in (steps, 2 * steps))
    per_steps = long - short if long > short else long / 2  # (noise can hide the difference)
    return per_steps / steps / episodes


def generation_caps(settings, generations: int, limit: int) -> np.ndarray:
    """The most steps an episode of each generation can last: `limit`, or under a curriculum its cap,
    which starts at its first value and grows by at most its step a generation (thesis 3.1.4.2)."""
    if settings.curriculum is None:
        return np.full(generations, float(limit))
    start, step = settings.curriculum
    return np.minimum(float(limit), start + step * np.arange(generations, dtype=float))


def estimate_controller(ws: Workspace, argv: list[str]) -> list[Estimate]:
    settings = resolve("controller", argv)
    described = model_described(argv)
    random_length = float(rollouts_of(ws, rollout_settings(argv)).lengths.mean())
    real_cap = episode_cap(settings.game, settings.max_episode_steps)
    limit = settings.dream_max_len if settings.in_dream else real_cap
    open_ended = settings.generations is None
    generations = 1 if open_ended else settings.generations
    # An open-ended run (until a target reward) is said as the cost of one generation at the full length.
    caps = np.array([float(limit)]) if open_ended else generation_caps(settings, generations, limit)
    high, low = float(caps.sum()), float(np.minimum(caps, random_length).sum())
    said = (f"each generation (it runs until a mean reward of {settings.target_cumulative_reward:g})" if open_ended
            else f"{generations} generations")
    population = settings.lambda_ * settings.trials
    complete = load_stage("controller").status(settings).complete
    folder = folder_of(settings, "controller")
    real = episode_rate(ws, argv, settings)
    real_length = min(random_length, real_cap)
    evals = (generations // settings.eval_interval if settings.eval_interval and not open_ended else 0) * \
        settings.eval_rollouts
    eval_workers = lockstep_workers(settings.game, ws.cores, settings.eval_rollouts)
    estimates = []
    if settings.in_dream:
        per = dream_rate(ws, argv, settings, described)
        state_bytes = sum(t.nbytes for t in build_model(described).initial_state(population))
        estimates.append(projected(
            "controller", folder, f"{said} x {settings.lambda_} x {settings.trials} dreamed episodes of up to "
            f"{caps.max():,.0f} steps", per, population * low, population * high,
            disk=0, memory=resident_bytes() + 2 * state_bytes,
            basis=f"{1e6 * per:.0f} us per dreamed episode-step, batch of {population} on {ws.cores} thread(s)",
            complete=complete, counts={"generations": generations, "episodes": generations * population},
            open_ended=open_ended))
        policies = len(importlib.import_module("worldmodels.dream_check").policy_names(settings.game))
        fixed = settings.dream_check * policies  # the dream check's episodes, one task each
        checks = evals + fixed
        check_low, check_high = (real.seconds(evals, evals * n) / eval_workers
                                 + real.seconds(fixed, fixed * n) / max(1, min(ws.cores, fixed))
                                 for n in (real_length, real_cap))
        what = f"{checks:,} episodes of {real_length:,.0f} to {real_cap:,} steps"
    else:
        checks = generations * population + evals
        workers = lockstep_workers(settings.game, ws.cores, population)
        check_low, check_high = (real.seconds(generations * population, population * n) / workers
                                 + real.seconds(evals, evals * m) / eval_workers
                                 for n, m in ((low, real_length), (high, real_cap)))
        what = (f"{said} x {settings.lambda_} x {settings.trials} episodes of up to {caps.max():,.0f} steps"
                + (f", and {evals:,} test episodes" if evals else ""))
    if checks:
        estimates.append(projected(
            "controller: real episodes" if settings.in_dream else "controller", folder, what,
            1.0, check_low, check_high,
            disk=0, memory=ws.cores * resident_bytes(), basis=str(real),
            complete=complete, counts={"episodes": checks},
            open_ended=open_ended and not settings.in_dream))
    return estimates


# ---------------------------------------------------------------------------------------- 5. the test

def estimate_test(ws: Workspace, argv: list[str]) -> list[Estimate]:
    settings = resolve("test", argv)
    spec = game_spec(settings.game)
    cap = episode_cap(settings.game, settings.max_episode_steps)
    random_length = min(float(rollouts_of(ws, rollout_settings(argv)).lengths.mean()), cap)
    real = episode_rate(ws, argv, resolve("controller", argv))
    module = load_stage("test")
    runs = [(settings, "trained agent", (random_length, cap)), (dataclasses.replace(settings, random_agent=True),
                                                                 "random agent", (random_length, random_length))]
    if not spec.pixels:
        runs = runs[:1]  # the pair's test plays its games against SimpleAgents once
    estimates = []
    for run, label, (short, long) in runs:
        complete = module.status(run).complete
        estimates.append(projected(
            f"test: {label}", folder_of(settings, "test"), f"{settings.rollouts} episodes of {short:,.0f} to "
            f"{long:,.0f} steps", 1.0, real.seconds(settings.rollouts, settings.rollouts * short),
            real.seconds(settings.rollouts, settings.rollouts * long),
            lockstep_workers(settings.game, ws.cores, settings.rollouts), disk=0,
            memory=ws.cores * resident_bytes(), basis=str(real), complete=complete,
            counts={"episodes": settings.rollouts}))
    return estimates


# ------------------------------------------------------------------------------------ the evaluations

def estimate_evaluation(ws: Workspace, tag: str, name: str, step_flags: list[str], flags: list[str]) -> list[Estimate]:
    """An evaluation's own work: fresh random games, then the Models' predictions or the Visions'
    reconstructions of every frame; the other tags' stages it reads are estimated as their own steps."""
    module = importlib.import_module(f"worldmodels.{name}")
    taken, _ = flags_taken(module.FLAGS, flags)
    argv = ["--tag", tag, *step_flags, *taken]
    own = ["--tag", tag, *flags]
    folder = f"{resolve('random_rollouts', own).game}/{tags.folder_name(tag)}/test"
    if module.is_complete(argv):
        return [Estimate(name, folder, "complete", 0.0, 0.0, 0.0, 0, 0, "", complete=True)]
    data = rollouts_of(ws, rollout_settings(own))
    games = int(getattr(module.resolve_settings(argv), "rollouts", 0)) if hasattr(module, "resolve_settings") \
        else int(module.parse(argv)[0].games)
    frames = games * AGENTS_PER_GAME * (data.lengths.mean() + 1)
    play = data.cost.seconds(games, games * data.lengths.mean())
    if name == "dnc_vs_lstm":
        per_step = 0.0
        for other in [t for t in (tag, module.twin_tag(tag)) if t]:
            other_argv = ["--tag", other, *flags]
            settings = resolve("model", other_argv)
            per_step += model_rates(ws, settings, model_described(other_argv))[1] / settings.batch_size
        work, basis = f"{games} fresh games, {frames:,.0f} frames predicted by both Models", "the Models' forward steps"
    else:
        compared = [resolve("vision", ["--tag", t, *flags]) for t in [tag, *module.parse(argv)[0].compare]]
        per_step, frames_in = 0.0, load_frames(data.paths[0])[:256]
        for vision_settings in compared:
            vae = build_vision(to_dict(vision_settings))
            with threads(1):
                per_step += 2 * timed(lambda v=vae, f=frames_in: encode_frames(v, f)) / len(frames_in)  # and decode
        work, basis = f"{games} fresh games, {frames:,.0f} frames reconstructed", "the Visions' encoding"
    seconds = play + per_step * frames
    return [Estimate(name, folder, work, seconds, seconds, seconds, 0, resident_bytes(),
                     f"random games: {data.cost}; then {basis}")]


# ------------------------------------------------------------------------------------ the pipeline

ESTIMATORS = {"random_rollouts": estimate_rollouts, "vision": estimate_vision, "model": estimate_model,
              "controller": estimate_controller, "test": estimate_test}


def estimate_stage(ws: Workspace, tag: str, stage: str, flags: list[str]) -> list[Estimate]:
    return ESTIMATORS[stage](ws, ["--tag", tag, *flags])


def estimate_pipeline(tag: str, flags: list[str], workspace: Workspace | None = None) -> list[Estimate]:
    """Every step of `tag`'s pipeline (and the other tags' stages its evaluations read), once per
    output folder, in the order the runner takes them. A `workspace` given is kept open (its
    calibrations serve the next tags too); else one is made and removed."""
    ws = workspace or Workspace(resolve("random_rollouts", ["--tag", tag, *flags]).cores)
    seen: set[tuple[str, str]] = set()
    out: list[Estimate] = []

    def add(rows: list[Estimate]) -> None:
        for row in rows:
            if (row.step, row.folder) not in seen:
                seen.add((row.step, row.folder))
                out.append(row)
    try:
        for name, *step_flags in tags.pipeline(tag):
            if name in STAGES:
                add(estimate_stage(ws, tag, name, flags))
                continue
            module = importlib.import_module(f"worldmodels.{name}")
            taken, _ = flags_taken(module.FLAGS, flags)
            for other, stage in module.needs(["--tag", tag, *step_flags, *taken]):
                upstream = [n for n, *_ in tags.pipeline(other) if n in STAGES]
                for before in upstream[:upstream.index(stage) + 1]:
                    add(estimate_stage(ws, other, before, flags))
            add(estimate_evaluation(ws, tag, name, step_flags, flags))
    finally:
        if workspace is None:
            ws.close()
    return out


def format_table(tag: str, rows: list[Estimate], cores: int) -> str:
    """The estimate as a table, then the total (an open-ended controller's generations are said apart)."""
    own = tags.folder_name(tag)
    lines = [f"estimate for {tag} on {cores} core(s) (each rate timed here just now; a range where the episodes' "
             "lengths depend on training, from random episodes' to the cap's):",
             f"{'step':42} {'time':>15} {'disk':>9} {'memory':>9}  work; basis"]
    for row in rows:
        experiment = row.folder.split("/")[1] if row.folder.count("/") >= 2 else row.folder
        step = row.step if experiment == own else f"{row.step} ({experiment})"
        lines.append(f"{step:42} {span(row):>15} {mb(row.disk):>9} {mb(row.memory):>9}  {row.work}; {row.basis}")
    bounded = [r for r in rows if not r.open_ended]
    total, low, high = (sum(getattr(r, k) for r in bounded) for k in ("seconds", "low", "high"))
    peak = max((r.memory for r in rows), default=0)
    lines.append(f"{'total':42} {duration(total):>15} {mb(sum(r.disk for r in rows)):>9} {mb(peak):>9}  "
                 f"(range {duration(low)} to {duration(high)})")
    for row in rows:
        if row.open_ended:
            lines.append(f"{'':42} plus {span(row)} for each generation of the {row.step} until its target")
    return "\n".join(lines)


def span(row: Estimate) -> str:
    """A row's time: done, a figure, or a range where it is wider than 5%."""
    if row.complete:
        return "done"
    if row.high - row.low <= 0.05 * row.high + 1:
        return duration(row.seconds)
    return f"{duration(row.low)}-{duration(row.high)}"


def print_estimate(tag: str, flags: list[str]) -> list[Estimate]:
    cores = resolve_cores(resolve("random_rollouts", ["--tag", tag, *flags]).cores)
    rows = estimate_pipeline(tag, flags)
    print(format_table(tag, rows, cores))
    return rows


def stage_line(tag: str, stage: str, flags: list[str]) -> str:
    """One line for the start of a stage's run: its projected time, disk and memory."""
    ws = Workspace(resolve(stage, ["--tag", tag, *flags]).cores)
    try:
        rows = estimate_stage(ws, tag, stage, flags)
    finally:
        ws.close()
    left = [r for r in rows if not r.complete]
    whole = Estimate(stage, "", "", sum(r.seconds for r in left), sum(r.low for r in left),
                     sum(r.high for r in left), 0, 0, "")
    each = " per generation" if any(r.open_ended for r in left) else ""
    return (f"[{stage}] estimate: {span(whole)}{each} on {ws.cores} core(s), {mb(sum(r.disk for r in left))} on disk, "
            f"{mb(max((r.memory for r in left), default=0))} of memory ({'; '.join(r.work for r in left)})")


def enabled() -> bool:
    """Whether the runner prints a stage's estimate before it starts (WORLDMODELS_ESTIMATE=0: no)."""
    return os.environ.get("WORLDMODELS_ESTIMATE", "1") != "0"
