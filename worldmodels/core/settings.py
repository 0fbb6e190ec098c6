"""The settings of the five stages: their fields, their flags and the checks of their values.

Each stage has a dataclass of settings; every field carries its help text and its source in the
thesis (or "ours" where the thesis is silent), so `--help` documents each flag with its default and
where it comes from. Values resolve as defaults < tag preset (`--tag`) < explicit flags
(`worldmodels.core.cli.resolve`, which reads the tag files through `worldmodels.core.tags`; both
read these dataclasses). The dataclasses live here rather than in the scripts because later stages
rebuild and check the settings of earlier ones from their artefacts.

Flag names are the thesis author's (thesis 3.1), so the thesis's command lines keep working.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import operator
import os
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from worldmodels.core.errors import UserError

STAGES = ("random_rollouts", "vision", "model", "controller", "test")


def setting(default, help: str, source: str = "ours", *, identity: bool = True, extent: bool = False,
            choices: tuple | None = None, minimum: float | None = None, maximum: float | None = None,
            above: float | None = None, below: float | None = None, name: bool = False):
    """A settings field.

    `identity=False` marks run-time settings (cores, GPU, paths, ...) that do not change what a stage
    computes, so a rerun that differs only in them still resumes. `extent=True` marks how far a stage
    goes (epochs, episodes): a rerun with another value resumes or continues, but the stage's outputs
    are complete only for the value they were made with (`worldmodels.core.records`). The valid range
    is `minimum <= value <= maximum` and `above < value < below` (each bound optional); a number
    must also be finite. `name=True` marks a folder name under the data folder (`check_name`).
    """
    return field(default=default, metadata=dict(help=help, source=source, identity=identity, extent=extent,
                                                choices=choices, minimum=minimum, maximum=maximum,
                                                above=above, below=below, name=name))


@dataclass
class CommonSettings:
    """Flags every stage takes (README, "The five stages")."""

    tag: str | None = setting(None, "apply a named experiment preset (python -m worldmodels.tags lists "
                              "them), or a tag file of your own (PATH.toml); explicit flags override it",
                              identity=False)
    data_dir: str = setting("data", "root of all artefacts", "thesis 3.1 (--data_dir)", identity=False)
    game: str = setting("DoomTakeCover", "CarRacing, DoomTakeCover or PommeTeamCompetition (thesis "
                        "spellings such as CarRacing-v0 are accepted)", "thesis 2.5")
    experiment_name: str | None = setting(None, "this run's folder under DATA_DIR/GAME/ (default: the tag "
                                          "with '/' as '-', or 'default')", "thesis 3.1", identity=False,
                                          name=True)
    rollouts_from: str | None = setting(None, "read the random rollouts from this experiment's folder",
                                        "thesis 4.2.2.1", identity=False, name=True)
    vision_from: str | None = setting(None, "read the Vision from this experiment's folder",
                                      "thesis 4.2.2.2", identity=False, name=True)
    model_from: str | None = setting(None, "read the Model from this experiment's folder", identity=False,
                                    name=True)
    seed: int = setting(0, "all randomness derives from this seed", minimum=0)
    cores: int = setting(0, "local worker processes (0 = all cores)", "thesis 3.1.1 (--cores)",
                         identity=False, minimum=0)
    gpu: bool = setting(False, "use CUDA when available", "thesis 3.1 (--gpu)", identity=False)
    snapshot_interval: int = setting(10, "how often to snapshot (iterations, epochs or generations, "
                                     "by stage)", "thesis 3.1.4", identity=False, minimum=1)
    no_resume: bool = setting(False, "start this stage over: delete its folder's previous outputs",
                              "thesis 3.1.4 (--no_resume)", identity=False)
    resume_from: str | None = setting(None, "resume from this snapshot file instead of the latest one (it is "
                                      "only read: snapshots are written in the stage's own folder)",
                                      "thesis 3.1.4", identity=False)


@dataclass
class RolloutSettings(CommonSettings):
    """Stage 1, random rollouts (thesis 3.1.1, Algorithm 1)."""

    num_rollouts: int = setting(10_000, "number of rollouts (episodes) to collect", "thesis 3.1.1",
                                identity=False, minimum=1)
    offset: int = setting(0, "first rollout id, for collecting on several machines", "thesis 3.1.1 "
                          "(--offset)", identity=False, minimum=0)
    frame_resize: int = setting(64, "frames are resized to FRAME_RESIZE x FRAME_RESIZE x 3",
                                "thesis 3.1.2", minimum=8, maximum=1024)
    max_episode_steps: int | None = setting(None, "cap on an episode's steps (default: the game's own, "
                                            "CarRacing 1,000, Take Cover 2,100)", minimum=1)
    repeat_probability: float = setting(0.9, "probability of repeating the previous action",
                                        "thesis 3.1.1, Algorithm 1", minimum=0.0,
                                        maximum=1.0)
    force_actions: bool | None = setting(None, "never draw the all-zero action (default: the game's, "
                                         "true for CarRacing)", "thesis 3.1.1, 4.1.1.1")
    balance_no_actions: bool | None = setting(None, "count all-0 and all-1 as one action, so 'no action' "
                                              "is as likely as each other (default: the game's, true "
                                              "for Take Cover)", "thesis 3.1.1, 4.2.1.1")
    record: int = setting(0, "write the first N rollouts as GIFs to random_rollouts/samples/",
                          "thesis 5.1.1", identity=False, minimum=0)


@dataclass
class VisionSettings(CommonSettings):
    """Stage 2, Vision (thesis 3.1.2, Tables 4.1, 4.4, 4.8, 4.9)."""

    vision_type: str = setting("cvae", "cvae (the World Models ConvVAE), vae or ae (dense, for "
                               "Pommerman state frames)", "thesis 3.1.2, 4.3.1.2",
                               choices=("cvae", "vae", "ae"))
    z_dim: int = setting(32, "size of the latent z", "Tables 4.1, 4.4, 4.8", minimum=1)
    epoch: int = setting(1, "training epochs over all frames (more epochs later continue the training)",
                         "Tables 4.1, 4.4", identity=False, extent=True,
                         minimum=1)
    batch_size: int = setting(100, "frames per mini-batch", "Tables 4.1, 4.4", minimum=1)
    train_rollouts: int | None = setting(None, "train on the frames of the first N rollouts only (default: "
                                         "all); every rollout is still encoded for the Model", "ours",
                                         minimum=1)
    learning_rate: float = setting(1e-3, "Adam learning rate", "Tables 4.1, 4.4", above=0.0)
    kl_tolerance: float = setting(0.5, "KL floor per latent dimension ('free bits')",
                                  "Ha and Schmidhuber (2018)", minimum=0.0)
    hidden_dims: tuple[int, ...] = setting((512,), "hidden layer sizes of the dense VAE/AE",
                                           "Tables 4.8, 4.9", minimum=1)
    chunk_rollouts: int = setting(200, "rollouts held in memory at a time; frames are shuffled across "
                                  "the rollouts of a chunk", "thesis 4.1.1.2 (batches of 200 rollouts)",
                                  minimum=1)


@dataclass
class ModelSettings(CommonSettings):
    """Stage 3, the MDN-RNN (thesis 3.1.3, Tables 4.2, 4.5, 4.7, 4.10, 4.11, 4.13)."""

    model_type: str = setting("lstm", "recurrent layer: lstm or dnc", "thesis 3.2.3",
                              choices=("lstm", "dnc"))
    z_dim: int | None = setting(None, "size of z (default: the Vision's); must match the latents",
                                "Tables 4.1, 4.4", minimum=1)
    hidden_dim: int = setting(256, "LSTM hidden units (the DNC's controller LSTM too)",
                              "Tables 4.2, 4.5, 4.7", minimum=1)
    mixtures: int = setting(5, "Gaussian mixtures", "Tables 4.2, 4.5", minimum=1)
    mixture_layout: str = setting("per_dimension", "per_dimension: a coefficient per mixture and "
                                  "dimension (Figure 3.3 b); per_mixture: one per mixture (3.3 a)",
                                  "thesis 3.1.3", choices=("per_dimension", "per_mixture"))
    epoch: int = setting(20, "training epochs over all rollouts (more epochs later continue the training)",
                         "Tables 4.2, 4.5", identity=False, extent=True,
                         minimum=1)
    sequence_length: int = setting(128, "truncated-BPTT length", "Tables 4.2, 4.5", minimum=1)
    batch_size: int = setting(16, "rollouts per mini-batch (1 reproduces the thesis)", "ours; thesis "
                              "3.2.2 trained with 1", minimum=1)
    length_pool: int = setting(0, "batch rollouts of similar length: sort each shuffled pool of "
                               "LENGTH_POOL x batch_size rollouts by length before cutting it into batches "
                               "(0 = plain shuffled batches); less padding, the same rollouts per epoch",
                               "ours (bucketing, as in sequence-to-sequence training)", minimum=0)
    learning_rate: float = setting(1e-3, "Adam learning rate", "Tables 4.2, 4.5, 4.7", above=0.0)
    gradient_clip: float = setting(0.0, "clip the gradient norm at this value (0 = off)",
                                   "thesis 3.1.3 (--gradient_clip)", minimum=0.0)
    predict_done: bool = setting(False, "also predict 'done' (sigmoid cross-entropy)",
                                 "thesis 3.1.3, Table 4.5")
    done_pos_weight: float = setting(10.0, "weight of the positive class in the done loss",
                                     "Ha and Schmidhuber (2018)", above=0.0)
    sample_temperature: float = setting(1.0, "temperature of the dream GIFs' sampling",
                                        "thesis 4.1.1.4 (tau)", above=0.0)
    model_input: str = setting("latents", "latents (z from Vision) or frames (raw Pommerman states, "
                               "no Vision)", "thesis 4.3.1.3", choices=("latents", "frames"))
    model_output: str = setting("mdn", "mdn (a Gaussian mixture) or mse (the next frame directly)",
                                "thesis 4.3.1.3", choices=("mdn", "mse"))
    validation_fraction: float = setting(0.05, "share of rollouts held out to report NLL each epoch",
                                         minimum=0.0, below=1.0)
    memory_slots: int = setting(256, "DNC memory slots N", "Table 4.7", minimum=1)
    memory_width: int = setting(64, "DNC memory width W", "Table 4.7", minimum=1)
    read_heads: int = setting(4, "DNC read heads R", "Table 4.7", minimum=1)
    sparse_k: int = setting(0, "sparse link matrix with K entries per row (0 = dense)",
                            "Graves et al. (2016); thesis 3.2.2", minimum=0)
    memory_checkpoint: int = setting(0, "keep the DNC memory for backward every S steps only and "
                                     "rebuild the rest (0 = keep all; same gradients, less memory)",
                                     identity=False, minimum=0)


@dataclass
class ControllerSettings(CommonSettings):
    """Stage 4, the controller trained with CMA-ES (thesis 3.1.4, Tables 4.3, 4.6, 4.12)."""

    lambda_: int = setting(64, "CMA-ES population size", "Tables 4.3, 4.6", minimum=2)
    mu: float = setting(0.25, "parents recombined: a share of the population in (0, 1), or a count in "
                        "[1, lambda_]", "Tables 4.3, 4.6", above=0.0)
    sigma_init: float = setting(1.0, "initial CMA-ES step size (parameters start at N(0, I))",
                                "thesis 3.1.4", above=0.0)
    diagonal: bool | None = setting(None, "diagonal (sep-)CMA-ES (default: for more than 2,000 "
                                    "parameters)")
    trials: int = setting(16, "episodes per candidate", "Tables 4.3, 4.6", minimum=1)
    generations: int | None = setting(None, "stop after this many generations (default: run until "
                                      "the target)", "thesis 5.1.1, 5.2.1", minimum=1)
    target_cumulative_reward: float | None = setting(None, "stop when the mean fitness reaches this",
                                                     "Tables 4.3, 4.6")
    temperature: float = setting(1.0, "MDN temperature tau", "Tables 4.3, 4.6", above=0.0)
    weights_type: int = setting(1, "1: tanh(W [z, h] + b) per action; 2: one tanh(W [z, h, c]) split "
                                "into equal ranges", "thesis 3.3.2", choices=(1, 2))
    controller_inputs: str | None = setting(None, "what the controller reads, e.g. 'z,h' or 's,h,c' "
                                            "(default: z,h for weights_type 1, z,h,c for 2)",
                                            "thesis 3.3.2, Table 4.12")
    in_dream: bool = setting(False, "train inside the Model's dream instead of the real environment",
                             "thesis 3.1.4")
    dream_max_len: int = setting(2100, "cap on a dream episode's steps", "Table 4.6", minimum=1)
    initial_z_noise: float = setting(0.0, "std of Gaussian noise added to the dream's first z",
                                     "Table 4.6", minimum=0.0)
    done_threshold: float = setting(0.5, "a dream episode ends when the done head exceeds this",
                                    "Table 4.6", minimum=0.0, maximum=1.0)
    dream_check: int = setting(16, "before training in the dream, play fixed policies for N episodes each in "
                               "the dream and the real game and compare (0 = skip; worldmodels/dream_check.py)",
                               "ours (docs/stages.md, \"The dream check\")", identity=False, minimum=0)
    curriculum: tuple[int, int] | None = setting(None, "START,STEP: cap episodes at START steps and add "
                                                 "STEP whenever the best mean fitness improves",
                                                 "thesis 3.1.4.2", minimum=0)
    max_episode_steps: int | None = setting(None, "cap on a real episode's steps (default: the game's)",
                                            minimum=1)
    eval_interval: int = setting(0, "every N generations test the mean in the real environment "
                                 "(0 = never)", "thesis 4.2.1.5", identity=False, minimum=0)
    eval_rollouts: int = setting(100, "episodes of each such test", "thesis 4.2.1.5", identity=False,
                                 minimum=1)
    opponent: str = setting("self-play", "Pommerman opponents: self-play (a frozen copy) or simple "
                            "(SimpleAgents)", "thesis 3.1.4.3", choices=("self-play", "simple"))
    pair_fitness: str = setting("wins", "Pommerman pair's fitness: wins (over the trials), or wins+survival "
                                "(equal wins ordered by how long the members stayed alive)", "Table 4.12",
                                choices=("wins", "wins+survival"))
    self_play_interval: int = setting(10, "refresh the frozen self-play copy every N generations",
                                      "Table 4.12", minimum=1)
    straggler_timeout: float | None = setting(None, "give an evaluation still running at the tail of a "
                                              "generation after this many seconds a second copy (default: "
                                              "3x the median evaluation, at least 10 s; 0 = never)",
                                              "ours (thesis 3.1.4.1's cluster)", identity=False, minimum=0.0)
    cluster: str | None = setting(None, "evaluate on a Dask cluster: tcp://HOST:PORT, or local:N to "
                                  "start one", "thesis 3.1.4.1 (replaces --cluster_mode)", identity=False)


@dataclass
class TestSettings(CommonSettings):
    """Stage 5, testing in the real environment (thesis 3.1.5)."""

    __test__ = False  # not a pytest test class

    rollouts: int = setting(100, "episodes to run", "thesis 3.1.5, 4.1.1.5", identity=False, extent=True,
                             minimum=1)
    record: int = setting(0, "write the first N episodes as GIFs to test/samples/", "thesis 3.1.5",
                          identity=False, minimum=0)
    random_agent: bool = setting(False, "test the random-agent baseline: controller weights from "
                                 "N(0, 1) with the trained Vision and Model", "thesis 4.1.1.5", identity=False)
    max_episode_steps: int | None = setting(None, "cap on an episode's steps (default: the game's)",
                                            minimum=1)


SETTINGS = {
    "random_rollouts": RolloutSettings,
    "vision": VisionSettings,
    "model": ModelSettings,
    "controller": ControllerSettings,
    "test": TestSettings,
}


# --------------------------------------------------------------------------------------------------
# Types of fields, for the command line and for tag files.

@functools.cache
def field_types(cls) -> dict[str, Any]:
    """The resolved type annotation of every field of a settings dataclass (once per class: resolving
    them is most of what reading a tag costs)."""
    return typing.get_type_hints(cls)


def _split_optional(annotation) -> tuple[Any, bool]:
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        members = [arg for arg in typing.get_args(annotation) if arg is not type(None)]
        if len(members) == 1:
            return members[0], True
    return annotation, False


def coerce(annotation, value, where: str):
    """Check a value from a tag file (TOML) against a field's type; return it in canonical form."""
    base, optional = _split_optional(annotation)
    if value is None and optional:
        return None
    if base is bool:
        if isinstance(value, bool):
            return value
    elif base is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif base is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif base is str:
        if isinstance(value, str):
            return value
    elif typing.get_origin(base) is tuple:
        items = typing.get_args(base)
        if isinstance(value, list | tuple) and all(isinstance(v, int) and not isinstance(v, bool)
                                                   for v in value):
            if items[-1] is Ellipsis or len(items) == len(value):
                return tuple(value)
    raise UserError(f"{where}: expected {_type_name(annotation)}, got {value!r}")


def _type_name(annotation) -> str:
    base, optional = _split_optional(annotation)
    if typing.get_origin(base) is tuple:
        items = typing.get_args(base)
        name = "a list of integers" if items[-1] is Ellipsis else f"a list of {len(items)} integers"
    else:
        name = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}[base]
    return name + (" (or none)" if optional else "")


def _command_line_type(annotation):
    """A converter for argparse: 'none' means None for optional fields, lists are comma-separated."""
    base, optional = _split_optional(annotation)

    def convert(text: str):
        if optional and text.lower() == "none":
            return None
        try:
            if typing.get_origin(base) is tuple:
                items = typing.get_args(base)
                values = tuple(int(part) for part in text.split(","))
                if items[-1] is not Ellipsis and len(values) != len(items):
                    raise ValueError
                return values
            return base(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {_type_name(annotation)}, got {text!r}") from None

    convert.__name__ = _type_name(annotation)
    return convert


# --------------------------------------------------------------------------------------------------
# From a command line to settings.

def build_parser(cls, description: str) -> argparse.ArgumentParser:
    """An argparse parser with one flag per field; defaults are suppressed so that only the flags the
    user typed reach the namespace (they must override the tag preset)."""
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     argument_default=argparse.SUPPRESS)
    annotations = field_types(cls)
    for f in dataclasses.fields(cls):
        meta = f.metadata
        default = f.default
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        bounds = [f"{sign} {meta[key]}" for key, sign, _ in _BOUNDS if meta[key] is not None]
        help_text = f"{meta['help']} (default: {shown}; {meta['source']}" + \
            (f"; valid: {', '.join(bounds)}" if bounds else "") + ")"
        flag = f"--{f.name}"
        annotation = annotations[f.name]
        base, _ = _split_optional(annotation)
        if base is bool and f.name.startswith("no_"):
            parser.add_argument(flag, action="store_true", help=help_text)
        elif base is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, help=help_text)
        else:
            metavar = f.name.upper() if f.name != "curriculum" else "START,STEP"
            # Choices are checked by `validate`, so that tag values get the same message.
            parser.add_argument(flag, type=_command_line_type(annotation), help=help_text,
                                metavar=metavar)
    return parser


NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+=-]*$")
CLUSTER = re.compile(r"^(tcp|tls|ws|wss|inproc|ucx)://[^\s/]+$|^local:(\d+)$")


_BOUNDS = (("minimum", ">=", operator.ge), ("maximum", "<=", operator.le), ("above", ">", operator.gt),
           ("below", "<", operator.lt))


def check_name(value: str, where: str) -> str:
    """A folder name under the data folder: a tag's `a/b` spelling becomes `a-b`; anything that could
    leave the folder (`..`, an absolute path, a hidden name) is refused."""
    plain = value.replace("/", "-") if not value.startswith("/") and ".." not in value else value
    if not NAME.match(plain) or plain in (".", ".."):
        raise UserError(f"{where}: {value!r} is not a plain folder name (letters, digits, '_', '-', '.', "
                        "not starting with '.'; it must stay inside --data_dir)")
    return plain


def check_value(f: dataclasses.Field, value, where: str) -> None:
    """Check one value against its field's choices and range; a violation is a UserError naming `where`
    (the flag, or the tag file and key)."""
    meta = f.metadata
    if value is None:
        return
    if meta["choices"] is not None and value not in meta["choices"]:
        raise UserError(f"{where}: expected one of {', '.join(map(str, meta['choices']))}, got {value!r}")
    items = value if isinstance(value, tuple) else (value,)
    if isinstance(value, tuple) and not value:
        raise UserError(f"{where}: expected at least one value")
    for item in items:
        if isinstance(item, bool) or not isinstance(item, int | float):
            continue
        if not math.isfinite(item):
            raise UserError(f"{where}: expected a finite number, got {item!r}")
        for key, sign, holds in _BOUNDS:
            if meta[key] is not None and not holds(item, meta[key]):
                raise UserError(f"{where}: expected a value {sign} {meta[key]}, got {value!r}")


def _check_together(settings, where) -> None:
    """The checks that involve several fields or a file, after each field passed `check_value`."""
    if getattr(settings, "mu", None) is not None and hasattr(settings, "lambda_"):
        mu, lambda_ = settings.mu, settings.lambda_
        if not ((mu < 1 and math.floor(mu * lambda_) >= 1) or (float(mu).is_integer() and 1 <= mu <= lambda_)):
            raise UserError(f"{where('mu')}: expected a share in (0, 1) that selects at least one of --lambda_ "
                            f"{lambda_} candidates, or a count in [1, {lambda_}], got {mu!r}")
    curriculum = getattr(settings, "curriculum", None)
    if curriculum is not None and curriculum[0] < 1:
        raise UserError(f"{where('curriculum')}: START must be at least 1 step, got {curriculum[0]}")
    cluster = getattr(settings, "cluster", None)
    if cluster is not None:
        match = CLUSTER.match(cluster)
        if match is None or (match.group(2) is not None and int(match.group(2)) < 1):
            raise UserError(f"{where('cluster')}: expected tcp://HOST:PORT (a running scheduler) or local:N "
                            f"with N >= 1 workers, got {cluster!r}")
    if getattr(settings, "resume_from", None) is not None:
        path = Path(settings.resume_from)
        if not path.is_file() or not os.access(path, os.R_OK):
            raise UserError(f"{where('resume_from')}: {path}: no readable snapshot file there")


def validate(settings, sources: dict[str, str] | None = None) -> None:
    """Check every field's choices and range, and the checks across fields; a violation names the flag,
    or the tag file and key (`sources`) that gave the value."""
    sources = sources or {}

    def where(key: str) -> str:
        return sources.get(key, f"--{key}")

    for f in dataclasses.fields(settings):
        check_value(f, getattr(settings, f.name), where(f.name))
        if f.metadata["name"] and getattr(settings, f.name) is not None:
            setattr(settings, f.name, check_name(getattr(settings, f.name), where(f.name)))
    _check_together(settings, where)


def to_dict(settings) -> dict[str, Any]:
    """The settings as JSON-ready values (tuples become lists)."""
    return {key: list(value) if isinstance(value, tuple) else value
            for key, value in dataclasses.asdict(settings).items()}


def identity(settings) -> dict[str, Any]:
    """The settings that determine what a stage computes (a rerun must agree on them to resume)."""
    return {f.name: to_dict(settings)[f.name] for f in dataclasses.fields(settings)
            if f.metadata["identity"]}


def extent(settings) -> dict[str, Any]:
    """How far a stage goes (its epochs or episodes): its outputs are complete only for these values."""
    return {f.name: to_dict(settings)[f.name] for f in dataclasses.fields(settings) if f.metadata["extent"]}


def recorded_identity(settings, recorded: dict) -> dict[str, Any]:
    """`identity` as a stage's recorded settings give it. A setting the record lacks was added after
    it was written, so it held the setting's default (the behaviour before the setting existed)."""
    defaults = {f.name: to_dict(type(settings)())[f.name] for f in dataclasses.fields(settings)}
    return {key: recorded.get(key, defaults[key]) for key in identity(settings)}
